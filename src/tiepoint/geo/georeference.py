"""Georeferencing a model with control points and measuring real accuracy on
withheld check points (first paper, Table 4; OpenDroneMap issue 1302).

Each target is triangulated from its image observations in the registered
images (linear triangulation on undistorted rays, then Gauss-Newton on the
reprojection error); a similarity transform is fitted on the control points
(Umeyama's closed form inside a seeded three-point RANSAC, at least three
points) and applied; in ``bundle`` mode (the default) the control points
that fit it then enter a bundle adjustment with a prior on their surveyed
coordinates (:mod:`.bundle`).  Every target is triangulated again in the
georeferenced model, and the check points give
``E_XY = sqrt((x_m - x_c)^2 + (y_m - y_c)^2)`` and ``E_Z = |z_m - z_c|``
and their RMSE (docs/methods.md, section 10).  Control residuals are reported
apart: they are fit residuals, not accuracy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pycolmap

from .bundle import ControlTarget, adjust, copy_into
from .gcp import GcpFile, Target


class GeoError(ValueError):
    exit_status = 1  # the work failed (a fit), not the command line


@dataclass
class Triangulated:
    name: str
    xyz: np.ndarray | None
    views: int
    reprojection_error: float
    reason: str = ""
    views_used: list[tuple[str, float, float]] = field(default_factory=list)  # (image, pixel x, pixel y)


def _views(rec: pycolmap.Reconstruction, target: Target):
    """The usable views of a target, and ``(why, image)`` for each
    observation that is not one."""
    out, missing = [], []
    for o in target.observations:
        im = rec.find_image_with_name(o.image)
        if im is None:
            missing.append(("not in the model", o.image))
            continue
        if not im.has_pose:
            missing.append(("not registered", o.image))
            continue
        cam = rec.camera(im.camera_id)
        if not (0 <= o.x <= cam.width and 0 <= o.y <= cam.height):
            missing.append((f"pixel outside the {cam.width}x{cam.height} image", f"{o.image} ({o.x:g}, {o.y:g})"))
            continue
        out.append((np.asarray(im.cam_from_world().matrix(), float), cam, np.array([o.x, o.y], float), o.image))
    return out, missing


def _views_of(rec: pycolmap.Reconstruction, target: "ControlTarget"):
    """The views of a control target (its observations) in the registered
    images of ``rec``, as :func:`_views` gives them."""
    out = []
    for name, x, y in target.views:
        im = rec.find_image_with_name(name)
        if im is not None and im.has_pose:
            out.append((np.asarray(im.cam_from_world().matrix(), float), rec.camera(im.camera_id),
                        np.array([x, y], float), name))
    return out


def _too_few(target: Target, views, missing) -> str:
    """Why a target has fewer than two usable views: which images it is
    observed in, and what is wrong with each that was not used."""
    seen = ", ".join(dict.fromkeys(o.image for o in target.observations))
    groups: dict[str, list[str]] = {}
    for why, image in missing:
        groups.setdefault(why, []).append(image)
    usable = "none usable" if not views else f"only {views[0][3]} usable"
    detail = "; ".join(f"{why}: {', '.join(images)}" for why, images in groups.items())
    return f"observed in {seen}, {usable}" + (f" ({detail})" if detail else "") + "; needs 2 registered images"


def triangulate(rec: pycolmap.Reconstruction, target: Target, max_reprojection: float = 8.0) -> Triangulated:
    """The target from all its registered views; where that fails or leaves
    a reprojection error over ``max_reprojection`` pixels and three or more
    views exist, the best leave-one-out solution (the dropped image is
    named in ``reason``)."""
    views, missing = _views(rec, target)
    if len(views) < 2:
        return Triangulated(target.name, None, len(views), math.nan, _too_few(target, views, missing))
    best = _triangulate_views(target.name, views)
    if len(views) >= 3 and (best.xyz is None or best.reprojection_error > max_reprojection):
        tries = []
        for k in range(len(views)):
            t = _triangulate_views(target.name, views[:k] + views[k + 1:])
            if t.xyz is not None:
                tries.append((t.reprojection_error, k, t))
        if tries:
            err, k, t = min(tries, key=lambda x: x[0])
            if err <= max_reprojection:
                t.reason = f"observation in {views[k][3]} left out (inconsistent with the others)"
                return t
    if best.xyz is not None and best.reprojection_error > max_reprojection:
        return Triangulated(target.name, None, best.views, best.reprojection_error,
                            f"observations disagree: {best.reprojection_error:.1f} px reprojection error")
    return best


def _triangulate_views(name: str, views, iterations: int = 10) -> Triangulated:
    target_name = name
    rows = []
    for p, cam, uv, _ in views:
        xn = cam.cam_from_img(uv[None, :])[0]
        rows.append(xn[0] * p[2] - p[0])
        rows.append(xn[1] * p[2] - p[1])
    a = np.array(rows)
    x = np.linalg.svd(a)[2][-1]
    if abs(x[3]) < 1e-12:
        return Triangulated(target_name, None, len(views), math.nan, "rays are parallel")
    x = x[:3] / x[3]

    def residuals(pt):
        res = []
        for p, cam, uv, _ in views:
            pc = p[:, :3] @ pt + p[:, 3]
            if pc[2] <= 0:
                return None
            res.append(cam.img_from_cam(pc[None, :], False)[0] - uv)
        return np.concatenate(res)

    r = residuals(x)
    if r is None:
        return Triangulated(target_name, None, len(views), math.nan, "behind a camera")
    for _ in range(iterations):  # Gauss-Newton with a numeric Jacobian
        h = 1e-6 * max(1.0, float(np.linalg.norm(x)))
        jac = []
        for k in range(3):
            d = np.zeros(3)
            d[k] = h
            rk = residuals(x + d)
            if rk is None:
                break
            jac.append((rk - r) / h)
        if len(jac) < 3:
            break
        j = np.array(jac).T
        step = np.linalg.lstsq(j, -r, rcond=None)[0]
        x_new = x + step
        r_new = residuals(x_new)
        if r_new is None or np.linalg.norm(r_new) > np.linalg.norm(r):
            break
        x, r = x_new, r_new
        if np.linalg.norm(step) < 1e-10 * max(1.0, float(np.linalg.norm(x))):
            break
    err = float(np.sqrt(np.mean((r.reshape(-1, 2) ** 2).sum(1))))  # RMS of the pixel distances
    return Triangulated(target_name, x, len(views), err, views_used=[(v[3], float(v[2][0]), float(v[2][1]))
                                                                      for v in views])


def apply_transform(m: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return xyz @ m[:, :3].T + m[:, 3]


def umeyama(src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991) as a
    3x4 matrix; coplanar points are fine (copr's targets all have Z = 0,
    which pycolmap's ``estimate_sim3d`` rejects), collinear ones are not."""
    if len(src) < 3:
        return None
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    var = (a ** 2).sum() / len(src)
    cov = b.T @ a / len(src)
    u, d, vt = np.linalg.svd(cov)
    if var <= 0 or d[1] <= 1e-12 * max(d[0], 1e-300):  # rank below 2: collinear or coincident
        return None
    e = np.diag([1.0, 1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0])
    r = u @ e @ vt
    scale = float(np.trace(np.diag(d) @ e) / var)
    return np.c_[scale * r, mu_d - scale * r @ mu_s]


