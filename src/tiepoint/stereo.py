"""Multi-view stereo on the CPU: depth and normal maps from calibrated views.

Pure array functions (no files): a reference view and its source views, each
a grey float32 image with a pinhole matrix ``K`` and a world-to-camera pose
``(R, t)`` (``x_cam = R X + t``), give a depth map, a normal map and a
matching score per pixel.

The method is coarse-to-fine plane sweep with normalised cross-correlation
(Collins 1996, "A space-sweep approach to true multi-image matching"; the
NCC over a square window with its mean and variance from box filters):

1. At the coarsest level (longer side about ``coarse_size`` pixels) every
   fronto-parallel plane ``z = d`` of the reference camera, sampled
   uniformly in inverse depth so that neighbouring planes move a pixel by
   at most ``step_px`` in the source view that moves it most, warps each
   source into the reference frame by the plane homography
   ``H = K_s (R_rs + t_rs n^T / d) K_r^-1`` with ``n = (0, 0, 1)``
   (Hartley and Zisserman 2004, eq. 13.2).
2. At each finer level (twice the size) every pixel tries ``refine_steps``
   inverse depths around the upsampled estimate, each source sampled at the
   pixel's own hypothesis (so slanted surfaces are not forced flat).
3. The cost of a hypothesis is ``1 - NCC`` averaged over the best half of
   the source views (occluded or out-of-frame views drop out), and the
   winner is refined to sub-step precision by a parabola through its two
   neighbours.

The work at each level is a fixed number of image-sized warps and box
filters, so the cost per image grows linearly with its pixels.  A
geometric consistency filter (Schoenberger et al. 2016, "Pixelwise view
selection for unstructured multi-view stereo", section 4.3's forward-backward
reprojection) keeps a pixel only where enough other depth maps agree, and
normals come from the depth map's local point differences.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numba as nb
import numpy as np

from .methods.registry import Range
from .options import option


@dataclass
class StereoOptions:
    """Parameters of :func:`depth_map`; names follow COLMAP's PatchMatch
    options where the meaning is the same."""

    window_radius: int = option(4, "NCC window radius", valid=Range(1, 32))  # NCC window (2 r + 1) squared
    coarse_size: int = 320  # longer side of the coarsest level
    step_px: float = 1.0  # largest image motion between neighbouring sweep planes
    min_planes: int = 24
    max_planes: int = 192
    refine_steps: int = 9  # hypotheses per pixel at each finer level
    #: keep a pixel only if its NCC reaches this
    filter_min_ncc: float = option(0.5, "reject depths matched with a lower NCC", flag="--min-ncc", valid=Range(-1, 1))
    min_texture: float = 0.004  # and its window's grey standard deviation this
    filter_min_num_consistent: int = option(1, "other depth maps that must agree with a depth", flag="--min-consistent",
                                            valid=Range(0, 64))
    consistency_max_reproj: float = 1.0  # px, forward-backward
    consistency_max_depth: float = 0.01  # relative

    def __post_init__(self) -> None:
        if self.window_radius < 1 or self.refine_steps < 3 or self.min_planes < 3:
            raise ValueError("window_radius >= 1, refine_steps >= 3 and min_planes >= 3 are needed")
        if not 0 < self.step_px <= 8 or self.max_planes < self.min_planes:
            raise ValueError("step_px in (0, 8] and max_planes >= min_planes are needed")

    def todict(self) -> dict:
        return asdict(self)


@dataclass
class View:
    """One calibrated view: grey image (float32, [0, 1]), intrinsics, pose."""

    image: np.ndarray
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray

    def scaled(self, width: int, height: int) -> "View":
        h, w = self.image.shape
        sx, sy = width / w, height / h
        K = self.K.copy()
        K[0, :] *= sx
        K[1, :] *= sy
        K[0, 2] = (self.K[0, 2] + 0.5) * sx - 0.5  # pixel centres stay pixel centres
        K[1, 2] = (self.K[1, 2] + 0.5) * sy - 0.5
        img = cv2.resize(self.image, (width, height), interpolation=cv2.INTER_AREA) if (w, h) != (width, height) \
            else self.image
        return View(img, K, self.R, self.t)


def relative_pose(ref: View, src: View) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` taking reference-camera points to source-camera points."""
    r = src.R @ ref.R.T
    return r, src.t - r @ ref.t


