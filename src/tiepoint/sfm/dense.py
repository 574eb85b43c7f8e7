"""The dense stage: undistortion, depth and normal maps, fusion, Poisson mesh.

    DENSE/                      a COLMAP dense workspace
      images/                   undistorted images that give the colours
      match/                    undistorted images that are matched (when
                                they differ from the colour images)
      sparse/                   the undistorted sparse model
      stereo/depth_maps/NAME.{photometric,geometric}.bin
      stereo/normal_maps/NAME.{photometric,geometric}.bin
      stereo/fusion.cfg
      fused.ply                 the dense cloud (COLMAP stereo fusion)
      meshed-poisson.ply        its Poisson surface

Undistortion, fusion and meshing are pycolmap's.  Depth maps come from
:mod:`tiepoint.stereo` on the CPU (each image against its best sources:
most shared sparse points seen at a useful triangulation angle), or, where
``pycolmap.has_cuda`` and the backend allows, from COLMAP's own PatchMatch
(Schoenberger et al. 2016).  The photometric maps are checked against each
other (forward-backward reprojection) into the geometric maps that fusion
reads, as COLMAP's ``geom_consistency`` does.
"""

from __future__ import annotations

import math
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import pycolmap

from .. import stereo
from ..methods.registry import Range
from ..options import option
from ..runtime import pool_size, process_pool
from ..io.colmap_arrays import ply_counts, read_colmap_array, write_colmap_array

BACKENDS = ("auto", "cpu", "cuda")


class DenseError(Exception):
    exit_status = 1  # the work failed


@dataclass
class DenseOptions:
    """What a photogrammetrist sets for the dense stage.

    ``max_image_size`` bounds the undistorted images (and so the depth
    maps); ``num_sources`` source views per depth map, each seeing at least
    ``min_shared_points`` of the reference's sparse points at a triangulation
    angle of ``min_triangulation_angle`` degrees or more.  Fusion and Poisson
    options are COLMAP's (``poisson_depth`` and ``poisson_trim`` are the
    second paper's meshing parameters).
    """

    max_image_size: int = option(1000, "longest side of the undistorted images and depth maps",
                                 flag="--dense-max-image-size", dest="dense_max_image_size", valid=Range(64))
    num_sources: int = option(4, "source images per depth map, chosen by shared sparse points", flag="--sources",
                              valid=Range(1, 64))
    min_triangulation_angle: float = 3.0
    min_shared_points: int = 20
    #: auto: COLMAP's CUDA PatchMatch where pycolmap has CUDA
    backend: str = option("cpu", "depth maps on the CPU (Tiepoint's plane sweep) or with COLMAP's CUDA PatchMatch; "
                          "auto uses CUDA when pycolmap has it (the CUDA path has not run on a GPU here, so cpu is "
                          "the default)", choices=BACKENDS)
    jobs: int = 1
    stereo: stereo.StereoOptions = field(default_factory=stereo.StereoOptions)
    fusion_min_num_pixels: int = option(2, "depth map pixels a fused point needs (COLMAP's min_num_pixels)",
                                        flag="--fusion-min-pixels", valid=Range(1))
    fusion_max_reproj_error: float = 2.0
    fusion_max_depth_error: float = 0.01
    fusion_max_normal_error: float = 20.0
    mesh: bool = option(True, "skip the Poisson mesh", off="--no-mesh")
    poisson_depth: int = option(10, "Poisson octree depth", valid=Range(1, 16))
    poisson_trim: float = option(7.0, "Poisson trim: drop surface where the point density is low", valid=Range(0, 100))
    poisson_point_weight: float = 1.0

    def __post_init__(self) -> None:
        if isinstance(self.stereo, dict):
            self.stereo = stereo.StereoOptions(**self.stereo)
        if self.backend not in BACKENDS:
            raise ValueError(f"dense backend {self.backend!r} is not one of {', '.join(BACKENDS)}")
        if self.num_sources < 1 or self.fusion_min_num_pixels < 1:
            raise ValueError("num_sources and fusion_min_num_pixels must be at least 1")
        if self.max_image_size < 64:
            raise ValueError("dense max_image_size must be at least 64")
        if not 1 <= self.poisson_depth <= 16:
            raise ValueError("poisson_depth must be in 1..16")

    def todict(self) -> dict[str, Any]:
        d = asdict(self)
        d["stereo"] = self.stereo.todict()
        return d

    def uses_cuda(self) -> bool:
        if self.backend == "cuda" and not pycolmap.has_cuda:
            raise DenseError("dense backend 'cuda' asked for, but this pycolmap was built without CUDA")
        return self.backend == "cuda" or (self.backend == "auto" and pycolmap.has_cuda)