def robust_similarity(src: np.ndarray, dst: np.ndarray, threshold: float | None = None, floor: float = 0.05,
                      seed: int = 0, trials: int = 2000) -> tuple[np.ndarray | None, np.ndarray, float]:
    """A similarity that a wrong point cannot pull: ``(matrix, inlier
    mask, threshold)``.

    Three-point samples (all of them up to 12 points, else ``trials`` seeded
    ones) are fitted with :func:`umeyama`.  With a ``threshold``, the sample
    with the most points within it wins (RANSAC); without one, the sample
    whose median residual is least (least median of squares) sets the
    threshold to 2.5 robust standard deviations (1.4826 (1 + 5 / (n - 3))
    x that median: Rousseeuw and Leroy 1987, with their finite-sample
    correction for ``n`` points and a three-point sample), at least
    ``floor``.  The inliers are then fitted again.  Three points or
    fewer are all used."""
    n = len(src)
    if n <= 3:
        return umeyama(src, dst), np.ones(n, bool), threshold or floor
    rng = np.random.default_rng(seed)
    samples = [tuple(rng.choice(n, 3, replace=False)) for _ in range(trials)] if n > 12 else \
        [(i, j, k) for i in range(n) for j in range(i + 1, n) for k in range(j + 1, n)]
    fits = []
    for idx in samples:
        m = umeyama(src[list(idx)], dst[list(idx)])
        if m is not None:
            fits.append(np.linalg.norm(apply_transform(m, src) - dst, axis=1))
    if not fits:
        return None, np.zeros(n, bool), threshold or floor
    if threshold is None:
        err = min(fits, key=lambda e: float(np.median(e)))
        # Rousseeuw and Leroy's finite-sample factor: with few points, the median residual is one
        # of the sample's own, fitted ones
        threshold = max(floor, 2.5 * 1.4826 * (1.0 + 5.0 / (n - 3)) * float(np.median(err)))
        best = err <= threshold
    else:
        best = max((e <= threshold for e in fits), key=lambda inl: int(inl.sum()))
    if best.sum() < 3:
        return None, best, threshold
    return umeyama(src[best], dst[best]), best, threshold


