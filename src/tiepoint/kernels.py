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
def _level8(x, scale):
    """``round_half_up(x * scale)`` clipped to 0-255 (the half added in
    float64)."""
    v = x * scale + 0.5
    return np.uint8(np.int32(min(max(v, 0.0), 255.0)))


@nb.njit(**_JIT)
def levels8_plane(y, scale, out):
    """:func:`_level8` of every sample of ``y`` into uint8 ``out``."""
    fy = y.reshape(-1)
    fo = out.reshape(-1)
    for i in range(fy.size):
        fo[i] = _level8(fy[i], scale)


@nb.njit(**_JIT)
def _sigmoid1(x):
    """``S(x) = sqrt(x) / (sqrt(x) + 1 - x)`` of x clipped to [0, 1] (first
    paper, Eq. 2 as printed)."""
    x = min(max(x, np.float32(0.0)), np.float32(1.0))
    r = np.sqrt(x)
    return r / (r + (np.float32(1.0) - x))


@nb.njit(**_JIT)
def sigmoid_printed(y, out):
    """:func:`_sigmoid1` of every sample of ``y``."""
    fy = y.reshape(-1)
    fo = out.reshape(-1)
    for i in range(fy.size):
        fo[i] = _sigmoid1(fy[i])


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


# The metrics of uint8 RGB on row blocks split into planes (metrics.py feeds
# them): Y by exact integer arithmetic, the colourfulness sums from the nine
# first and second moments of R, G and B, the squared differences of a pair.
# The products are narrowed to 32 bits on purpose (a row segment of
# _SEGMENT pixels cannot overflow them), so that the loops vectorise eight
# lanes wide; the totals are int64.
_SEGMENT = 8192  # 8192 x 3 x 255^2 < 2^31: a segment's sums fit in int32