def _warp(image: np.ndarray, hm: np.ndarray, size: tuple[int, int], flags: int) -> np.ndarray:
    """``cv2.warpPerspective`` on one OpenCV thread.  Its result depends on
    how the rows are split between threads (differences of 3e-8 that flip a
    winning plane now and then), so without this the depth maps would change
    with the machine's core count and with ``cv2.setNumThreads`` elsewhere
    in the process."""
    n = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return cv2.warpPerspective(image, hm, size, flags=flags, borderMode=cv2.BORDER_CONSTANT)
    finally:
        cv2.setNumThreads(n)


def plane_homography(ref: View, src: View, depth: float) -> np.ndarray:
    """Reference pixel -> source pixel through the plane ``z = depth`` of the
    reference camera (Hartley and Zisserman eq. 13.2)."""
    r, t = relative_pose(ref, src)
    n = np.array([0.0, 0.0, 1.0])
    return src.K @ (r + np.outer(t, n) / depth) @ np.linalg.inv(ref.K)


def _box(img: np.ndarray, r: int) -> np.ndarray:
    return cv2.boxFilter(img, cv2.CV_32F, (2 * r + 1, 2 * r + 1), borderType=cv2.BORDER_REFLECT)


class _Reference:
    """Window means and inverse standard deviations of the reference image."""

    def __init__(self, img: np.ndarray, r: int):
        self.img = img
        self.r = r
        self.mean = _box(img, r)
        var = np.maximum(_box(img * img, r) - self.mean * self.mean, 0.0)
        self.std = np.sqrt(var)


@nb.njit(cache=True, parallel=False, fastmath=False)
def _ncc_cost(mr, sr, ms, mss, mrs, valid, out):
    """Per pixel ``1 - NCC`` from box-filtered moments (2 where undefined)."""
    h, w = mr.shape
    for y in range(h):
        for x in range(w):
            if valid[y, x] < 0.999:
                out[y, x] = 2.0
                continue
            vs = mss[y, x] - ms[y, x] * ms[y, x]
            if vs <= 1e-10 or sr[y, x] <= 1e-5:
                out[y, x] = 2.0
                continue
            ncc = (mrs[y, x] - mr[y, x] * ms[y, x]) / (sr[y, x] * math.sqrt(vs))
            out[y, x] = 1.0 - min(max(ncc, -1.0), 1.0)


@nb.njit(cache=True)
def _centre_inside(hm, sw, sh, out):
    """1 where the homography ``hm`` maps the pixel into the source image."""
    h, w = out.shape
    for y in range(h):
        for x in range(w):
            zz = hm[2, 0] * x + hm[2, 1] * y + hm[2, 2]
            ok = 0
            if zz > 1e-12:
                su = (hm[0, 0] * x + hm[0, 1] * y + hm[0, 2]) / zz
                sv = (hm[1, 0] * x + hm[1, 1] * y + hm[1, 2]) / zz
                if 0 <= su <= sw - 1 and 0 <= sv <= sh - 1:
                    ok = 1
            out[y, x] = ok


def _window_inside(hm: np.ndarray, r: int, sw: int, sh: int, centre: np.ndarray) -> np.ndarray:
    """1.0 where the whole (2 r + 1) window around the pixel maps into the
    source image: the pixels that map inside, eroded by the window."""
    _centre_inside(hm, sw, sh, centre)
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    # beyond the reference image the box filters reflect it: count that as inside
    return cv2.erode(centre, k, borderType=cv2.BORDER_CONSTANT, borderValue=1).astype(np.float32)


def _source_cost(ref: _Reference, warped: np.ndarray, inside: np.ndarray | None = None,
                 valid: np.ndarray | None = None) -> np.ndarray:
    r = ref.r
    ms = _box(warped, r)
    mss = _box(warped * warped, r)
    mrs = _box(ref.img * warped, r)
    if valid is None:
        valid = _box(inside, r)
    out = np.empty_like(ms)
    _ncc_cost(ref.mean, ref.std, ms, mss, mrs, valid, out)
    return out


@nb.njit(cache=True)
def _best_half_mean(costs, out):
    """Per pixel, the mean of the better half (rounded up) of the defined
    costs along axis 0 (2, the worst, where none is defined)."""
    n, h, w = costs.shape
    buf = np.empty(n, np.float32)
    for y in range(h):
        for x in range(w):
            m = 0
            for i in range(n):  # insertion sort of the defined costs (n is small)
                c = costs[i, y, x]
                if c < 2.0:
                    k = m
                    while k > 0 and buf[k - 1] > c:
                        buf[k] = buf[k - 1]
                        k -= 1
                    buf[k] = c
                    m += 1
            if m == 0:
                out[y, x] = 2.0
                continue
            keep = (m + 1) // 2
            s = 0.0
            for i in range(keep):
                s += buf[i]
            out[y, x] = s / keep


