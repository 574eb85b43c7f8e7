"""Image quality metrics of the first paper (Motayyeb et al., "Enhancing
contrast of images to improve geometric accuracy of a UAV photogrammetry
project", Tables 2 and 3; its Equations 3 onwards) and the second paper's
Sobel edge comparison (the tunnel CLAHE article, at a threshold of 0.02)
(docs/methods.md, sections 6 and 7).

Every metric is a pure function of image arrays (RGB order: a BGR array
from ``cv2.imread`` gives other colourfulness values).  "Grey" means Y of YIQ
rounded to 0-255; the colour metrics use 0-255 RGB values (a 16-bit or float
image is put on that scale first).  The grey-level metrics are computed from
one 256-bin histogram.  The tables of results (text and CSV) are made here
too, as plain strings.
"""

from __future__ import annotations

import csv
import io
import math
from typing import Any

import cv2
import numpy as np

from . import kernels as K
from .methods.colour import check_image, grey8, split_alpha

_LEVELS = np.arange(256, dtype=np.float64)


def grey_histogram(image: np.ndarray) -> np.ndarray:
    """256-bin histogram (float64 counts) of the grey image."""
    g = image if (image.dtype == np.uint8 and image.ndim == 2) else grey8(image)
    return cv2.calcHist([g], [0], None, [256], [0, 256]).ravel().astype(np.float64)


def _scale255(a: np.ndarray) -> float:
    return {np.dtype(np.uint8): 1.0, np.dtype(np.uint16): 255.0 / 65535.0}.get(a.dtype, 255.0)


def _colour(image: np.ndarray) -> np.ndarray:
    check_image(image)
    colour, _ = split_alpha(image)
    if colour.ndim == 3 and colour.shape[2] == 1:
        colour = colour[..., 0]
    if colour.dtype == np.float32:
        colour = np.clip(colour, 0.0, 1.0)
    return np.ascontiguousarray(colour)


def _cm(s_rg: float, s_rg2: float, s_yb: float, s_yb2: float, n: int) -> float:
    m_rg, m_yb = s_rg / n, s_yb / n
    v_rg = max(s_rg2 / n - m_rg ** 2, 0.0)
    v_yb = max(s_yb2 / n - m_yb ** 2, 0.0)
    return math.sqrt(v_rg + v_yb) + 0.3 * math.sqrt(m_rg ** 2 + m_yb ** 2)


def _stats(image: np.ndarray) -> tuple[np.ndarray, float]:
    """One pass: grey histogram and colourfulness."""
    c = _colour(image)
    if c.ndim == 2:
        return grey_histogram(c if c.dtype == np.uint8 else grey8(c)), 0.0
    if c.dtype == np.uint8:
        return _stats8([c])[0][0]
    hist, s_rg, s_rg2, s_yb, s_yb2 = K.colour_stats(c, _scale255(c))
    return hist.astype(np.float64), _cm(s_rg, s_rg2, s_yb, s_yb2, c.shape[0] * c.shape[1])


_BLOCK_ROWS = 32  # rows split into planes at a time: three planes of a block stay in cache


def _stats8(images: list[np.ndarray]) -> tuple[list[tuple[np.ndarray, float]], int]:
    """Grey histogram and colourfulness of each same-shape uint8 RGB image,
    and with two images the exact sum of their squared differences, in one
    pass over blocks of rows split into planes (``kernels.colour_stats_planes8``,
    ``kernels.ssd_planes8``).  Colourfulness comes from the moments:
    sum rg = sum R - sum G, sum rg^2 = sum R^2 - 2 sum RG + sum G^2, and
    likewise for 2 yb = R + G - 2 B."""
    h, w = images[0].shape[:2]
    bufs = [np.empty((3, _BLOCK_ROWS, w), np.uint8) for _ in images]
    subs = [np.zeros((4, 256), np.int64) for _ in images]
    moms = [np.zeros(9, np.int64) for _ in images]
    levels = np.empty(w, np.uint8)
    ssd = 0
    for i0 in range(0, h, _BLOCK_ROWS):
        n = min(_BLOCK_ROWS, h - i0)
        planes = []
        for img, buf, sub, m in zip(images, bufs, subs, moms):
            p = [buf[0, :n], buf[1, :n], buf[2, :n]]
            cv2.split(img[i0:i0 + n], p)
            K.colour_stats_planes8(p[0], p[1], p[2], sub, m, levels)
            planes.append(p)
        if len(images) == 2:
            ssd += K.ssd_planes8(*planes[0], *planes[1])
    out = []
    npx = h * w
    for sub, m in zip(subs, moms):
        m = m.astype(np.float64)
        s_rg, s_rg2 = m[0] - m[1], m[3] - 2 * m[6] + m[4]
        s_yb2x, s_yb2x2 = m[0] + m[1] - 2 * m[2], m[3] + m[4] + 4 * m[5] + 2 * m[6] - 4 * m[7] - 4 * m[8]
        out.append((sub.sum(axis=0).astype(np.float64), _cm(s_rg, s_rg2, s_yb2x / 2, s_yb2x2 / 4, npx)))
    return out, ssd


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