# ---------------------------------------------------------------- views


def _grey(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise DenseError(f"{path}: cannot read the undistorted image")
    return img.astype(np.float32) / 255.0


def _view(rec: pycolmap.Reconstruction, image_id: int, folder: Path | None) -> stereo.View:
    """Image ``image_id`` as a stereo view, its grey pixels read from
    ``folder`` (or left blank where only the camera is needed)."""
    im = rec.image(image_id)
    cam = rec.camera(im.camera_id)
    pose = im.cam_from_world()
    if folder is None:
        img = np.zeros((cam.height, cam.width), np.float32)
    else:
        img = _grey(folder / im.name)
        if img.shape != (cam.height, cam.width):
            raise DenseError(f"{folder / im.name}: {img.shape[1]}x{img.shape[0]} pixels, "
                             f"but the undistorted camera is {cam.width}x{cam.height}")
    K = np.asarray(cam.calibration_matrix(), dtype=np.float64)
    return stereo.View(img, K, np.asarray(pose.rotation.matrix(), float), np.asarray(pose.translation, float))


def select_sources(rec: pycolmap.Reconstruction, num_sources: int, min_angle_deg: float,
                   min_shared: int) -> dict[int, list[int]]:
    """For each registered image, its source images: candidates share at
    least ``min_shared`` sparse points with it whose rays meet at
    ``min_angle_deg`` or more (a baseline that gives depth); they are picked
    greedily by coverage, each point counting ``1 / (1 + k)`` where ``k``
    sources already chosen see it, so that the sources cover the whole
    image rather than pile up on its best-seen part.  Ties go to the lower
    image id.  The relation is then made symmetric (an image chosen as a
    source gets its reference as a source too), so some images have more
    than ``num_sources``."""
    centres = {i: np.asarray(rec.image(i).projection_center(), float) for i in rec.reg_image_ids()}
    cos_max = math.cos(math.radians(min_angle_deg))
    shared: dict[int, dict[int, list[int]]] = {i: {} for i in centres}  # ref -> source -> point ids
    for pid, p in rec.points3D.items():
        ids = sorted({el.image_id for el in p.track.elements})
        if len(ids) < 2:
            continue
        x = np.asarray(p.xyz, float)
        rays = np.array([centres[i] - x for i in ids])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        cos = rays @ rays.T
        for a in range(len(ids)):
            for b in range(a + 1, len(ids)):
                if cos[a, b] <= cos_max:
                    shared[ids[a]].setdefault(ids[b], []).append(pid)
                    shared[ids[b]].setdefault(ids[a], []).append(pid)
    out: dict[int, list[int]] = {}
    for i in sorted(centres):
        cands = {j: pts for j, pts in shared[i].items() if len(pts) >= min_shared}
        seen: dict[int, int] = {}
        chosen: list[int] = []
        while cands and len(chosen) < num_sources:
            gain = {j: sum(1.0 / (1 + seen.get(q, 0)) for q in pts) for j, pts in cands.items()}
            best = min(gain, key=lambda j: (-gain[j], j))
            chosen.append(best)
            for q in cands.pop(best):
                seen[q] = seen.get(q, 0) + 1
        out[i] = chosen
    # symmetric: a part of the scene that only i and j see needs a depth in
    # both maps to pass the consistency check and fusion
    for i in sorted(out):
        for j in out[i]:
            if i not in out[j] and len(shared[j].get(i, ())) >= min_shared:
                out[j].append(i)
    return out


def _points_of(rec: pycolmap.Reconstruction, image_id: int) -> np.ndarray:
    im = rec.image(image_id)
    pts = [rec.point3D(p.point3D_id).xyz for p in im.points2D if p.has_point3D()]
    return np.asarray(pts, float).reshape(-1, 3)


# ---------------------------------------------------------------- stage


def _map_paths(dense: Path, name: str, kind: str) -> tuple[Path, Path]:
    return (dense / "stereo" / "depth_maps" / f"{name}.{kind}.bin",
            dense / "stereo" / "normal_maps" / f"{name}.{kind}.bin")


def _photometric_job(job: tuple) -> None:
    dense, match, image_id, sources, opts = job
    rec = pycolmap.Reconstruction(dense / "sparse")
    ref = _view(rec, image_id, match)
    dmin, dmax = stereo.depth_range(ref, _points_of(rec, image_id))
    depth, _ = stereo.depth_map(ref, [_view(rec, j, match) for j in sources], dmin, dmax, opts.stereo)
    dpath, npath = _map_paths(dense, rec.image(image_id).name, "photometric")
    write_colmap_array(dpath, depth)
    write_colmap_array(npath, stereo.normal_map(depth, ref.K))


def _geometric_job(job: tuple) -> None:
    dense, image_id, sources, opts = job
    rec = pycolmap.Reconstruction(dense / "sparse")
    name = rec.image(image_id).name
    depth = read_colmap_array(_map_paths(dense, name, "photometric")[0])
    others = [(read_colmap_array(_map_paths(dense, rec.image(j).name, "photometric")[0]), _view(rec, j, None))
              for j in sources]
    view = _view(rec, image_id, None)
    geo = stereo.consistent(depth, view, others, opts.stereo)
    dpath, npath = _map_paths(dense, name, "geometric")
    write_colmap_array(dpath, geo)
    write_colmap_array(npath, stereo.normal_map(geo, view.K))


def _pool_map(func: Callable, jobs: list, workers: int) -> list:
    workers = pool_size(workers, len(jobs))
    if workers <= 1:
        return [func(j) for j in jobs]
    with process_pool(workers) as pool:
        return list(pool.map(func, jobs))


def undistort(model: Path, images: Path, out: Path, max_image_size: int) -> None:
    """pycolmap's undistorter into a fresh ``out`` (a COLMAP dense workspace)."""
    part = out.with_name(out.name + ".part")
    shutil.rmtree(part, ignore_errors=True)
    part.parent.mkdir(parents=True, exist_ok=True)
    uo = pycolmap.UndistortCameraOptions()
    uo.max_image_size = max_image_size
    pycolmap.undistort_images(part, model, images, undistort_options=uo, num_threads=1)
    if not (part / "sparse").is_dir():
        raise DenseError(f"undistortion of {model} with images from {images} wrote nothing")
    shutil.rmtree(out, ignore_errors=True)
    part.replace(out)


def dense_reconstruct(model: Path, match_images: Path, colour_images: Path, out: Path,
                      opts: DenseOptions | None = None, log: Callable[[str], None] = lambda m: None) -> dict[str, Any]:
    """Dense cloud and mesh of the sparse ``model`` (see the module
    docstring); depth from ``match_images``, colours from ``colour_images``.
    Returns the measures: dense points, mesh vertices and faces, seconds per
    step, and the paths."""
    opts = opts or DenseOptions()
    out = Path(out)
    t0 = time.perf_counter()
    seconds: dict[str, float] = {}
    undistort(Path(model), Path(colour_images), out, opts.max_image_size)
    match = out / "images"
    if Path(match_images).resolve() != Path(colour_images).resolve():
        tmp = out / "match.undistort"
        undistort(Path(model), Path(match_images), tmp, opts.max_image_size)
        (tmp / "images").replace(out / "match")
        shutil.rmtree(tmp)
        match = out / "match"
    seconds["undistort"] = time.perf_counter() - t0
    rec = pycolmap.Reconstruction(out / "sparse")
    if rec.num_reg_images() < 2:
        raise DenseError(f"{model}: fewer than two registered images, nothing to match")
    t = time.perf_counter()
    sources = select_sources(rec, opts.num_sources, opts.min_triangulation_angle, opts.min_shared_points)
    ids = [i for i in sorted(sources) if sources[i]]
    cuda = opts.uses_cuda()
    if cuda:
        _patch_match_cuda(out, match, rec, sources, opts)
        seconds["depth_maps"] = time.perf_counter() - t
    else:
        _pool_map(_photometric_job, [(out, match, i, sources[i], opts) for i in ids], opts.jobs)
        seconds["depth_maps"] = time.perf_counter() - t
        t = time.perf_counter()
        _pool_map(_geometric_job, [(out, i, sources[i], opts) for i in ids], opts.jobs)
        seconds["consistency"] = time.perf_counter() - t
    # fusion reads the images listed in stereo/fusion.cfg
    names = [rec.image(i).name for i in ids]
    (out / "stereo" / "fusion.cfg").write_text("".join(n + "\n" for n in names))
    t = time.perf_counter()
    fo = pycolmap.StereoFusionOptions()
    fo.num_threads = 1  # deterministic
    fo.min_num_pixels = opts.fusion_min_num_pixels
    fo.max_reproj_error = opts.fusion_max_reproj_error
    fo.max_depth_error = opts.fusion_max_depth_error
    fo.max_normal_error = opts.fusion_max_normal_error
    fused = out / "fused.ply"
    part = out / "fused.ply.part"
    pycolmap.stereo_fusion(part, out, input_type="geometric", options=fo, output_type="PLY")
    vis = out / "fused.ply.part.vis"  # COLMAP's visibility file (for Delaunay meshing) follows the cloud's name
    if vis.exists():
        vis.replace(out / "fused.ply.vis")
    part.replace(fused)
    seconds["fusion"] = time.perf_counter() - t
    result: dict[str, Any] = {"dense_points": ply_counts(fused).get("vertex", 0), "dense_images": len(ids),
                              "backend": "cuda" if cuda else "cpu",
                              "paths": {"dense": str(out), "cloud": str(fused)}}
    log(f"  dense: {result['dense_points']} fused points from {len(ids)} depth maps")
    if opts.mesh and result["dense_points"] > 0:
        t = time.perf_counter()
        mesh = out / "meshed-poisson.ply"
        mo = pycolmap.PoissonMeshingOptions()
        mo.depth = opts.poisson_depth
        mo.trim = opts.poisson_trim
        mo.point_weight = opts.poisson_point_weight
        mo.num_threads = 1
        mpart = out / "meshed-poisson.part.ply"
        pycolmap.poisson_meshing(fused, mpart, mo)
        if mpart.exists():
            mpart.replace(mesh)
            counts = ply_counts(mesh)
            result.update(mesh_vertices=counts.get("vertex", 0), mesh_faces=counts.get("face", 0))
            result["paths"]["mesh"] = str(mesh)
        seconds["mesh"] = time.perf_counter() - t
    result.setdefault("mesh_vertices", 0)
    result.setdefault("mesh_faces", 0)
    result["seconds_by_step"] = seconds
    result["dense_seconds"] = time.perf_counter() - t0
    return result


def _patch_match_cuda(out: Path, match: Path, rec: pycolmap.Reconstruction, sources: dict[int, list[int]],
                      opts: DenseOptions) -> None:
    """COLMAP's own PatchMatch (GPU) with the same source images, on the
    variant's own undistorted images ``match``: COLMAP reads a workspace's
    ``images/``, which in ``out`` holds the colour images (the originals,
    for fusion), so PatchMatch gets a workspace of its own whose ``images``
    is ``match`` and whose ``sparse`` and ``stereo`` are ``out``'s (the
    depth maps land where fusion reads them)."""
    cfg = "".join(f"{rec.image(i).name}\n" + ", ".join(rec.image(j).name for j in s) + "\n"
                  for i, s in sorted(sources.items()) if s)
    (out / "stereo").mkdir(parents=True, exist_ok=True)
    (out / "stereo" / "patch-match.cfg").write_text(cfg)
    pm = out / "patch-match"
    shutil.rmtree(pm, ignore_errors=True)
    pm.mkdir()
    for name, target in (("images", match), ("sparse", out / "sparse"), ("stereo", out / "stereo")):
        (pm / name).symlink_to(Path(target).resolve(), target_is_directory=True)
    po = pycolmap.PatchMatchOptions()
    po.geom_consistency = True
    po.window_radius = opts.stereo.window_radius
    po.filter_min_ncc = opts.stereo.filter_min_ncc
    pycolmap.patch_match_stereo(pm, options=po)
    shutil.rmtree(pm)


def summary(res: dict[str, Any]) -> str:
    """What ``tiepoint dense`` says of a :func:`dense_reconstruct` result."""
    return (f"{res['dense_points']} dense points from {res['dense_images']} images; mesh {res['mesh_vertices']} "
            f"vertices, {res['mesh_faces']} faces; {res['dense_seconds']:.1f} s\ncloud: {res['paths']['cloud']}"
            + (f"\nmesh: {res['paths']['mesh']}" if "mesh" in res["paths"] else ""))