def _aggregate(costs: np.ndarray) -> np.ndarray:
    out = np.empty(costs.shape[1:], np.float32)
    _best_half_mean(costs, out)
    return out


def depth_range(ref: View, points: np.ndarray, margin: float = 0.2) -> tuple[float, float]:
    """Depth range of the sparse ``points`` (world, N x 3) in front of the
    reference camera: 1st to 99th percentile widened by ``margin``."""
    z = (points @ ref.R.T + ref.t)[:, 2]
    z = z[z > 0]
    if z.size < 3:
        raise ValueError("fewer than three sparse points in front of the camera")
    lo, hi = np.percentile(z, [1, 99])
    return float(lo * (1 - margin)), float(hi * (1 + margin))


def _sweep_planes(ref: View, srcs: list[View], dmin: float, dmax: float, opts: StereoOptions) -> np.ndarray:
    """Inverse depths of the sweep planes, far to near."""
    h, w = ref.image.shape
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0, 1.0])
    motion = 0.0
    for s in srcs:
        a = plane_homography(ref, s, dmin) @ centre
        b = plane_homography(ref, s, dmax) @ centre
        motion = max(motion, float(np.hypot(*(a[:2] / a[2] - b[:2] / b[2]))))
    n = int(np.clip(math.ceil(motion / opts.step_px) + 1, opts.min_planes, opts.max_planes))
    return np.linspace(1.0 / dmax, 1.0 / dmin, n)


def _parabola(c0: np.ndarray, c1: np.ndarray, c2: np.ndarray) -> np.ndarray:
    """Offset (in steps, within [-0.5, 0.5]) of the minimum of the parabola
    through costs at -1, 0, +1."""
    den = c0 - 2.0 * c1 + c2
    off = np.where(den > 1e-9, 0.5 * (c0 - c2) / np.where(den > 1e-9, den, 1.0), 0.0)
    return np.clip(off, -0.5, 0.5)


