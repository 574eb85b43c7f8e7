"""Image quality metrics of the first paper (Tables 2 and 3) and the second
paper's Sobel edge comparison (algorithms.md, sections 4 and 5).

Every metric is a pure function of image arrays.  "Grey" means Y of YIQ
rounded to 0-255; the colour metrics use 0-255 RGB values (a 16-bit or float
image is put on that scale first).  The grey-level metrics are computed from
one 256-bin histogram.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .methods.colour import check_image, grey8, split_alpha, to_float

_LEVELS = np.arange(256, dtype=np.float64)


def grey_histogram(image: np.ndarray) -> np.ndarray:
    """256-bin histogram (float64 counts) of the grey image."""
    g = image if (image.dtype == np.uint8 and image.ndim == 2) else grey8(image)
    return cv2.calcHist([g], [0], None, [256], [0, 256]).ravel().astype(np.float64)


def _hist(image_or_hist: np.ndarray) -> np.ndarray:
    a = np.asarray(image_or_hist)
    if a.ndim == 1 and a.shape[0] == 256 and a.dtype.kind == "f":
        return a
    return grey_histogram(a)


def entropy(image: np.ndarray) -> float:
    """Shannon entropy ``E = -sum p_i log2 p_i`` of the 256-bin grey
    histogram, in bits (first paper, Table 2)."""
    h = _hist(image)
    p = h[h > 0] / h.sum()
    return float(-(p * np.log2(p)).sum()) + 0.0


def mean_grey(image: np.ndarray) -> float:
    h = _hist(image)
    return float((h * _LEVELS).sum() / h.sum())


def sd(image: np.ndarray) -> float:
    """Standard deviation of the grey values, 0-255 scale (population SD)."""
    h = _hist(image)
    n = h.sum()
    mu = (h * _LEVELS).sum() / n
    return float(math.sqrt(max((h * (_LEVELS - mu) ** 2).sum() / n, 0.0)))


def fuzziness(image: np.ndarray) -> float:
    """Linear index of fuzziness (Kaufmann): ``p = sin(pi/2 (1 - g/255))``,
    ``gamma = (2/MN) sum min(p, 1 - p)``, in [0, 1]; lower is better."""
    h = _hist(image)
    p = np.sin(np.pi / 2.0 * (1.0 - _LEVELS / 255.0))
    return float(2.0 * (h * np.minimum(p, 1.0 - p)).sum() / h.sum())


def _rgb255(image: np.ndarray) -> np.ndarray:
    check_image(image)
    colour, _ = split_alpha(image)
    if colour.ndim == 3 and colour.shape[2] == 1:
        colour = colour[..., 0]
    if colour.dtype == np.uint8:
        return colour.astype(np.float32)
    return to_float(colour) * np.float32(255.0)


def colorfulness(image: np.ndarray) -> float:
    """Colourfulness (Hasler and Suesstrunk 2003) on 0-255 RGB:
    ``rg = R - G``, ``yb = (R + G)/2 - B``,
    ``CM = sqrt(sd(rg)^2 + sd(yb)^2) + 0.3 sqrt(mean(rg)^2 + mean(yb)^2)``
    (signed rg and yb).  A grey image has CM = 0."""
    f = _rgb255(image)
    if f.ndim == 2:
        return 0.0
    r, g, b = cv2.split(f)
    rg = r - g
    yb = (r + g) * np.float32(0.5) - b
    m_rg, s_rg = (float(v[0][0]) for v in cv2.meanStdDev(rg))
    m_yb, s_yb = (float(v[0][0]) for v in cv2.meanStdDev(yb))
    return math.sqrt(s_rg ** 2 + s_yb ** 2) + 0.3 * math.sqrt(m_rg ** 2 + m_yb ** 2)


def _same_shape(a: np.ndarray, b: np.ndarray) -> None:
    if split_alpha(a)[0].shape != split_alpha(b)[0].shape:
        raise ValueError(f"images differ in shape: {a.shape} and {b.shape}")


def mse(original: np.ndarray, enhanced: np.ndarray) -> float:
    """Mean squared error over all pixels and channels, 0-255 scale."""
    _same_shape(original, enhanced)
    a, b = _rgb255(original), _rgb255(enhanced)
    return float(cv2.norm(a, b, cv2.NORM_L2SQR)) / a.size


def psnr(original: np.ndarray, enhanced: np.ndarray) -> float:
    """``PSNR = 10 log10(255^2 / MSE)`` in dB; ``inf`` for identical images."""
    e = mse(original, enhanced)
    return math.inf if e == 0.0 else 10.0 * math.log10(255.0 ** 2 / e)


def ambe(original: np.ndarray, enhanced: np.ndarray) -> float:
    """Absolute mean brightness error ``|mean(grey_o) - mean(grey_e)|``."""
    _same_shape(original, enhanced)
    return abs(mean_grey(original) - mean_grey(enhanced))


def cef(original: np.ndarray, enhanced: np.ndarray) -> float:
    """Colour enhancement factor ``CM(enhanced) / CM(original)``; NaN when
    both are grey, ``inf`` when only the original is."""
    return _ratio(colorfulness(enhanced), colorfulness(original))


def _ratio(ce: float, co: float) -> float:
    if co == 0.0:
        return math.nan if ce == 0.0 else math.inf
    return ce / co


# ------------------------------------------------------------------ edges

# MATLAB's kernel is [1 2 1; 0 0 0; -1 -2 -1] / 8 on grey values in [0, 1].  The same
# test is run on the integer grey levels with the unscaled kernel, so every sum is
# exact and ties on plateaus are real ties: b_int = (8 x 255)^2 b.
_SOBEL_Y = np.array([[1, 2, 1], [0, 0, 0], [-1, -2, -1]], dtype=np.float32)
_SOBEL_SCALE = 8.0 * 255.0


def sobel_edges(image: np.ndarray, threshold: float = 0.02, thinning: bool = True) -> np.ndarray:
    """MATLAB ``edge(I, 'sobel', threshold)`` as a boolean edge map.

    The grey image in [0, 1]; kernels ``[1 2 1; 0 0 0; -1 -2 -1] / 8`` and
    its transpose by correlation with replicated borders; a candidate where
    ``bx^2 + by^2 > threshold^2``; thinning keeps a candidate only where
    ``b = bx^2 + by^2`` is a local maximum along x (where ``|bx| >= |by|``)
    or along y (where ``|by| >= |bx|``): strictly above the previous
    neighbour and at least the next, so a step edge gives one line of pixels
    (second paper; algorithms.md, section 5).
    """
    g = grey8(image).astype(np.float32)
    by = cv2.filter2D(g, cv2.CV_32F, _SOBEL_Y, borderType=cv2.BORDER_REPLICATE)
    bx = cv2.filter2D(g, cv2.CV_32F, np.ascontiguousarray(_SOBEL_Y.T), borderType=cv2.BORDER_REPLICATE)
    b = bx * bx + by * by
    e = b > np.float32((threshold * _SOBEL_SCALE) ** 2)
    if not thinning:
        return e
    p = np.pad(b, 1, mode="edge")
    left, right = p[1:-1, :-2], p[1:-1, 2:]
    up, down = p[:-2, 1:-1], p[2:, 1:-1]
    ax, ay = np.abs(bx), np.abs(by)
    along_x = (ax >= ay) & (b > left) & (b >= right)
    along_y = (ay >= ax) & (b > up) & (b >= down)
    return e & (along_x | along_y)


def edge_stats(image: np.ndarray, threshold: float = 0.02) -> tuple[int, float]:
    """``(edge pixel count, edge density)`` of :func:`sobel_edges`."""
    e = sobel_edges(image, threshold)
    n = int(np.count_nonzero(e))
    return n, n / e.size


# ---------------------------------------------------------------- together


def image_metrics(image: np.ndarray, edges: bool = True) -> dict[str, float]:
    """The per-image metrics: entropy, sd, fuzziness, colorfulness, mean,
    and (with ``edges``) edge_count and edge_density."""
    h = grey_histogram(image)
    out = {"entropy": entropy(h), "sd": sd(h), "mean": mean_grey(h), "fuzziness": fuzziness(h),
           "colorfulness": colorfulness(image)}
    if edges:
        out["edge_count"], out["edge_density"] = edge_stats(image)
    return out


def metrics(original: np.ndarray, enhanced: np.ndarray | None = None, edges: bool = True) -> dict:
    """All metrics for one image, or for an original and its enhanced
    version: ``{"original": {...}, "enhanced": {...}, "mse", "psnr", "ambe",
    "cef"}``."""
    out: dict = {"original": image_metrics(original, edges)}
    if enhanced is None:
        return out
    _same_shape(original, enhanced)
    out["enhanced"] = image_metrics(enhanced, edges)
    e = mse(original, enhanced)
    out["mse"] = e
    out["psnr"] = math.inf if e == 0.0 else 10.0 * math.log10(255.0 ** 2 / e)
    out["ambe"] = abs(out["original"]["mean"] - out["enhanced"]["mean"])
    out["cef"] = _ratio(out["enhanced"]["colorfulness"], out["original"]["colorfulness"])
    return out