def colorfulness(image: np.ndarray) -> float:
    """Colourfulness (Hasler and Suesstrunk 2003) on 0-255 RGB:
    ``rg = R - G``, ``yb = (R + G)/2 - B``,
    ``CM = sqrt(sd(rg)^2 + sd(yb)^2) + 0.3 sqrt(mean(rg)^2 + mean(yb)^2)``
    (signed rg and yb).  A grey image has CM = 0."""
    return _stats(image)[1]


def _same_shape(a: np.ndarray, b: np.ndarray) -> None:
    if split_alpha(a)[0].shape != split_alpha(b)[0].shape:
        raise ValueError(f"images differ in shape: {a.shape} and {b.shape}")


def mse(original: np.ndarray, enhanced: np.ndarray) -> float:
    """Mean squared error over all pixels and channels, 0-255 scale."""
    _same_shape(original, enhanced)
    a, b = _colour(original), _colour(enhanced)
    if a.dtype != b.dtype:
        a = a.astype(np.float64) * _scale255(a)
        b = b.astype(np.float64) * _scale255(b)
        return float(((a - b) ** 2).mean())
    if a.dtype == np.uint8:
        return float(K.sum_sq_diff8(a, b)) / a.size
    return float(K.sum_sq_diff(a, b, _scale255(a))) / a.size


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
# exact and ties on plateaus are real ties: b_int = (8 x 255)^2 b, and b_int > c with
# integer b_int is b_int > floor(c).
_SOBEL_SCALE = 8.0 * 255.0


def sobel_edges(image: np.ndarray, threshold: float = 0.02, thinning: bool = True) -> np.ndarray:
    """MATLAB ``edge(I, 'sobel', threshold)`` as a boolean edge map.

    The grey image in [0, 1]; kernels ``[1 2 1; 0 0 0; -1 -2 -1] / 8`` and
    its transpose by correlation with replicated borders; a candidate where
    ``bx^2 + by^2 > threshold^2``; thinning keeps a candidate only where
    ``b = bx^2 + by^2`` is a local maximum along x (where ``|bx| >= |by|``)
    or along y (where ``|by| >= |bx|``): strictly above the previous
    neighbour and at least the next, so a step edge gives one line of pixels
    (second paper; docs/methods.md, section 7).
    """
    g = grey8(image)
    out = np.empty(g.shape, np.uint8)
    K.sobel_thin(g, int(math.floor((threshold * _SOBEL_SCALE) ** 2)), bool(thinning), out)
    return out.astype(bool)


def edge_stats(image: np.ndarray, threshold: float = 0.02) -> tuple[int, float]:
    """``(edge pixel count, edge density)`` of :func:`sobel_edges`."""
    cutoff = int(math.floor((threshold * _SOBEL_SCALE) ** 2))
    c = _colour(image)
    if c.dtype == np.uint8 and c.ndim == 3 and c.shape[2] == 3:  # grey levels made row by row
        out = np.empty(c.shape[:2], np.uint8)
        n = int(K.sobel_thin_rgb8(c, cutoff, True, out))
    else:
        g = grey8(image)
        out = np.empty(g.shape, np.uint8)
        n = int(K.sobel_thin(g, cutoff, True, out))
    return n, n / out.size


# ---------------------------------------------------------------- together


def image_metrics(image: np.ndarray, edges: bool = True) -> dict[str, float]:
    """The per-image metrics: entropy, sd, fuzziness, colorfulness, mean,
    and (with ``edges``) edge_count and edge_density."""
    return _image_metrics(image, _stats(image), edges)


def _image_metrics(image: np.ndarray, stats: tuple[np.ndarray, float], edges: bool) -> dict[str, float]:
    """:func:`image_metrics` from an already computed (histogram, CM)."""
    h, cm = stats
    out = {"entropy": entropy(h), "sd": sd(h), "mean": mean_grey(h), "fuzziness": fuzziness(h),
           "colorfulness": cm}
    if edges:
        out["edge_count"], out["edge_density"] = edge_stats(image)
    return out