@nb.njit(**_JIT)
def _grey8(r, g, b):
    """The metrics' grey level of one uint8 RGB pixel:
    ``(298936 R + 587043 G + 114021 B + 500000) // 10^6``, Y of YIQ rounded
    half up, in uint32 (the largest sum, 2.555e8, fits)."""
    x = np.uint32(np.uint32(r) * np.uint32(IWR) + np.uint32(g) * np.uint32(IWG)
                  + np.uint32(b) * np.uint32(IWB) + np.uint32(500000))
    return np.uint8(x // np.uint32(1000000))


@nb.njit(**_JIT)
def _grey_levels_row(r, g, b, out):
    """:func:`_grey8` of a row segment of uint8 planes."""
    for j in range(r.shape[0]):
        out[j] = _grey8(r[j], g[j], b[j])


@nb.njit(**_JIT)
def _moments_row(r, g, b, m):
    """Add sum R, G, B, R^2, G^2, B^2, RG, RB, GB of one row segment to ``m``."""
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = np.int32(0)
    for j in range(r.shape[0]):
        x, y, z = np.int32(r[j]), np.int32(g[j]), np.int32(b[j])
        s0 = np.int32(s0 + x)
        s1 = np.int32(s1 + y)
        s2 = np.int32(s2 + z)
        s3 = np.int32(s3 + np.int32(x * x))
        s4 = np.int32(s4 + np.int32(y * y))
        s5 = np.int32(s5 + np.int32(z * z))
        s6 = np.int32(s6 + np.int32(x * y))
        s7 = np.int32(s7 + np.int32(x * z))
        s8 = np.int32(s8 + np.int32(y * z))
    m[0] += s0
    m[1] += s1
    m[2] += s2
    m[3] += s3
    m[4] += s4
    m[5] += s5
    m[6] += s6
    m[7] += s7
    m[8] += s8


@nb.njit(**_JIT)
def _ssd_segment(a, b):
    """Sum of squared differences of two 1-D uint8 segments of at most
    3 x _SEGMENT samples, in 32-bit lanes."""
    s = np.int32(0)
    for j in range(a.shape[0]):
        d = np.int32(a[j]) - np.int32(b[j])
        s = np.int32(s + np.int32(d * d))
    return np.int64(s)


@nb.njit(**_JIT)
def _hist_row(levels, sub):
    """Levels into four sub-histograms in turn (runs of one level do not
    wait on each other)."""
    w = levels.shape[0]
    w4 = w // 4 * 4
    for j in range(0, w4, 4):
        sub[0, np.uintp(levels[j])] += 1
        sub[1, np.uintp(levels[j + 1])] += 1
        sub[2, np.uintp(levels[j + 2])] += 1
        sub[3, np.uintp(levels[j + 3])] += 1
    for j in range(w4, w):
        sub[0, np.uintp(levels[j])] += 1


@nb.njit(**_JIT)
def colour_stats_planes8(r, g, b, sub, m, levels):
    """Add a block of uint8 planes to the grey histogram ``sub`` (4 x 256
    sub-histograms) and the moments ``m`` (9, int64); ``levels`` is a row
    buffer."""
    h, w = r.shape
    for i in range(h):
        for j0 in range(0, w, _SEGMENT):
            j1 = min(j0 + _SEGMENT, w)
            seg = levels[:j1 - j0]
            _grey_levels_row(r[i, j0:j1], g[i, j0:j1], b[i, j0:j1], seg)
            _hist_row(seg, sub)
            _moments_row(r[i, j0:j1], g[i, j0:j1], b[i, j0:j1], m)


@nb.njit(**_JIT)
def ssd_planes8(r, g, b, r2, g2, b2):
    """Exact sum of squared differences of two blocks of uint8 planes."""
    s = 0
    for p, q in ((r, r2), (g, g2), (b, b2)):
        for i in range(p.shape[0]):
            s += sum_sq_diff8(p[i], q[i])
    return s


@nb.njit(**_JIT)
def sum_sq_diff8(a, b):
    """Exact sum of squared differences of two same-shape contiguous uint8
    arrays, segment by segment (:func:`_ssd_segment`)."""
    fa = a.reshape(-1)
    fb = b.reshape(-1)
    step = 3 * _SEGMENT
    s = 0
    for j0 in range(0, fa.shape[0], step):
        s += _ssd_segment(fa[j0:j0 + step], fb[j0:j0 + step])
    return s


@nb.njit(**_JIT)
def _grey_row8(row, out):
    """:func:`_grey8` of one row of uint8 RGB (W x 3).  Indexing the row as
    flat bytes (``3 j``, ``3 j + 1``, ``3 j + 2``) lets the loop vectorise
    with interleaved loads; the same reads as ``row[j, c]`` do not, and
    table lookups cannot."""
    flat = row.reshape(-1)
    for j in range(out.shape[0]):
        out[j] = _grey8(flat[3 * j], flat[3 * j + 1], flat[3 * j + 2])


@nb.njit(**_JIT)
def grey_plane8(img, out):
    """Y of YIQ of uint8 RGB, rounded half up (the metrics' grey levels)."""
    for i in range(img.shape[0]):
        _grey_row8(img[i], out[i])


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
def _edges(g, rgb, from_rgb, cutoff, thinning, out):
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
        _grey_row8(rgb[0], ring[0])
    count = 0
    for k in range(h + 1):  # make b of row k, then decide row k - 1
        if k < h:
            if from_rgb:
                if k + 1 < h:
                    _grey_row8(rgb[k + 1], ring[(k + 1) % 3])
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
    return _edges(g, np.zeros((1, 1, 3), np.uint8), False, cutoff, thinning, out)


@nb.njit(**_JIT)
def sobel_thin_rgb8(rgb, cutoff, thinning, out):
    """:func:`sobel_thin` of the metrics' grey levels of uint8 RGB (Y of YIQ,
    :func:`_grey_row8`), without a grey plane."""
    return _edges(np.zeros((1, 1), np.uint8), rgb, True, cutoff, thinning, out)


# ------------------------------------------------------------------ CLAHE
# Zuiderveld's CLAHE with OpenCV's arithmetic (imgproc/src/clahe.cpp, 8-bit):
# integer tile histograms, the excess above the limit spread as a batch plus
# a strided residual, the cumulative sum times 255 / tile area in float32
# rounded half to even, and bilinear interpolation of the four nearest tile
# maps in float32.  tests/test_steps.py checks it against cv2.createCLAHE
# pixel for pixel, including tile grids that do not divide the image.


@nb.njit(**_JIT)
def clahe_luts(src, tiles_x, tiles_y, tile_w, tile_h, limit):
    """The 256-level map of every tile (row-major, ``tiles_y x tiles_x`` rows
    of 256) from the plane ``src`` (already padded to whole tiles) with the
    clip ``limit`` in pixels per bin (0: no clipping)."""
    luts = np.zeros((tiles_y * tiles_x, 256), np.uint8)
    scale = np.float32(255.0) / np.float32(tile_w * tile_h)
    sub = np.zeros((4, 256), np.int32)
    for t in range(tiles_y * tiles_x):
        r0 = (t // tiles_x) * tile_h
        c0 = (t % tiles_x) * tile_w
        sub[:] = 0
        for i in range(r0, r0 + tile_h):
            _hist_row(src[i, c0:c0 + tile_w], sub)
        hist = sub[0] + sub[1] + sub[2] + sub[3]
        if limit > 0:
            clipped = 0
            for k in range(256):
                if hist[k] > limit:
                    clipped += hist[k] - limit
                    hist[k] = limit
            batch = clipped // 256
            residual = clipped - batch * 256
            hist += batch
            if residual > 0:
                step = max(256 // residual, 1)
                k = 0
                while k < 256 and residual > 0:
                    hist[k] += 1
                    k += step
                    residual -= 1
        s = 0
        for k in range(256):
            s += hist[k]
            luts[t, k] = np.uint8(min(np.rint(np.float32(s) * scale), np.float32(255.0)))
    return luts


@nb.njit(**_JIT)
def _clahe_span(src, out, packed, xa, xa1, ya, ya1, buf):
    """One row's run of columns where the same four tile maps apply;
    ``packed[v]`` holds their four levels for input level v.  (Whole views
    and ``range(n)`` indices: Numba then knows no index is negative, and the
    second loop vectorises.)"""
    n = src.shape[0]
    for x in range(n):
        buf[x] = packed[np.uintp(src[x])]
    for x in range(n):
        q = buf[x]
        a = np.float32(np.int32(q & np.uint32(255)))
        b = np.float32(np.int32((q >> np.uint32(8)) & np.uint32(255)))
        c = np.float32(np.int32((q >> np.uint32(16)) & np.uint32(255)))
        d = np.float32(np.int32(q >> np.uint32(24)))
        res = (a * xa1[x] + b * xa[x]) * ya1 + (c * xa1[x] + d * xa[x]) * ya
        out[x] = np.uint8(np.int32(np.rint(res)))  # a convex mix of levels: never outside 0-255


@nb.njit(**_JIT)
def clahe_map(src, luts, tiles_x, tiles_y, tile_w, tile_h, out):
    """Every pixel of ``src`` through the bilinear mix of its four nearest
    tile maps (tile centres at half-tile offsets, clamped at the borders),
    into ``out``."""
    h, w = src.shape
    xa = np.empty(w, np.float32)
    xa1 = np.empty(w, np.float32)
    start = np.full(tiles_x + 1, w, np.int64)  # span s: columns whose left tile is s - 1
    stop = np.zeros(tiles_x + 1, np.int64)
    inv_w = np.float32(1.0) / np.float32(tile_w)
    for x in range(w):
        f = np.float32(x) * inv_w - np.float32(0.5)
        t1 = int(np.floor(f))
        xa[x] = f - np.float32(t1)
        xa1[x] = np.float32(1.0) - xa[x]
        start[t1 + 1] = min(start[t1 + 1], x)
        stop[t1 + 1] = max(stop[t1 + 1], x + 1)
    packed = np.empty((tiles_x + 1, 256), np.uint32)
    buf = np.empty(w, np.uint32)
    inv_h = np.float32(1.0) / np.float32(tile_h)
    band = -2
    for y in range(h):
        f = np.float32(y) * inv_h - np.float32(0.5)
        t1 = int(np.floor(f))
        ya = f - np.float32(t1)
        ya1 = np.float32(1.0) - ya
        if t1 != band:  # a new band of tile rows: pack its maps once
            band = t1
            p1 = max(t1, 0) * tiles_x
            p2 = min(t1 + 1, tiles_y - 1) * tiles_x
            for s in range(tiles_x + 1):
                c1 = max(s - 1, 0)
                c2 = min(s, tiles_x - 1)
                for v in range(256):
                    packed[s, v] = (np.uint32(luts[p1 + c1, v]) | (np.uint32(luts[p1 + c2, v]) << np.uint32(8))
                                    | (np.uint32(luts[p2 + c1, v]) << np.uint32(16))
                                    | (np.uint32(luts[p2 + c2, v]) << np.uint32(24)))
        for s in range(tiles_x + 1):
            if start[s] < stop[s]:
                a, b = start[s], stop[s]
                _clahe_span(src[y, a:b], out[y, a:b], packed[s], xa[a:b], xa1[a:b], ya, ya1, buf)


# ------------------------------------------------------------- uint8 RGB
# The same arithmetic as to_float_luma, sigmoid_printed, levels8_plane,
# apply_luma, channel_histograms, affine_clip and quantise, sample for
# sample, straight from uint8 RGB rows read as flat bytes (3 j, 3 j + 1,
# 3 j + 2), which vectorises with interleaved loads and stores; recomputing
# Y from the bytes is cheaper than storing and reading a float32 copy of the
# image.  methods/rgb8.py runs pipelines with them; tests/test_pipeline.py
# checks that the results are bit-identical to the float path.

_INV255 = np.float32(1.0 / 255.0)


@nb.njit(**_JIT)
def _luma8(f, j):
    """Y of YIQ of pixel j of flat uint8 RGB bytes, as :func:`to_float_luma`
    computes it."""
    return (np.float32(WR) * (np.float32(f[3 * j]) * _INV255) + np.float32(WG) * (np.float32(f[3 * j + 1]) * _INV255)
            + np.float32(WB) * (np.float32(f[3 * j + 2]) * _INV255))


@nb.njit(**_JIT)
def luma_levels8_rgb8(img, with_sigmoid, out):
    """Y of YIQ of uint8 RGB, optionally through the printed sigmoid
    (:func:`sigmoid_printed`), as 256 levels (:func:`levels8_plane`) into
    ``out`` (H x W)."""
    for i in range(img.shape[0]):
        f = img[i].reshape(-1)
        o = out[i]
        for j in range(o.shape[0]):
            x = _luma8(f, j)
            o[j] = _level8(_sigmoid1(x) if with_sigmoid else x, np.float32(255.0))


@nb.njit(**_JIT)
def luma_rgb8(img, out):
    """Y of YIQ of uint8 RGB as float32 (:func:`to_float_luma`'s ``y``)."""
    for i in range(img.shape[0]):
        f = img[i].reshape(-1)
        o = out[i]
        for j in range(o.shape[0]):
            o[j] = _luma8(f, j)


@nb.njit(**_JIT)
def _luma_row(f, y_new, new_scale, rows):
    """One row of :func:`apply_luma` from flat uint8 RGB bytes into the float
    rows ``rows`` (3 x W)."""
    rr, gg, bb = rows[0], rows[1], rows[2]
    over = False
    for j in range(rr.shape[0]):
        d = np.float32(y_new[j]) * new_scale - _luma8(f, j)
        fr = max(np.float32(f[3 * j]) * _INV255 + CR * d, _F0)
        fg = max(np.float32(f[3 * j + 1]) * _INV255 + CG * d, _F0)
        fb = max(np.float32(f[3 * j + 2]) * _INV255 + CB * d, _F0)
        rr[j] = fr
        gg[j] = fg
        bb[j] = fb
        over |= max(fr, max(fg, fb)) > _F1
    if over:  # MATLAB ntsc2rgb: a pixel above 1 is divided by its maximum (rare)
        for j in range(rr.shape[0]):
            m = max(rr[j], max(gg[j], bb[j]))
            if m > _F1:
                rr[j] /= m
                gg[j] /= m
                bb[j] /= m


@nb.njit(**_JIT)
def _bins_row(v, nbins, out):
    """Bin indices as :func:`channel_histograms` takes them (``nbins`` a power
    of two, so ``v * nbins`` is exact in float32 as in float64)."""
    top = nbins - 1
    fb = np.float32(nbins)
    for j in range(v.shape[0]):
        out[j] = np.uint16(min(np.int32(v[j] * fb), top))


@nb.njit(**_JIT)
def luma_histograms_rgb8(img, y_new, new_scale, nbins):
    """Histograms (``nbins`` bins over [0, 1], as :func:`channel_histograms`)
    of the R, G and B that :func:`apply_luma` gives from uint8 RGB and the
    new luminance ``y_new`` (times ``new_scale``): 3 x nbins, int64."""
    h, w, _ = img.shape
    hist = np.zeros((3, nbins), np.int64)
    rows = np.empty((3, w), np.float32)
    bins = np.empty(w, np.uint16)
    for i in range(h):
        _luma_row(img[i].reshape(-1), y_new[i], new_scale, rows)
        for c in range(3):
            _bins_row(rows[c], nbins, bins)
            hc = hist[c]
            for j in range(w):
                hc[np.uintp(bins[j])] += 1
    return hist


@nb.njit(**_JIT)
def luma_emit_rgb8(img, y_new, new_scale, lo, gain, stretch, out):
    """The R, G and B of :func:`apply_luma` from uint8 RGB, then (with
    ``stretch``) :func:`affine_clip` by ``lo`` and ``gain``, quantised as
    :func:`quantise` does, into the uint8 RGB image ``out`` (which may be
    ``img``: each row is read before it is written)."""
    h, w, _ = img.shape
    rows = np.empty((3, w), np.float32)
    for i in range(h):
        _luma_row(img[i].reshape(-1), y_new[i], new_scale, rows)
        o = out[i].reshape(-1)
        r0, r1, r2 = rows[0], rows[1], rows[2]
        if stretch:
            for j in range(w):
                o[3 * j] = _quantise8(min(max((r0[j] - lo) * gain, _F0), _F1))
                o[3 * j + 1] = _quantise8(min(max((r1[j] - lo) * gain, _F0), _F1))
                o[3 * j + 2] = _quantise8(min(max((r2[j] - lo) * gain, _F0), _F1))
        else:
            for j in range(w):
                o[3 * j] = _quantise8(r0[j])
                o[3 * j + 1] = _quantise8(r1[j])
                o[3 * j + 2] = _quantise8(r2[j])


@nb.njit(**_JIT)
def _quantise8(x):
    """:func:`quantise` of one sample already in [0, 1] (its clip is a no-op)."""
    return np.uint8(np.int32(np.float64(x) * 255.0 + 0.5))