MODES = ("bundle", "similarity")


def georeference(rec: pycolmap.Reconstruction, gcp: GcpFile, control: list[str], check: list[str],
                 max_error: float | None = None, seed: int = 0, mode: str = "bundle", std_xy: float | None = None,
                 std_z: float | None = None, flat_z_free: bool = True) -> tuple[dict[str, Any], pycolmap.Reconstruction]:
    """Fit the model to the control points and measure the check points:
    ``(accuracy record, georeferenced model)``.

    First a robust similarity on the triangulated control points;
    ``max_error`` is its inlier threshold in the file's units, by default
    from the data (least median of squares, at least 2 % of the control
    points' spread): a sparse model bends more than a similarity can follow,
    while a wrong coordinate is off by metres.  With ``mode="bundle"`` the
    control points that fit it then enter a bundle adjustment with their
    observations and a prior of ``std_xy`` / ``std_z`` (file units) on their
    surveyed coordinates (:mod:`.bundle`); where every target has the same
    Z (``gcp.flat_z``, as copr's all 0 over real relief), that Z is no
    survey and the heights are left to the images (``flat_z_free``).
    Every target is then
    triangulated in the georeferenced model: the check points give the
    accuracy, the control points their residuals.  ``transform`` is the
    3x4 similarity from the model's frame (for a cloud made before the
    adjustment: in bundle mode, the one closest to what the adjustment did
    to the tie points)."""
    if mode not in MODES:
        raise ValueError(f"gcp mode must be one of {', '.join(MODES)}, not {mode!r}")
    tri = {n: triangulate(rec, gcp.targets[n]) for n in sorted(set(control) | set(check))}
    ctrl = [n for n in control if tri[n].xyz is not None]
    if len(ctrl) < 3:
        why = "; ".join(f"{n}: {tri[n].reason}" for n in control if tri[n].xyz is None)
        raise GeoError(f"only {len(ctrl)} of {len(control)} control points could be triangulated "
                       f"({', '.join(ctrl) or 'none'}), the similarity needs 3"
                       + (f": {why}" if why else "") + _names_hint(rec, gcp))
    src = np.array([tri[n].xyz for n in ctrl])
    dst = np.array([gcp.targets[n].xyz for n in ctrl])
    spread = float(np.sqrt(((dst - dst.mean(0)) ** 2).sum(1).mean()))
    m, inliers, thr = robust_similarity(src, dst, max_error, max(0.02 * spread, 0.05), seed)
    if m is None:
        raise GeoError(f"no similarity fits three or more of the control points ({', '.join(ctrl)}) within "
                       f"{thr:.3g}; are they collinear, or is the threshold (--geo-max-error) too tight?")
    # work in a frame centred on the control points: UTM coordinates cost the solver and the
    # triangulation their precision
    origin = dst.mean(0)
    local = transformed(rec, np.c_[m[:, :3], m[:, 3] - origin])
    out: dict[str, Any] = {"method": f"gcp-{mode}"}
    if mode == "bundle":
        targets = [ControlTarget(n, gcp.targets[n].xyz - origin, apply_transform(m, tri[n].xyz[None])[0] - origin,
                                 tri[n].views_used) for i, n in enumerate(ctrl) if inliers[i]]
        z_free = gcp.flat_z and flat_z_free
        out["bundle"], out["control_std"] = _adjust_with_control(local, targets, std_xy, std_z, z_free)
        ids = sorted(local.points3D)
        before = np.array([rec.point3D(i).xyz for i in ids])
        after = np.array([local.point3D(i).xyz for i in ids])
        closest = umeyama(before, after) if len(ids) >= 3 else None
        m = m if closest is None else np.c_[closest[:, :3], closest[:, 3] + origin]
    scale = float(np.cbrt(np.linalg.det(m[:, :3])))
    moved = {n: triangulate(local, gcp.targets[n]) for n in tri}
    untriangulated = [{"name": n, "reason": t.reason} for n, t in sorted(moved.items()) if t.xyz is None]

    def point(n: str) -> dict[str, Any]:
        t = moved[n]
        got = t.xyz + origin
        want = gcp.targets[n].xyz
        return {"name": n, "x": float(got[0]), "y": float(got[1]), "z": float(got[2]),
                "e_xy": float(math.hypot(got[0] - want[0], got[1] - want[1])), "e_z": float(abs(got[2] - want[2])),
                "views": t.views, "reprojection_error": t.reprojection_error}

    checks = [point(n) for n in check if moved[n].xyz is not None]
    controls = [dict(point(n), inlier=bool(inliers[i])) for i, n in enumerate(ctrl) if moved[n].xyz is not None]
    used = [c for c in controls if c["inlier"]]

    def rmse(items, key):
        return float(math.sqrt(np.mean([c[key] ** 2 for c in items]))) if items else math.nan

    out.update({
        "control_names": sorted(control), "check_names": sorted(check),
        "rmse_xy": rmse(checks, "e_xy"), "rmse_z": rmse(checks, "e_z"),
        "control_rmse_xy": rmse(used, "e_xy"), "control_rmse_z": rmse(used, "e_z"),
        "check": checks, "control": controls,
        "rejected_control": [n for i, n in enumerate(ctrl) if not inliers[i]],
        "untriangulated": untriangulated, "max_error": thr, "scale": scale,
        "z_meaningful": not gcp.flat_z,
        "transform": m.tolist(),
    })
    if gcp.flat_z:
        out["note"] = "every target Z in the file is the same, so only XY accuracy means anything"
    if mode == "bundle" and not out["control_std"]["estimated"]:
        warning = control_disagrees(out["control_rmse_xy"], out["control_rmse_z"], out["bundle"]["std_xy"],
                                    out["bundle"]["std_z"])
        if warning:
            out["warning"] = warning
    geo = pycolmap.Reconstruction(local)
    geo.transform(pycolmap.Sim3d(1.0, pycolmap.Rotation3d(np.eye(3)), origin))
    return out, geo