def metrics(original: np.ndarray, enhanced: np.ndarray | None = None, edges: bool = True) -> dict:
    """All metrics for one image, or for an original and its enhanced
    version: ``{"original": {...}, "enhanced": {...}, "mse", "psnr", "ambe",
    "cef"}``."""
    if enhanced is None:
        return {"original": image_metrics(original, edges)}
    _same_shape(original, enhanced)
    a, b = _colour(original), _colour(enhanced)
    if a.dtype == np.uint8 and b.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3:
        (stats_a, stats_b), ssd = _stats8([a, b])  # one pass over both images
        e = float(ssd) / a.size
    else:
        stats_a, stats_b, e = _stats(original), _stats(enhanced), mse(original, enhanced)
    out: dict = {"original": _image_metrics(original, stats_a, edges),
                 "enhanced": _image_metrics(enhanced, stats_b, edges)}
    out["mse"] = e
    out["psnr"] = math.inf if e == 0.0 else 10.0 * math.log10(255.0 ** 2 / e)
    out["ambe"] = abs(out["original"]["mean"] - out["enhanced"]["mean"])
    out["cef"] = _ratio(out["enhanced"]["colorfulness"], out["original"]["colorfulness"])
    return out


# ---------------------------------------------------------------- formatting

IMAGE_KEYS = ("entropy", "sd", "mean", "fuzziness", "colorfulness", "edge_count", "edge_density")
PAIR_KEYS = ("mse", "psnr", "ambe", "cef")


def format_number(v: Any) -> str:
    """A metric for a table: four decimals below 10, two above, ``inf``,
    ``n/a`` for NaN."""
    if isinstance(v, float):
        if math.isinf(v):
            return "inf"
        if math.isnan(v):
            return "n/a"
        return f"{v:.4f}" if abs(v) < 10 else f"{v:.2f}"
    return str(v)


def metrics_row(name: str, m: dict) -> dict[str, Any]:
    """One flat row of a :func:`metrics` result: ``image``,
    ``original.entropy`` ... ``enhanced.edge_density``, then the pair
    measures."""
    row: dict[str, Any] = {"image": name}
    for side in ("original", "enhanced"):
        for k, v in m.get(side, {}).items():
            row[f"{side}.{k}"] = v
    for k in PAIR_KEYS:
        if k in m:
            row[k] = m[k]
    return row


def _columns(rows: list[dict[str, Any]]) -> list[str]:
    return list(dict.fromkeys(k for r in rows for k in r))


def format_table(rows: list[dict[str, Any]]) -> str:
    """Rows as tab-separated text with a header line, numbers rounded."""
    keys = _columns(rows)
    lines = ["\t".join(keys)] + ["\t".join(format_number(r.get(k, "")) for k in keys) for r in rows]
    return "\n".join(lines) + "\n"


def format_csv(rows: list[dict[str, Any]]) -> str:
    """Rows as CSV with a header line, numbers in full (``inf`` for an
    infinite PSNR)."""
    keys = _columns(rows)
    buf = io.StringIO()
    w = csv.DictWriter(buf, keys)
    w.writeheader()
    for r in rows:
        w.writerow({k: ("inf" if isinstance(r.get(k), float) and math.isinf(r[k]) else r.get(k, "")) for k in keys})
    return buf.getvalue()


def format_metrics(m: dict) -> str:
    """One :func:`metrics` result as a table: a row per metric, a column
    per image (original, enhanced), then the pair measures."""
    sides = [s for s in ("original", "enhanced") if s in m]
    lines = [f"{'metric':<14}" + "".join(f"{s:>14}" for s in sides)]
    for k in IMAGE_KEYS:
        if k in m["original"]:
            lines.append(f"{k:<14}" + "".join(f"{format_number(m[s][k]):>14}" for s in sides))
    for k in PAIR_KEYS:
        if k in m:
            lines.append(f"{k:<14}{format_number(m[k]):>14}")
    return "\n".join(lines) + "\n"


def format_results(results: list[tuple[str, dict]], form: str = "text", one: bool = False) -> str:
    """The measures of images (name, :func:`metrics` result) as
    ``tiepoint metrics`` prints them: ``json`` (one object where ``one``
    image was asked for, else a list; ``inf`` as ``"inf"``), ``csv``, or
    text (a table of rows for several, a column per image for one)."""
    import json

    from .io.files import strict_json

    if form == "json":
        return json.dumps(strict_json(results[0][1] if one else [{"image": n, **m} for n, m in results]),
                          indent=2) + "\n"
    if not results:
        return ""
    if form == "csv" or len(results) > 1:
        rows = [metrics_row(n, m) for n, m in results]
        return format_csv(rows) if form == "csv" else format_table(rows)
    return format_metrics(results[0][1])
