"""The enhancement steps, each a pure function on float32 planes in [0, 1].

Two kinds of step exist.  A *luminance* step maps the Y plane of YIQ (HxW) to
a new Y plane; the pipeline keeps I and Q untouched around it, as both papers
do.  A *colour* step maps a whole float32 RGB image (HxWx3), or a grey plane,
to a new one.  None of them reads files or knows about dtypes: the pipeline
(``pipeline.py``) converts once on the way in and quantises once on the way
out.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .. import kernels as K
from .colour import LUMA_WEIGHTS

HIST_BINS = 4096


def _hist_percentiles(hist: np.ndarray, fractions: tuple[float, ...]) -> list[float]:
    """Values at the given fractions (0-1) of the sorted pixels from a
    histogram of ``len(hist)`` bins over [0, 1] (no sort; with 4096 bins
    the error is below 1.3e-4, a thirtieth of an 8-bit level)."""
    bins = hist.shape[0]
    cdf = np.cumsum(hist, dtype=np.float64)
    total = cdf[-1]
    out = []
    for f in fractions:
        # the pixel of 0-based rank f (N - 1) in sorted order: 0 is the minimum, 1 the maximum
        idx = int(np.searchsorted(cdf, f * (total - 1), side="right"))
        out.append((min(max(idx, 0), bins - 1) + 0.5) / bins)
    return out


def _percentiles(plane: np.ndarray, fractions: tuple[float, ...]) -> list[float]:
    return _hist_percentiles(K.channel_histograms(plane[..., None], HIST_BINS)[0], fractions)


def to_levels8(y: np.ndarray) -> np.ndarray:
    """A [0, 1] plane as 256 integer levels (uint8, rounding half up); a
    uint8 plane is already levels and is returned as it is."""
    if y.dtype == np.uint8:
        return y
    out = np.empty(y.shape, np.uint8)
    K.levels8_plane(np.ascontiguousarray(y, dtype=np.float32), np.float32(255.0), out)
    return out


def from_levels8(y: np.ndarray) -> np.ndarray:
    """uint8 levels back to a float32 plane in [0, 1] (float planes pass)."""
    if y.dtype != np.uint8:
        return y
    return cv2.multiply(y, 1.0 / 255.0, dtype=cv2.CV_32F)


# ---------------------------------------------------------------- luminance


def sigmoid(y: np.ndarray, form: str = "printed", k: float = 0.5) -> np.ndarray:
    """Sigmoid normalisation of the luminance (Motayyeb et al., "Enhancing
    contrast of images to improve geometric accuracy of a UAV
    photogrammetry project", Eq. 2; docs/methods.md, section 3.4).

    ``form="printed"`` is the equation as printed,
    ``S(x) = 1 / (1 + sqrt((1 - x)^2 / x)) = sqrt(x) / (sqrt(x) + 1 - x)``:
    0 -> 0, 1 -> 1, S(0.5) = 0.586, a brightening curve that rises like
    sqrt(x) in the shadows.  ``form="logit"`` is the other reading,
    ``S(x) = 1 / (1 + ((1 - x) / x)^k)`` (k = 0.5 an inverse S, k = 2 a true
    S).  Both are written so that x = 0 never divides by zero.
    """
    y = from_levels8(y)
    if form == "printed":
        out = np.empty(y.shape, np.float32)
        K.sigmoid_printed(np.ascontiguousarray(y, dtype=np.float32), out)
        return out
    x = np.clip(y, 0.0, 1.0)
    if form == "logit":
        if k <= 0:
            raise ValueError("sigmoid k must be positive")
        a = np.power(x, np.float32(k))
        b = np.power(1.0 - x, np.float32(k))
        return a / (a + b)
    raise ValueError(f"sigmoid form must be 'printed' or 'logit', not {form!r}")


def clahe_clip(clip: float | None = None, clip_matlab: float | None = None,
               clip_skimage: float | None = None) -> float:
    """The OpenCV-style clip limit from any of the three spellings.

    ``clip`` is OpenCV's ``clipLimit``: a multiple of the mean bin height
    (2 to 4 is usual).  ``clip_matlab`` is MATLAB ``adapthisteq``'s
    ``ClipLimit`` in [0, 1] (0.01 default): clip = 1 + 255 x clip_matlab.
    ``clip_skimage`` is scikit-image's ``clip_limit``: clip = 256 x clip_skimage
    (docs/methods.md, section 3.2).  Give at most one.
    """
    given = [v is not None for v in (clip, clip_matlab, clip_skimage)]
    if sum(given) > 1:
        raise ValueError("give only one of clip, clip_matlab, clip_skimage")
    if clip_matlab is not None:
        value = 1.0 + 255.0 * float(clip_matlab)
    elif clip_skimage is not None:
        value = 256.0 * float(clip_skimage)
    else:
        value = 4.0 if clip is None else float(clip)
    if not value > 0 or not math.isfinite(value):
        raise ValueError(f"CLAHE clip limit must be a positive number, got {value}")
    return value


def _tile_grid(shape: tuple[int, int], tiles: int, tile_px: int | None) -> tuple[int, int]:
    h, w = shape
    if tile_px:
        return max(1, math.ceil(w / tile_px)), max(1, math.ceil(h / tile_px))
    if tiles < 1:
        raise ValueError("CLAHE tiles must be at least 1")
    return min(tiles, w), min(tiles, h)


def clahe(y: np.ndarray, clip: float | None = None, tiles: int = 8, tile_px: int = 0,
          clip_matlab: float | None = None, clip_skimage: float | None = None,
          stretch: bool = False) -> np.ndarray:
    """Contrast-limited adaptive histogram equalisation (Zuiderveld 1994) of
    the luminance, as Motayyeb et al. apply it after the sigmoid and the
    tunnel CLAHE article (CLAHE before 3D reconstruction of underground
    tunnels from a quadrotor camera) with its final stretch
    (docs/methods.md, section 3).

    ``tiles`` x ``tiles`` contextual regions (or square tiles of ``tile_px``
    pixels), histograms of 256 bins clipped at ``clip`` times the mean bin
    height with the excess spread evenly, bilinear interpolation between the
    four nearest tile maps: OpenCV's arithmetic to the last bit
    (``kernels.clahe_luts``, ``kernels.clahe_map``; in about a third of
    ``cv2.createCLAHE``'s time on one thread), on the luminance quantised to 256
    levels as in MATLAB ``adapthisteq`` (NBins = 256).  See
    :func:`clahe_clip` for the three clip spellings (OpenCV's is the default
    meaning, 4.0 the default value).  ``stretch=True`` adds the second paper's
    final linear contrast stretch (:func:`linear_stretch`, min to max).
    The result is a plane of 256 levels (uint8) unless ``stretch`` is set;
    the pipeline converts it where a later step needs floats.
    """
    limit = clahe_clip(clip, clip_matlab, clip_skimage)
    grid = _tile_grid(y.shape, int(tiles), int(tile_px) if tile_px else None)
    out = clahe_grid(to_levels8(y), limit, grid)
    return linear_stretch(out) if stretch else out


def clahe_grid(y8: np.ndarray, clip: float, grid: tuple[int, int]) -> np.ndarray:
    """CLAHE of a uint8 plane on a ``grid = (columns, rows)`` of tiles with
    OpenCV's ``clipLimit`` ``clip``: what ``cv2.createCLAHE(clip,
    grid).apply(y8)`` gives, computed by ``kernels.clahe_luts`` and
    ``kernels.clahe_map``."""
    tx, ty = grid
    y8 = np.ascontiguousarray(y8)
    h, w = y8.shape
    ext = y8
    if w % tx or h % ty:  # OpenCV pads the bottom and right to whole tiles, mirrored (reflect-101)
        ext = cv2.copyMakeBorder(y8, 0, ty - h % ty, 0, tx - w % tx, cv2.BORDER_REFLECT_101)
    tw, th = ext.shape[1] // tx, ext.shape[0] // ty
    luts = K.clahe_luts(ext, tx, ty, tw, th, max(int(clip * tw * th / 256), 1))
    out = np.empty_like(y8)
    K.clahe_map(y8, luts, tx, ty, tw, th, out)
    return out


def he(y: np.ndarray) -> np.ndarray:
    """Global histogram equalisation of the luminance, 256 bins
    (docs/methods.md, section 3.1); a plane of 256 levels (uint8) comes back."""
    return cv2.equalizeHist(to_levels8(y))


def linear_stretch(y: np.ndarray, low: float = 0.0, high: float = 100.0) -> np.ndarray:
    """Linear contrast stretch of the luminance: the ``low`` and ``high``
    percentiles go to 0 and 1 (0 and 100: min to max), clipped.  The second
    paper's final step after CLAHE."""
    if not 0.0 <= low < high <= 100.0:
        raise ValueError("stretch needs 0 <= low < high <= 100")
    y = from_levels8(y)
    lo, hi = _percentiles(y, (low / 100.0, high / 100.0))
    if low == 0.0:
        lo = float(y.min())
    if high == 100.0:
        hi = float(y.max())
    if hi - lo <= 1e-7:
        return y.copy()
    out = (y - np.float32(lo)) * np.float32(1.0 / (hi - lo))
    return np.clip(out, 0.0, 1.0, out=out)


def gamma(x: np.ndarray, g: float = 1.0) -> np.ndarray:
    """Power law ``x ** g`` (g < 1 brightens)."""
    if g <= 0:
        raise ValueError("gamma g must be positive")
    return np.power(np.clip(from_levels8(x), 0.0, 1.0), np.float32(g))


# -------------------------------------------------------------------- colour


def autocontrast(img: np.ndarray, low: float = 0.8, high: float = 99.2, _inplace: bool = False) -> np.ndarray:
    """Automatic colour contrast stretch (AMCE stage 2; MATLAB ``autocontrast``).

    Per channel, the values at the ``low`` and ``high`` percent points of the
    sorted pixels (vmin, vmax) are combined with the luminance weights,
    ``Ymin = Y(vmin_R, vmin_G, vmin_B)`` and ``Ymax`` likewise, and every
    channel is mapped by the same ``(x - Ymin) / (Ymax - Ymin)``, clipped to
    [0, 1]: one map for all channels keeps the hue (docs/methods.md, section 4.1).
    Percentiles come from histograms, not sorts.  (``_inplace`` lets the
    pipeline reuse its own buffer.)
    """
    img = np.ascontiguousarray(from_levels8(img), dtype=np.float32)
    hists = K.channel_histograms(img if img.ndim == 3 else img[..., None], HIST_BINS)
    stretch = autocontrast_map(hists, low, high)
    out = img if _inplace else img.copy()
    if stretch is not None:
        K.affine_clip(out, *stretch)
    return out


def autocontrast_map(hists: np.ndarray, low: float = 0.8, high: float = 99.2) -> tuple[np.float32, np.float32] | None:
    """The affine map of :func:`autocontrast`, ``(Ymin, 1 / (Ymax - Ymin))``
    as float32, from the channels' histograms (C x 4096 over [0, 1]); None
    when Ymax - Ymin is too small to stretch."""
    if not 0.0 <= low < high <= 100.0:
        raise ValueError("autocontrast needs 0 <= low < high <= 100")
    fr = (low / 100.0, high / 100.0)
    vals = np.array([_hist_percentiles(h, fr) for h in hists])
    if len(hists) == 1:
        ymin, ymax = vals[0]
    else:
        ymin = float(LUMA_WEIGHTS @ vals[:, 0])
        ymax = float(LUMA_WEIGHTS @ vals[:, 1])
    if ymax - ymin > 1e-7:
        return np.float32(ymin), np.float32(1.0 / (ymax - ymin))
    return None


def bilateral(img: np.ndarray, sigma_color: float = 0.1, sigma_space: float = 1.0,
              diameter: int = 5) -> np.ndarray:
    """Bilateral filter (Tomasi and Manduchi 1998), MATLAB ``imbilatfilt``
    defaults: range sigma 0.1 on [0, 1], spatial sigma 1, 5x5 neighbourhood.

    On a colour image the range distance joins the three channels (OpenCV's
    L1 colour distance); with ``on=luma`` in a pipeline it filters Y only.
    """
    if diameter < 1 or sigma_color <= 0 or sigma_space <= 0:
        raise ValueError("bilateral needs diameter >= 1 and positive sigmas")
    img = from_levels8(img)
    # one call on the whole image: OpenCV's float kernel scales its weight table to the image's own range
    return cv2.bilateralFilter(np.ascontiguousarray(img), int(diameter), float(sigma_color),
                               float(sigma_space), borderType=cv2.BORDER_REFLECT)


def bilateral8(img8: np.ndarray, sigma_color: float = 0.1, sigma_space: float = 1.0,
               diameter: int = 5) -> np.ndarray:
    """:func:`bilateral` on an 8-bit image with the range sigma on [0, 1]
    scaled to 0-255 (OpenCV's 8-bit kernel, about three times faster than the
    float one; the pipeline uses it when the filter is the last step of an
    8-bit image, where it differs from the float filter by at most one level)."""
    img8 = np.ascontiguousarray(img8)
    return bilateral8_striped(lambda top, bottom, buf: img8[top:bottom], img8.shape, sigma_color, sigma_space,
                              diameter)


_STRIPE_BYTES = 2 << 20


def bilateral8_striped(rows_of, shape: tuple[int, ...], sigma_color: float = 0.1, sigma_space: float = 1.0,
                       diameter: int = 5) -> np.ndarray:
    """:func:`bilateral8` of an 8-bit image of ``shape`` whose rows
    ``top:bottom`` ``rows_of(top, bottom, buf)`` returns (in ``buf``, a
    scratch array of at least that many rows, or as a view of its own).

    OpenCV's filter runs on stripes of about 2 MB plus the filter's radius
    of rows above and below, so every output pixel sees the same
    neighbourhood as in one call on the whole image and gets the same bytes
    (tests/test_steps.py).  OpenCV's bordered copy of its input is then a
    stripe, not the whole frame: glibc reuses it from stripe to stripe
    instead of mapping and faulting in 60 MB per call, a sixth of the
    filter's time on a 20 MP frame.  A caller that makes the image row by
    row (``rgb8.run``) never has to hold it whole.
    """
    if diameter < 1 or sigma_color <= 0 or sigma_space <= 0:
        raise ValueError("bilateral needs diameter >= 1 and positive sigmas")
    h = shape[0]
    d, sc, ss = int(diameter), float(sigma_color) * 255.0, float(sigma_space)
    radius = max(d // 2, 1)  # OpenCV's radius for a given diameter
    rows = max(16, _STRIPE_BYTES // max(1, int(np.prod(shape[1:]))))
    tall = min(rows + 2 * radius, h)
    scratch = np.empty((tall,) + tuple(shape[1:]), np.uint8)
    filtered = np.empty_like(scratch)
    out = np.empty(tuple(shape), np.uint8)
    for a in range(0, h, rows):
        b = min(a + rows, h)
        top, bottom = max(a - radius, 0), min(b + radius, h)
        src = rows_of(top, bottom, scratch[:bottom - top])
        cv2.bilateralFilter(src, d, sc, ss, dst=filtered[:bottom - top], borderType=cv2.BORDER_REFLECT)
        out[a:b] = filtered[a - top:b - top]
    return out