def _winner(vol: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel, the index of the lowest cost along axis 0, its sub-step
    offset (a parabola through it and its neighbours; 0 at either end) and
    the cost itself."""
    n = len(vol)
    best = np.argmin(vol, axis=0)
    c1 = np.take_along_axis(vol, best[None], 0)[0]
    c0 = np.take_along_axis(vol, np.maximum(best - 1, 0)[None], 0)[0]
    c2 = np.take_along_axis(vol, np.minimum(best + 1, n - 1)[None], 0)[0]
    inner = (best > 0) & (best < n - 1)
    return best, np.where(inner, _parabola(c0, c1, c2), 0.0), c1


def _sweep(ref: View, srcs: list[View], inv_depths: np.ndarray, opts: StereoOptions):
    rr = _Reference(ref.image, opts.window_radius)
    h, w = ref.image.shape
    vol = np.empty((len(inv_depths), h, w), np.float32)
    costs = np.empty((len(srcs), h, w), np.float32)
    centre = np.empty((h, w), np.uint8)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    for k, q in enumerate(inv_depths):
        for i, s in enumerate(srcs):
            hm = plane_homography(ref, s, 1.0 / q)
            warped = _warp(s.image, hm, (w, h), flags)
            valid = _window_inside(hm, opts.window_radius, s.image.shape[1], s.image.shape[0], centre)
            costs[i] = _source_cost(rr, warped, valid=valid)
        vol[k] = _aggregate(costs)
    best, off, c1 = _winner(vol)
    step = inv_depths[1] - inv_depths[0]
    return (inv_depths[best] + off * step).astype(np.float32), c1, rr.std, float(step)


def _pixel_rays(K: np.ndarray, w: int, h: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    kinv = np.linalg.inv(K).astype(np.float32)
    return np.stack([kinv[0, 0] * u + kinv[0, 1] * v + kinv[0, 2],
                     kinv[1, 1] * v + kinv[1, 2], np.ones_like(u)])


def _refine(ref: View, srcs: list[View], inv_depth: np.ndarray, step: float, opts: StereoOptions):
    """Per-pixel hypotheses around ``inv_depth`` (``refine_steps`` of
    ``step``), each source sampled at the pixel's own depth."""
    rr = _Reference(ref.image, opts.window_radius)
    h, w = ref.image.shape
    rays = _pixel_rays(ref.K, w, h)
    n = opts.refine_steps
    offsets = np.arange(n, dtype=np.float32) - (n - 1) / 2.0
    vol = np.empty((n, h, w), np.float32)
    costs = np.empty((len(srcs), h, w), np.float32)
    geo = []
    for s in srcs:
        r, t = relative_pose(ref, s)
        m = (s.K @ r).astype(np.float32)
        kt = (s.K @ t).astype(np.float32)
        a = np.tensordot(m, rays, 1)  # source homogeneous pixel per unit depth
        geo.append((a, kt))
    for k, o in enumerate(offsets):
        q = np.maximum(inv_depth + o * step, 1e-6).astype(np.float32)
        for i, (s, (a, kt)) in enumerate(zip(srcs, geo)):
            # x_s ~ a * z + kt = (a + kt q) / q
            x = a[0] + kt[0] * q
            y = a[1] + kt[1] * q
            zz = a[2] + kt[2] * q
            ok = zz > 1e-9
            zz = np.where(ok, zz, 1.0)
            mx = np.where(ok, x / zz, -1e4).astype(np.float32)
            my = np.where(ok, y / zz, -1e4).astype(np.float32)
            warped = cv2.remap(s.image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            sh, sw = s.image.shape
            inside = ((mx >= 0) & (my >= 0) & (mx <= sw - 1) & (my <= sh - 1)).astype(np.float32)
            costs[i] = _source_cost(rr, warped, inside)
        vol[k] = _aggregate(costs)
    best, off, c1 = _winner(vol)
    q = inv_depth + (offsets[best] + off) * step
    return np.maximum(q, 1e-6).astype(np.float32), c1, rr.std


def depth_map(ref: View, srcs: list[View], depth_min: float, depth_max: float,
              opts: StereoOptions | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Depth (0 where rejected) and NCC score of every reference pixel,
    at the reference image's size (see the module docstring)."""
    opts = opts or StereoOptions()
    if not srcs:
        raise ValueError("no source views")
    if not 0 < depth_min < depth_max:
        raise ValueError(f"bad depth range {depth_min}..{depth_max}")
    h, w = ref.image.shape
    levels = max(0, int(math.ceil(math.log2(max(w, h) / opts.coarse_size)))) if max(w, h) > opts.coarse_size else 0
    sizes = [(max(8, round(w / 2 ** lv)), max(8, round(h / 2 ** lv))) for lv in range(levels, -1, -1)]

    def level(lw: int, lh: int) -> tuple[View, list[View]]:  # the views at one pyramid level
        return ref.scaled(lw, lh), [s.scaled(max(8, round(s.image.shape[1] * lw / w)),
                                             max(8, round(s.image.shape[0] * lh / h))) for s in srcs]

    cref, csrcs = level(*sizes[0])
    planes = _sweep_planes(cref, csrcs, depth_min, depth_max, opts)
    inv, cost, std, step = _sweep(cref, csrcs, planes, opts)
    for lw, lh in sizes[1:]:
        lref, lsrcs = level(lw, lh)
        inv = cv2.resize(inv, (lw, lh), interpolation=cv2.INTER_NEAREST)
        step *= 0.5
        inv, cost, std = _refine(lref, lsrcs, inv, step, opts)
    ncc = 1.0 - cost
    keep = (ncc >= opts.filter_min_ncc) & (std >= opts.min_texture) & (inv >= 1.0 / depth_max * 0.999) & \
        (inv <= 1.0 / depth_min * 1.001)
    depth = np.where(keep, 1.0 / np.maximum(inv, 1e-12), 0.0).astype(np.float32)
    return depth, ncc.astype(np.float32)


def normal_map(depth: np.ndarray, K: np.ndarray, radius: int = 2) -> np.ndarray:
    """Unit normals (H x W x 3, camera frame, facing the camera) from the
    cross product of the point map's differences over ``radius`` pixels;
    zero where a neighbour is missing."""
    h, w = depth.shape
    rays = _pixel_rays(K, w, h)
    pts = rays * depth[None]
    valid = depth > 0
    r = radius
    dx = np.zeros_like(pts)
    dy = np.zeros_like(pts)
    dx[:, :, r:-r] = pts[:, :, 2 * r:] - pts[:, :, :-2 * r]
    dy[:, r:-r, :] = pts[:, 2 * r:, :] - pts[:, :-2 * r, :]
    ok = np.zeros_like(valid)
    ok[r:-r, r:-r] = (valid[r:-r, 2 * r:] & valid[r:-r, :-2 * r] & valid[2 * r:, r:-r] & valid[:-2 * r, r:-r]
                      & valid[r:-r, r:-r])
    n = np.cross(dx, dy, axis=0)
    norm = np.linalg.norm(n, axis=0)
    ok &= norm > 0
    n = n / np.where(ok, norm, 1.0)
    facing = np.sum(n * pts, axis=0) > 0  # pointing away from the camera: flip
    n = np.where(facing[None], -n, n)
    n[:, ~ok] = 0.0
    return np.ascontiguousarray(n.transpose(1, 2, 0)).astype(np.float32)


@nb.njit(cache=True)
def _mat3(m, x, y, z):
    """``m @ (x, y, z)`` for a 3 x 3 matrix, term by term in a fixed order."""
    return (m[0, 0] * x + m[0, 1] * y + m[0, 2] * z,
            m[1, 0] * x + m[1, 1] * y + m[1, 2] * z,
            m[2, 0] * x + m[2, 1] * y + m[2, 2] * z)


@nb.njit(cache=True)
def _backproject(kinv, x, y, z):
    """Camera coordinates of pixel (x, y) at depth z (``kinv`` upper triangular)."""
    return (kinv[0, 0] * x + kinv[0, 1] * y + kinv[0, 2]) * z, (kinv[1, 1] * y + kinv[1, 2]) * z, z


@nb.njit(cache=True)
def _project(k, x, y, z):
    """Pixel of camera point (x, y, z) (``k`` upper triangular)."""
    return k[0, 0] * x / z + k[0, 1] * y / z + k[0, 2], k[1, 1] * y / z + k[1, 2]


@nb.njit(cache=True)
def _consistency(depth, K, kinv, R, t, others_depth, others_K, others_kinv, others_R, others_t, max_reproj, max_rel,
                 min_count):
    """Forward-backward check of every pixel against the other depth maps."""
    h, w = depth.shape
    out = np.zeros_like(depth)
    rt = R.T
    for y in range(h):
        for x in range(w):
            z = depth[y, x]
            if z <= 0:
                continue
            # reference camera -> world
            cx, cy, cz = _backproject(kinv, x, y, z)
            px, py, pz = cx - t[0], cy - t[1], cz - t[2]
            wx, wy, wz = _mat3(rt, px, py, pz)
            count = 0
            for j in range(len(others_depth)):
                d2 = others_depth[j]
                K2, R2, t2 = others_K[j], others_R[j], others_t[j]
                sx, sy, sz = _mat3(R2, wx, wy, wz)
                sx, sy, sz = sx + t2[0], sy + t2[1], sz + t2[2]
                if sz <= 0:
                    continue
                u, v = _project(K2, sx, sy, sz)
                iu, iv = int(round(u)), int(round(v))
                if iu < 0 or iv < 0 or iu >= d2.shape[1] or iv >= d2.shape[0]:
                    continue
                z2 = d2[iv, iu]
                if z2 <= 0:
                    continue
                # back from the other view with its own depth
                k2inv = others_kinv[j]
                qx, qy, qz = _backproject(k2inv, iu, iv, z2)
                qx, qy, qz = qx - t2[0], qy - t2[1], qz - t2[2]
                ex, ey, ez = _mat3(R2.T, qx, qy, qz)
                rx, ry, rz = _mat3(R, ex, ey, ez)
                rx, ry, rz = rx + t[0], ry + t[1], rz + t[2]
                if rz <= 0:
                    continue
                u2, v2 = _project(K, rx, ry, rz)
                if (u2 - x) ** 2 + (v2 - y) ** 2 <= max_reproj ** 2 and abs(rz - z) <= max_rel * z:
                    count += 1
            if count >= min_count:
                out[y, x] = z
    return out


def consistent(depth: np.ndarray, view: View, others: list[tuple[np.ndarray, View]],
               opts: StereoOptions | None = None) -> np.ndarray:
    """``depth`` with the pixels that fewer than ``filter_min_num_consistent``
    of ``others`` (their depth maps and views) confirm set to 0."""
    opts = opts or StereoOptions()
    if not others:
        return np.zeros_like(depth)
    f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    od = nb.typed.List([np.ascontiguousarray(d, dtype=np.float32) for d, _ in others])
    ok = nb.typed.List([f64(v.K) for _, v in others])
    oki = nb.typed.List([f64(np.linalg.inv(v.K)) for _, v in others])
    orr = nb.typed.List([f64(v.R) for _, v in others])
    ot = nb.typed.List([f64(v.t) for _, v in others])
    return _consistency(np.ascontiguousarray(depth, dtype=np.float32), f64(view.K), f64(np.linalg.inv(view.K)),
                        f64(view.R), f64(view.t), od, ok, oki, orr, ot, float(opts.consistency_max_reproj), float(opts.consistency_max_depth),
                        int(opts.filter_min_num_consistent))