#: control residuals above this many of the prior's standard deviations say the prior is not the control's accuracy
DISAGREE = 10.0
#: where the estimate of the control's accuracy starts (OpenSfM's priors: 1 cm XY, 10 cm Z), its bounds (file
#: units), how close two estimates in a row must be to have settled, and the most adjustments it takes
START_STD = (0.01, 0.1)
STD_BOUNDS = (1e-3, 1e3)
SETTLED, MAX_ADJUSTMENTS = 0.05, 8


def control_misfit(rec: pycolmap.Reconstruction, targets: list[ControlTarget]) -> tuple[float, float, int]:
    """The a posteriori standard deviations, per axis in XY and in Z, of
    the control targets about their surveyed positions, where the images
    alone put them (triangulated from their observations in ``rec``):
    ``sqrt(sum e^2 / dof)`` with the degrees of freedom a similarity leaves
    (2n - 4 in XY, n - 1 in Z); and n."""
    e = []
    for t in targets:
        views = _views_of(rec, t)
        tri = _triangulate_views(t.name, views) if len(views) >= 2 else None
        if tri is not None and tri.xyz is not None:
            e.append(tri.xyz - t.surveyed)
    n = len(e)
    if n < 3:
        return math.nan, math.nan, n
    e = np.asarray(e)
    return (float(math.sqrt((e[:, :2] ** 2).sum() / max(2 * n - 4, 1))),
            float(math.sqrt((e[:, 2] ** 2).sum() / max(n - 1, 1))), n)


