"""Fused per-pixel kernels (Numba), the hot loops of the methods and metrics.

Each kernel is the loop form of a formula stated elsewhere with its source
(``methods/colour.py``, ``methods/steps.py``, ``metrics.py``); fusing several
array passes into one keeps a 20-megapixel frame in a few passes over memory.
Pure functions of arrays; compiled once and cached on disk.
"""

from __future__ import annotations

import numba as nb
import numpy as np

_JIT = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")

WR, WG, WB = 0.298936, 0.587043, 0.114021  # Y of YIQ (MATLAB rgb2ntsc)
# first column of the YIQ -> RGB matrix: how a change of Y moves R, G and B
_C = np.linalg.inv(np.array([[WR, WG, WB], [0.595946, -0.274389, -0.321557],
                             [0.211497, -0.522911, 0.311413]]))[:, 0]
CR, CG, CB = np.float32(_C[0]), np.float32(_C[1]), np.float32(_C[2])
_F0, _F1 = np.float32(0.0), np.float32(1.0)
# Y weights as integers over 10^6: exact Y of 8-bit values, rounded half up
IWR, IWG, IWB = 298936, 587043, 114021
# The same rounding without a division: per-channel tables of w x v x 2^20 / 10^6
# (rounded), summed and shifted.  (Y8_LUT[0][r] + Y8_LUT[1][g] + Y8_LUT[2][b] + 2^19) >> 20
# equals (IWR r + IWG g + IWB b + 500000) // 10^6 for every one of the 2^24 colours
# (checked exhaustively in tests/test_metrics.py).
_V = np.arange(256, dtype=np.int64)
Y8_LUT = np.stack([(w * _V * (1 << 20) + 500_000) // 1_000_000 for w in (IWR, IWG, IWB)]).astype(np.int32)


@nb.njit(**_JIT)
def to_float_luma(img, scale, rgb, y):
    """One pass: an RGB image of any dtype to float32 RGB in [0, 1]
    (``rgb``) and its Y of YIQ (``y``)."""
    h, w, _ = img.shape
    wr, wg, wb = np.float32(WR), np.float32(WG), np.float32(WB)
    for i in range(h):
        for j in range(w):
            r = min(max(np.float32(img[i, j, 0]) * scale, _F0), _F1)
            g = min(max(np.float32(img[i, j, 1]) * scale, _F0), _F1)
            b = min(max(np.float32(img[i, j, 2]) * scale, _F0), _F1)
            rgb[i, j, 0] = r
            rgb[i, j, 1] = g
            rgb[i, j, 2] = b
            y[i, j] = wr * r + wg * g + wb * b


@nb.njit(**_JIT)
def apply_luma(rgb, y_old, y_new, new_scale):
    """In place: RGB of a pixel whose Y changed from ``y_old`` to ``y_new``
    with I and Q kept (``rgb += c (y_new new_scale - y_old)``, c the first column of
    the YIQ inverse), then MATLAB ``ntsc2rgb`` gamut handling: negatives to
    0, a pixel above 1 divided by its maximum."""
    h, w = y_old.shape
    for i in range(h):
        for j in range(w):
            d = np.float32(y_new[i, j]) * new_scale - y_old[i, j]
            r = max(rgb[i, j, 0] + CR * d, _F0)
            g = max(rgb[i, j, 1] + CG * d, _F0)
            b = max(rgb[i, j, 2] + CB * d, _F0)
            m = max(r, max(g, b))
            if m > _F1:
                r /= m
                g /= m
                b /= m
            rgb[i, j, 0] = r
            rgb[i, j, 1] = g
            rgb[i, j, 2] = b


@nb.njit(**_JIT)
def levels8_plane(y, scale, out):
    """``round_half_up(y * scale)`` clipped to 0-255, into uint8 ``out``."""
    fy = y.reshape(-1)
    fo = out.reshape(-1)
    for i in range(fy.size):
        v = fy[i] * scale + 0.5
        fo[i] = 0 if v < 0.0 else (255 if v >= 255.0 else np.uint8(v))


@nb.njit(**_JIT)
def sigmoid_printed(y, out):
    """``S(x) = sqrt(x) / (sqrt(x) + 1 - x)`` (first paper, Eq. 2 as printed)."""
    fy = y.reshape(-1)
    fo = out.reshape(-1)
    for i in range(fy.size):
        x = min(max(fy[i], np.float32(0.0)), np.float32(1.0))
        r = np.sqrt(x)
        fo[i] = r / (r + (np.float32(1.0) - x))


@nb.njit(**_JIT)
def channel_histograms(img, bins):
    """Histograms of ``bins`` bins over [0, 1] for each channel of a float32
    HxWxC image, in one pass (for the auto-contrast percentiles)."""
    h, w, c = img.shape
    hist = np.zeros((c, bins), np.int32)
    top = bins - 1
    for i in range(h):
        for j in range(w):
            for k in range(c):
                v = img[i, j, k]
                b = int(v * bins)
                b = 0 if b < 0 else (top if b > top else b)
                hist[k, b] += 1
    return hist


@nb.njit(**_JIT)
def affine_clip(img, lo, gain):
    """In place: ``clip((x - lo) gain, 0, 1)`` on every sample."""
    flat = img.reshape(-1)
    for i in range(flat.size):
        flat[i] = min(max((flat[i] - lo) * gain, _F0), _F1)


@nb.njit(**_JIT)
def quantise(img, scale, out):
    """``round_half_up(clip(x, 0, 1) scale)`` into an integer array."""
    flat = img.reshape(-1)
    o = out.reshape(-1)
    for i in range(flat.size):
        v = flat[i]
        v = 0.0 if v < 0.0 else (1.0 if v > 1.0 else v)
        o[i] = v * scale + 0.5


@nb.njit(**_JIT)
def colour_stats(img, scale):
    """One pass over an RGB image (any dtype, ``scale`` to the 0-255 range):
    the 256-bin histogram of the grey image (Y of YIQ rounded half up) and
    the sums for colourfulness (Hasler and Suesstrunk 2003): sum rg, rg^2,
    yb, yb^2 with rg = R - G and yb = (R + G)/2 - B."""
    h, w, _ = img.shape
    hist = np.zeros(256, np.int64)
    s_rg = 0.0
    s_rg2 = 0.0
    s_yb = 0.0
    s_yb2 = 0.0
    for i in range(h):
        for j in range(w):
            r = img[i, j, 0] * scale
            g = img[i, j, 1] * scale
            b = img[i, j, 2] * scale
            y = WR * r + WG * g + WB * b + 0.5
            k = 0 if y < 0.0 else (255 if y >= 255.0 else int(y))
            hist[k] += 1
            rg = r - g
            yb = 0.5 * (r + g) - b
            s_rg += rg
            s_rg2 += rg * rg
            s_yb += yb
            s_yb2 += yb * yb
    return hist, s_rg, s_rg2, s_yb, s_yb2


@nb.njit(**_JIT)
def _add_colour8(r, g, b, hist, sums):
    """One uint8 pixel into the grey histogram (Y = (298936 R + 587043 G +
    114021 B) / 10^6 rounded half up) and the colourfulness sums
    ``rg, rg^2, 2 yb, (2 yb)^2`` (int64, exact)."""
    hist[(IWR * r + IWG * g + IWB * b + 500000) // 1000000] += 1
    rg = r - g
    yb2 = r + g - 2 * b
    sums[0] += rg
    sums[1] += rg * rg
    sums[2] += yb2
    sums[3] += yb2 * yb2


@nb.njit(**_JIT)
def colour_stats8(img):
    """:func:`colour_stats` for uint8 RGB in exact integer arithmetic."""
    h, w, _ = img.shape
    hist = np.zeros(256, np.int64)
    s = np.zeros(4, np.int64)
    for i in range(h):
        for j in range(w):
            _add_colour8(np.int64(img[i, j, 0]), np.int64(img[i, j, 1]), np.int64(img[i, j, 2]), hist, s)
    return hist, float(s[0]), float(s[1]), 0.5 * s[2], 0.25 * s[3]


@nb.njit(**_JIT)
def pair_stats8(a, b):
    """:func:`colour_stats8` of two same-shape uint8 RGB images (histogram
    and the sums of :func:`_add_colour8` each) and the exact sum of their
    squared differences, in one pass over both."""
    h, w, _ = a.shape
    ha = np.zeros(256, np.int64)
    hb = np.zeros(256, np.int64)
    sa = np.zeros(4, np.int64)
    sb = np.zeros(4, np.int64)
    ssd = 0
    for i in range(h):
        for j in range(w):
            r, g, bb = np.int64(a[i, j, 0]), np.int64(a[i, j, 1]), np.int64(a[i, j, 2])
            r2, g2, b2 = np.int64(b[i, j, 0]), np.int64(b[i, j, 1]), np.int64(b[i, j, 2])
            _add_colour8(r, g, bb, ha, sa)
            _add_colour8(r2, g2, b2, hb, sb)
            d0, d1, d2 = r - r2, g - g2, bb - b2
            ssd += d0 * d0 + d1 * d1 + d2 * d2
    return ha, sa, hb, sb, ssd


@nb.njit(**_JIT)
def sum_sq_diff8(a, b):
    """Exact sum of squared differences of two uint8 arrays."""
    fa = a.reshape(-1)
    fb = b.reshape(-1)
    s = 0
    for i in range(fa.size):
        d = np.int64(fa[i]) - np.int64(fb[i])
        s += d * d
    return s


@nb.njit(**_JIT)
def _grey_row8(row, lut, out):
    """One row of :func:`grey_plane8`."""
    lr, lg, lb = lut[0], lut[1], lut[2]
    half = np.int32(1 << 19)
    for j in range(out.shape[0]):
        out[j] = np.uint8((lr[row[j, 0]] + lg[row[j, 1]] + lb[row[j, 2]] + half) >> 20)


@nb.njit(**_JIT)
def grey_plane8(img, lut, out):
    """Y of YIQ of uint8 RGB, rounded half up, through the tables ``lut``
    (:data:`Y8_LUT`)."""
    for i in range(img.shape[0]):
        _grey_row8(img[i], lut, out[i])


@nb.njit(**_JIT)
def grey_plane(img, scale, out):
    """The metrics' grey image: Y of YIQ of 0-255 values, rounded half up."""
    h, w, _ = img.shape
    for i in range(h):
        for j in range(w):
            y = WR * img[i, j, 0] * scale + WG * img[i, j, 1] * scale + WB * img[i, j, 2] * scale + 0.5
            out[i, j] = 0 if y < 0.0 else (255 if y >= 255.0 else np.uint8(y))


@nb.njit(**_JIT)
def sum_sq_diff(a, b, scale):
    """Sum of squared differences of two same-shape arrays on the 0-255 scale."""
    fa = a.reshape(-1)
    fb = b.reshape(-1)
    s = 0.0
    for i in range(fa.size):
        d = (np.float64(fa[i]) - np.float64(fb[i])) * scale
        s += d * d
    return s


@nb.njit(**_JIT)
def _sobel_row(r0, r1, r2, bb, bx2, by2, sm, df):
    """b, bx^2 and by^2 of the row ``r1`` between ``r0`` and ``r2`` (integer
    arithmetic), separably: column sums ``sm = r0 + 2 r1 + r2`` and
    differences ``df = r0 - r2`` first, then across the row.  ``sm``, ``df``
    and ``bb`` carry one replicated cell at each end (index ``j + 1`` is
    column ``j``), so the loops have no branches and vectorise."""
    w = r1.shape[0]
    for j in range(w):
        a = np.int32(r0[j])
        c = np.int32(r2[j])
        sm[j + 1] = a + 2 * np.int32(r1[j]) + c
        df[j + 1] = a - c
    sm[0], sm[w + 1], df[0], df[w + 1] = sm[1], sm[w], df[1], df[w]
    for j in range(w):
        gx = sm[j] - sm[j + 2]
        gy = df[j] + 2 * df[j + 1] + df[j + 2]
        x2 = gx * gx
        y2 = gy * gy
        bx2[j] = x2
        by2[j] = y2
        bb[j + 1] = x2 + y2
    bb[0], bb[w + 1] = bb[1], bb[w]


@nb.njit(**_JIT)
def _thin_row(bc, bp, bn, xc, yc, cutoff, thinning, orow):
    """One row of edge decisions (see :func:`sobel_thin`); returns its count."""
    w = orow.shape[0]
    c = 0
    if thinning:
        for j in range(w):  # branch-free, so that it vectorises
            b = bc[j + 1]
            ex = (xc[j] >= yc[j]) & (b > bc[j]) & (b >= bc[j + 2])
            ey = (yc[j] >= xc[j]) & (b > bp[j + 1]) & (b >= bn[j + 1])
            e = (b > cutoff) & (ex | ey)
            orow[j] = e
            c += e
    else:
        for j in range(w):
            e = bc[j + 1] > cutoff
            orow[j] = e
            c += e
    return c


@nb.njit(**_JIT)
def _edges(g, rgb, lut, from_rgb, cutoff, thinning, out):
    """The loop of :func:`sobel_thin` over the grey plane ``g``, or with
    ``from_rgb`` over grey rows made on the fly from uint8 RGB ``rgb``.
    Row k's grey levels and b live in slot ``k % 3`` of small ring buffers,
    so no grey plane or b plane is ever written."""
    h, w = out.shape
    bb = np.zeros((3, w + 2), np.int32)
    bx2 = np.zeros((3, w), np.int32)
    by2 = np.zeros((3, w), np.int32)
    sm = np.zeros(w + 2, np.int32)
    df = np.zeros(w + 2, np.int32)
    ring = np.zeros((3, w), np.uint8)
    if from_rgb and h > 0:
        _grey_row8(rgb[0], lut, ring[0])
    count = 0
    for k in range(h + 1):  # make b of row k, then decide row k - 1
        if k < h:
            if from_rgb:
                if k + 1 < h:
                    _grey_row8(rgb[k + 1], lut, ring[(k + 1) % 3])
                r0, r1, r2 = ring[max(k - 1, 0) % 3], ring[k % 3], ring[min(k + 1, h - 1) % 3]
            else:
                r0, r1, r2 = g[max(k - 1, 0)], g[k], g[min(k + 1, h - 1)]
            _sobel_row(r0, r1, r2, bb[k % 3], bx2[k % 3], by2[k % 3], sm, df)
            if k == 0:
                bb[2, :] = bb[0, :]  # above the first row: the first row (replicated border)
        else:
            bb[k % 3, :] = bb[(k - 1) % 3, :]  # below the last row: the last row
        i = k - 1
        if i >= 0:
            c = i % 3
            count += _thin_row(bb[c], bb[(i + 2) % 3], bb[(i + 1) % 3], bx2[c], by2[c], cutoff, thinning, out[i])
    return count


@nb.njit(**_JIT)
def sobel_thin(g, cutoff, thinning, out):
    """MATLAB ``edge(I, 'sobel', t)`` on integer grey levels ``g`` (uint8):
    Sobel sums with the unscaled kernel and replicated borders, candidates
    where ``b = bx^2 + by^2 > cutoff``, thinning to local maxima of b along x
    (where ``|bx| >= |by|``: strictly above the left neighbour, at least the
    right one) or along y (likewise up and down).  Writes the edge map into
    ``out`` (uint8 0/1) and returns the count.  Integer sums are exact, so
    ties on plateaus are real ties.  Beyond the border, b is the border's
    own (replicated), so a border pixel is never strictly above its outer
    neighbour."""
    return _edges(g, np.zeros((1, 1, 3), np.uint8), np.zeros((3, 256), np.int32), False, cutoff, thinning, out)


@nb.njit(**_JIT)
def sobel_thin_rgb8(rgb, lut, cutoff, thinning, out):
    """:func:`sobel_thin` of the metrics' grey levels of uint8 RGB (Y of YIQ
    through the tables ``lut``, :data:`Y8_LUT`), without a grey plane."""
    return _edges(np.zeros((1, 1), np.uint8), rgb, lut, True, cutoff, thinning, out)