def _adjust_with_control(local: pycolmap.Reconstruction, targets: list[ControlTarget], std_xy: float | None,
                         std_z: float | None, z_free: bool) -> tuple[dict[str, Any], dict[str, Any]]:
    """The bundle adjustment with the control (:func:`.bundle.adjust`), in
    place.  A standard deviation given is the prior as it is; one not given
    (None) is estimated from the data, as adjustment software does: adjust,
    take the a posteriori standard deviation of the control about where the
    images put it (:func:`control_misfit`) as the next prior, and again,
    until two in a row agree within :data:`SETTLED`.  Returns what the
    solver did and ``control_std``: the priors used, whether estimated, the
    adjustments it took and whether it settled."""
    fixed_xy, fixed_z = std_xy is not None, std_z is not None or z_free
    sx, sz = std_xy if fixed_xy else START_STD[0], (std_z if std_z is not None else START_STD[1])
    start = pycolmap.Reconstruction(local)
    history, settled = [], fixed_xy and fixed_z
    for k in range(1 if settled else MAX_ADJUSTMENTS):
        work = pycolmap.Reconstruction(start)
        solved = adjust(work, targets, sx, None if z_free else sz)
        history.append([sx, None if z_free else sz])
        if fixed_xy and fixed_z:
            break
        ex, ez, _ = control_misfit(work, targets)
        nx = sx if fixed_xy or not math.isfinite(ex) else min(max(ex, STD_BOUNDS[0]), STD_BOUNDS[1])
        nz = sz if fixed_z or not math.isfinite(ez) else min(max(ez, STD_BOUNDS[0]), STD_BOUNDS[1])
        if abs(nx / sx - 1) <= SETTLED and abs(nz / sz - 1) <= SETTLED:
            settled = True
            break
        sx, sz = nx, nz
    copy_into(local, work)
    return solved, {"xy": sx, "z": None if z_free else sz, "estimated": not (fixed_xy and fixed_z),
                    "adjustments": len(history), "settled": settled, "history": history}


def control_disagrees(rmse_xy: float, rmse_z: float, std_xy: float, std_z: float | None) -> str | None:
    """A warning where the control points, after the adjustment, lie further
    from where the images put them than their prior allows (RMS residual
    over ``DISAGREE`` standard deviations, XY or Z), else None.  Targets as
    good as the prior says end within a few of them (0.4 of them on the
    rendered lens survey); copr's hand-held-GPS targets under the default
    1 cm prior end 2.1 m off, 209 of them, and that prior then makes the
    check points worse than a similarity (docs/georeferencing.md)."""
    said = []
    if math.isfinite(rmse_xy) and rmse_xy > DISAGREE * std_xy:
        said.append(f"{rmse_xy:.3g} in XY, {rmse_xy / std_xy:.0f} times --gcp-std-xy {std_xy:.3g}")
    if std_z is not None and math.isfinite(rmse_z) and rmse_z > DISAGREE * std_z:
        said.append(f"{rmse_z:.3g} in Z, {rmse_z / std_z:.0f} times --gcp-std-z {std_z:.3g}")
    if not said:
        return None
    return ("after the adjustment the control points lie " + " and ".join(said)
            + " (RMS, the control file's units) from where the images put them: the control (its coordinates or "
              "its marks in the images) is not as good as its prior says, and a prior that tight bends the block onto its errors; give the targets' real "
              "accuracy (--gcp-std-xy, --gcp-std-z) or use --gcp-mode similarity")


def _names_hint(rec: pycolmap.Reconstruction, gcp: GcpFile) -> str:
    """A hint when no image the file names is in the model at all (another
    model, or names written with a folder)."""
    named = {o.image for t in gcp.targets.values() for o in t.observations}
    if any(rec.find_image_with_name(n) is not None for n in named):
        return ""
    example = next(iter(sorted(im.name for im in rec.images.values())), None)
    return (f" (none of the {len(named)} images that {gcp.path.name} names is in the model"
            + (f", whose images are named like {example})" if example else ", which has no images)"))


def transformed(rec: pycolmap.Reconstruction, matrix: list[list[float]]) -> pycolmap.Reconstruction:
    """A copy of the model in the georeferenced frame."""
    m = np.asarray(matrix, float)
    scale = float(np.cbrt(np.linalg.det(m[:, :3])))
    sim = pycolmap.Sim3d(scale, pycolmap.Rotation3d(m[:, :3] / scale), m[:, 3])
    out = pycolmap.Reconstruction(rec)
    out.transform(sim)
    return out
