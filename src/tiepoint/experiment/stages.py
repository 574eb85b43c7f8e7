"""The stages of one variant, each a function of its own.

As in OpenSfM's one module per action, a stage has one entry point that
takes the experiment (which owns the workspace and options) and the
variant, and does the same four things: compute its fingerprint from the
options it depends on and the stage before it; skip if the ledger
(``stages.json``) has that fingerprint *and* its outputs still pass the
stage's check; otherwise forget the old record, run, check the new outputs
and record them.  A stage killed part way is therefore never recorded as
done, and a rerun redoes exactly what is not really finished.

    enhance      the variant's images, through the batch engine (metadata kept and checked)
    quality      image quality metrics of the images as written
    extract      SIFT features into database.db (checked: every image is in it)
    match        matching and geometric verification (checked: the recorded pairs are in it)
    map-SEED     mapping (checked: the models load with the recorded sizes)
    dense-SEED   dense cloud and mesh of the largest model (checked: the cloud has its points)
    geo-SEED     georeferencing to control points (check point accuracy) or to EXIF GPS; DSM and
                 orthophoto for the first seed (checked: the files exist)

Each returns a :class:`StageRun`: the record and the seconds spent now (0
when skipped), so a resumed run can say what it really did.  The functions
are plain module-level functions of picklable arguments, so the same
stages run in this process, in a local process pool or as tasks on a Dask
cluster.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import pycolmap

from .. import __version__
from ..io.colmap_arrays import load_points, ply_counts
from ..io.images import (DEFAULT_MAX_PIXELS, ImageError, file_identity, list_images, max_bytes, open_regular,
                         read_image, sha256_open)
from ..metrics import metrics
from ..runtime import FolderLock
from ..sfm import pairs as P
from ..sfm import reconstruct as R
from ..sfm.workspace import Ledger, Variant, Workspace, fingerprint, write_json
from ..text import printable

if TYPE_CHECKING:
    from .compare import Experiment, VariantSpec

DENSE_VERSION = 1  # bump when the dense results would change
#: the look: low-resolution features of every original, a low threshold so that dark images have some too
LOOK_SIZE, LOOK_FEATURES, LOOK_THRESHOLD = 640, 1024, 0.002
GEO_VERSION = 5  # bump when the georeferencing results would change, so resumed runs redo them


class StageError(Exception):
    """A stage that cannot run or whose outputs fail their check."""


@dataclass
class StageRun:
    name: str
    record: dict[str, Any]
    ran: float = 0.0  # seconds spent in this run (0.0: skipped, up to date)

    @property
    def seconds(self) -> float:
        """What the stage cost when it was done (this run or an earlier one)."""
        return float(self.record.get("seconds", 0.0))


def run_stage(ledger: Ledger, name: str, key: str, check: Callable[[dict], str | None],
              work: Callable[[], dict[str, Any]], log: Callable[[str], None], who: str) -> StageRun:
    """The one shape of every stage: skip, or forget, run, check, record."""
    rec = ledger.done(name, key)
    if rec is not None:
        problem = check(rec)
        if problem is None:
            return StageRun(name, rec, 0.0)
        log(f"  {who}: {name} was recorded as done, but {problem}: doing it again")
    ledger.forget(name)
    t = time.perf_counter()
    info = work()
    dt = time.perf_counter() - t
    info.setdefault("seconds", dt)
    problem = check(info)
    if problem is not None:
        raise StageError(f"{who}: {name} finished, but {problem}")
    return StageRun(name, ledger.record(name, key, **info), dt)


def listing(folder: Path, names: list[str], cache: Path | None = None) -> list[tuple[str, int, str]]:
    """Names, sizes and SHA-256 digests of the images ``names`` of a
    folder: what the stages that read them depend on.  By content, not by
    modification time: a survey copied in again (new times, the same bytes)
    is still up to date, and a file replaced by another of the same size
    and time is not.  A file is read again only where its inode, size or
    times changed since it was read (in this process, or by any process of
    the workspace whose ``cache`` file, :attr:`Workspace.digests`, is
    given).  Each file is opened without blocking and checked to be a
    regular file no larger than any image of the pixel limit, and exactly
    its size is read, so no pipe, device or huge file can stall a stage."""
    known = _load_digests(cache) if cache is not None else {}
    out, new = [], {}
    for n in names:
        p = folder / n
        try:
            fd = open_regular(p)
        except OSError as e:
            raise StageError(f"{printable(p)}: {e.strerror or e}") from None
        with os.fdopen(fd, "rb") as f:
            st = os.fstat(fd)
            memo = file_identity(st)
            where = str(p.absolute())
            digest = _DIGESTS.get(tuple(memo))
            if digest is None and known.get(where, [None])[:-1] == memo:
                digest = known[where][-1]
            if digest is None:
                if st.st_size > max_bytes(DEFAULT_MAX_PIXELS):
                    raise StageError(f"{printable(p)}: {st.st_size} bytes, more than an image of at most "
                                     f"{DEFAULT_MAX_PIXELS} pixels can take")
                digest = sha256_open(f, st.st_size)
            _DIGESTS[tuple(memo)] = digest
            if known.get(where) != memo + [digest]:
                new[where] = memo + [digest]
        out.append((n, st.st_size, digest))
    if cache is not None and new:
        _save_digests(cache, new)
    return out


_DIGESTS: dict[tuple[int, ...], str] = {}


def _load_digests(cache: Path) -> dict[str, list]:
    """The workspace's digest cache; empty where it is missing or not ours
    (it only saves reading: a damaged one costs time, never a result)."""
    try:
        doc = json.loads(Path(cache).read_text())
        files = doc["files"] if doc.get("version") == 1 else {}
        return {k: v for k, v in files.items()
                if isinstance(v, list) and len(v) == 6 and all(type(x) is int for x in v[:5])
                and isinstance(v[5], str)}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def _save_digests(cache: Path, new: dict[str, list]) -> None:
    try:
        with FolderLock(cache.parent, ".digests.lock", wait=True):
            files = _load_digests(cache)
            files.update(new)
            write_json(cache, {"version": 1, "files": files})
    except OSError:  # a cache that cannot be written costs time on the next run, nothing else
        pass


# ------------------------------------------------------- workspace stages


def look(ws: Workspace, images: Path, names: list[str], sfm: R.SfmOptions, log: Callable[[str], None]) -> Path:
    """A database of low-resolution features of the original images, with
    the GPS pose priors of their EXIF: what choosing pairs and samples
    needs (done once per image set)."""
    db = ws.look
    key = fingerprint(["look", pycolmap.__version__, listing(images, names, ws.digests), LOOK_SIZE, LOOK_FEATURES,
                       LOOK_THRESHOLD, sfm.camera_model, sfm.single_camera])

    def check(rec: dict) -> str | None:
        return None if R.database_images(db) == sorted(names) else "its database is incomplete"

    def work() -> dict[str, Any]:
        R.extract(db, images, names, replace(sfm, max_image_size=LOOK_SIZE, max_features=LOOK_FEATURES,
                                             camera_params="", peak_threshold=LOOK_THRESHOLD))
        log(f"  look: low-resolution features of {len(names)} images")
        return {"images": len(names)}

    run_stage(ws, "look", key, check, work, log, "workspace")
    return db


def neighbours(ws: Workspace, images: Path, names: list[str], sfm: R.SfmOptions, count: int,
               log: Callable[[str], None]) -> dict[tuple[str, str], int]:
    """Each original's verified neighbours by appearance (a vocabulary tree
    trained on the look's features, :func:`tiepoint.sfm.pairs.appearance_pairs`),
    with their inlier counts."""
    db = look(ws, images, names, sfm, log)
    key = fingerprint(["neighbours", ws.stages()["look"]["fingerprint"], count, sfm.seed])

    def check(rec: dict) -> str | None:
        return None if isinstance(rec.get("pairs"), list) else "its pairs are missing"

    def work() -> dict[str, Any]:
        weights = P.appearance_pairs(db, ws.vocab_tree, count=count, seed=sfm.seed)
        log(f"  neighbours: {len(weights)} verified pairs by appearance")
        return {"pairs": [[a, b, w] for (a, b), w in sorted(weights.items())]}

    rec = run_stage(ws, "neighbours", key, check, work, log, "workspace").record
    return {(a, b): int(w) for a, b, w in rec["pairs"]}


#: neighbours each image is matched with: by GPS (spatial), by appearance (retrieval)
SPATIAL_NEIGHBOURS, RETRIEVAL_NEIGHBOURS = 20, 20


def shared_pairs(ws: Workspace, images: Path, names: list[str], sfm: R.SfmOptions, matcher: str,
                 positions: dict[str, np.ndarray] | None, log: Callable[[str], None]) -> Path:
    """The pairs file every variant matches, chosen from the originals:
    each image's nearest by GPS (``spatial``), its verified appearance
    neighbours (``retrieval``), or its next frames (``sequential``) and,
    with loop detection, the frames that look like it far apart in time."""
    if matcher == "spatial":
        pairs = P.spatial(positions or {}, SPATIAL_NEIGHBOURS)
    elif matcher == "sequential":
        pairs = P.sequential(names, sfm.sequential_overlap)
        if sfm.loop_detection:
            order = {n: i for i, n in enumerate(P.frame_order(names))}
            loops = [pr for pr in neighbours(ws, images, names, sfm, RETRIEVAL_NEIGHBOURS, log)
                     if abs(order[pr[0]] - order[pr[1]]) > sfm.sequential_overlap]
            pairs = sorted(set(pairs) | set(loops))
    else:
        pairs = sorted(neighbours(ws, images, names, sfm, RETRIEVAL_NEIGHBOURS, log))
    path = ws.pairs(f"{matcher}-{fingerprint(pairs)}")
    if not path.is_file():
        P.write_pairs(path, pairs)
    log(f"  {matcher} pairs: {len(pairs)}, shared by every variant")
    return path


# ------------------------------------------------------------------ stages


def enhance(exp: "Experiment", spec: "VariantSpec") -> StageRun:
    """The variant's enhanced images, written by the batch engine (format,
    metadata byte for byte, COLMAP's camera check on the first image,
    atomic writes, a manifest that resumes per file)."""
    from ..batch import BatchError, run_batch

    v = exp.ws.variant(spec.name)
    key = fingerprint(["enhance", __version__, spec.pipeline, exp.opts.jpeg_quality,
                       listing(exp.images, exp.names, exp.ws.digests)])

    def check(rec: dict) -> str | None:
        missing = [n for n in exp.names if not (v.images / n).is_file()]
        return f"{len(missing)} enhanced image(s) are missing ({missing[0]} ...)" if missing else None

    def work() -> dict[str, Any]:
        try:
            s = run_batch(exp.images, v.images, spec.pipeline, quality=exp.opts.jpeg_quality, jobs=1,
                          verify="first", progress=False, log=_LogFile(exp.log, spec.name),
                          only=exp.names if exp.opts.names is not None else None, inside=exp.ws.root)
        except BatchError as e:
            raise StageError(f"{spec.name}: cannot enhance {exp.images}: {e}") from None
        if s.failed:
            raise StageError(f"{spec.name}: {s.failed} image(s) could not be enhanced, so the variant cannot be "
                             f"compared: {s.errors[0]}")
        return {"pipeline": spec.pipeline, "written": s.done, "up_to_date": s.skipped, "seconds": s.seconds}

    return run_stage(v, "enhance", key, check, work, exp.log, spec.name)


def quality(exp: "Experiment", spec: "VariantSpec") -> StageRun:
    """Image quality metrics of each image as written (against the originals
    for an enhanced variant)."""
    v = exp.ws.variant(spec.name)
    image_dir, names = exp.image_dir(spec), exp.names_of(spec)
    against = exp.images if spec.kind == "enhanced" else None
    key = fingerprint(["quality", __version__, listing(image_dir, names, exp.ws.digests),
                       None if against is None else listing(against, names, exp.ws.digests)])

    def check(rec: dict) -> str | None:
        q = rec.get("quality")
        return None if isinstance(q, dict) and sorted(q) == sorted(names) else "its metrics do not cover the images"

    def work() -> dict[str, Any]:
        q = {}
        for n in names:
            try:
                img = read_image(image_dir / n).pixels
                q[n] = metrics(read_image(against / n).pixels, img) if against else metrics(img)
            except (ImageError, ValueError, OSError) as e:
                raise StageError(f"{spec.name}: cannot measure {image_dir / n}: {e}") from None
        return {"quality": q}

    return run_stage(v, "quality", key, check, work, exp.log, spec.name)


def extract(exp: "Experiment", spec: "VariantSpec") -> StageRun:
    v = exp.ws.variant(spec.name)
    image_dir, names = exp.image_dir(spec), exp.names_of(spec)
    sfm = exp.sfm(spec)
    # the images by their content only, so a moved workspace or a survey copied again resumes
    key = fingerprint(["extract", pycolmap.__version__, listing(image_dir, names, exp.ws.digests),
                       sfm.fields("extract")])

    def check(rec: dict) -> str | None:
        held = R.database_images(v.database)
        return None if held == sorted(names) else f"its database holds {len(held)} of the {len(names)} images"

    def work() -> dict[str, Any]:
        R.extract(v.database, image_dir, names, sfm)
        exp.log(f"  {spec.name}: features extracted")
        return {"images": len(names)}

    return run_stage(v, "extract", key, check, work, exp.log, spec.name)


def match(exp: "Experiment", spec: "VariantSpec", extracted: StageRun) -> StageRun:
    v = exp.ws.variant(spec.name)
    sfm = exp.sfm(spec)
    pairs = exp.opts.pairs
    if pairs is not None and (spec.kind != "reference" or exp.names_of(spec) == exp.names):
        matcher = "pairs"
        listed = Path(pairs).read_bytes()
    else:
        pairs = None
        matcher = R.choose_matcher(exp.names_of(spec), R.has_gps(v.database), sfm.matcher)
        listed = b""
        if matcher == "retrieval":
            raise StageError(f"{spec.name}: retrieval matching needs the workspace's shared pairs")
    key = fingerprint(["match", extracted.record["fingerprint"], matcher, sfm.fields("match")]
                      + ([listed.hex()] if listed else []))

    def check(rec: dict) -> str | None:
        f = R.feature_stats(v.database)
        if f.verified_pairs != rec.get("verified_pairs") or f.matches != rec.get("matches"):
            return f"its database holds {f.verified_pairs} verified pairs, not the {rec.get('verified_pairs')} recorded"
        return None

    def work() -> dict[str, Any]:
        db = pycolmap.Database.open(v.database)
        db.clear_matches()
        db.clear_two_view_geometries()
        db.close()
        R.match(v.database, matcher, sfm, pairs)
        f = R.feature_stats(v.database)
        exp.log(f"  {spec.name}: {matcher} matching, {f.verified_pairs} verified pairs")
        return {"matcher": matcher, "verified_pairs": f.verified_pairs, "matches": f.matches}

    return run_stage(v, "match", key, check, work, exp.log, spec.name)


def _model_sizes(models: list[pycolmap.Reconstruction]) -> list[list[int]]:
    return [[int(m.num_reg_images()), int(m.num_points3D())] for m in models]


def mapping(exp: "Experiment", spec: "VariantSpec", seed: int, matched: StageRun) -> StageRun:
    """Mapping with ``seed``; enhanced variants take their point colours
    from the original images (OpenDroneMap issue 1301)."""
    v = exp.ws.variant(spec.name)
    sfm = exp.sfm(spec)
    image_dir, names = exp.image_dir(spec), exp.names_of(spec)
    colour_from = str(exp.images) if spec.kind == "enhanced" and exp.opts.colours == "original" else ""
    # the originals' content is in the fingerprint already, through the enhance stage's (whose batch knows a
    # changed original by its content and writes its enhanced image again): not their path
    key = fingerprint(["map", matched.record["fingerprint"], seed, sfm.fields("map"), exp.opts.colours,
                       bool(colour_from)])
    out = v.sparse(seed)

    def check(rec: dict) -> str | None:
        try:
            sizes = _model_sizes(R.load_models(out)) if out.is_dir() else None
        except Exception as e:  # a model folder that does not load
            return f"its models do not load ({type(e).__name__})"
        return None if sizes == rec.get("models") else "its model folder does not hold the recorded models"

    mapper = R.mapper_for(sfm, len(names))

    def work() -> dict[str, Any]:
        models = R.mapping(v.database, image_dir, out, sfm, seed, mapper)
        if colour_from:
            for i_m, m in enumerate(models):
                m.extract_colors_for_all_images(colour_from)
                m.write(out / str(i_m))
        if models:
            R.export_ply(models[0], v.ply(seed))
        else:
            v.ply(seed).unlink(missing_ok=True)
        exp.log(f"  {spec.name}: seed {seed}: {mapper} mapping, {len(models)} model(s), "
                f"{models[0].num_reg_images() if models else 0}/{len(names)} registered, "
                f"{models[0].num_points3D() if models else 0} points")
        return {"models": _model_sizes(models), "mapper": mapper}

    return run_stage(v, f"map-{seed}", key, check, work, exp.log, spec.name)


def no_dense(why: str) -> dict[str, Any]:
    return {"error": why, "dense_points": 0, "mesh_vertices": 0, "mesh_faces": 0, "dense_seconds": 0.0}


def dense(exp: "Experiment", spec: "VariantSpec", seed: int, mapped: StageRun) -> StageRun:
    """Dense cloud and Poisson mesh of the largest model: depth from the
    variant's own images, colours as its sparse points have them."""
    from ..sfm.dense import DenseError, dense_reconstruct

    v = exp.ws.variant(spec.name)
    dopts = exp.opts.dense
    image_dir = exp.image_dir(spec)
    colours = exp.images if spec.kind == "enhanced" and exp.opts.colours == "original" else image_dir
    try:
        backend = "cuda" if dopts.uses_cuda() else "cpu"  # what runs, not "auto"
    except DenseError as e:
        return StageRun(f"dense-{seed}", {"fingerprint": "", "result": no_dense(str(e))})
    key = fingerprint(["dense", DENSE_VERSION, pycolmap.__version__, mapped.record["fingerprint"],
                       {**dopts.todict(), "backend": backend}, "original" if colours == exp.images else "own"])
    if not mapped.record["models"]:
        return StageRun(f"dense-{seed}", {"fingerprint": key, "result": no_dense("no model to densify")})

    def check(rec: dict) -> str | None:
        res = rec.get("result") or {}
        cloud = Path((res.get("paths") or {}).get("cloud", ""))
        if not cloud.is_file() or ply_counts(cloud).get("vertex", -1) != res.get("dense_points"):
            return "its dense cloud is missing or incomplete"
        return None

    def work() -> dict[str, Any]:
        try:
            res = dense_reconstruct(v.sparse(seed) / "0", image_dir, colours, v.dense(seed), dopts,
                                    log=lambda m: exp.log(f"  {spec.name}:{m}"))
        except DenseError as e:
            raise StageError(f"{spec.name}: dense stage: {e}") from None
        exp.log(f"  {spec.name}: dense {res['dense_points']} points, mesh {res['mesh_vertices']} vertices, "
                f"{res['dense_seconds']:.1f} s")
        return {"result": res, "seconds": res["dense_seconds"]}

    try:
        return run_stage(v, f"dense-{seed}", key, check, work, exp.log, spec.name)
    except StageError as e:  # a variant without a dense cloud is still a result
        return StageRun(f"dense-{seed}", {"fingerprint": key, "result": no_dense(str(e))})


def georeference(exp: "Experiment", spec: "VariantSpec", seed: int, mapped: StageRun, products: bool,
                 densified: StageRun | None = None) -> StageRun:
    """Georeference the largest model: to the control points where there
    are any (accuracy on the check points; ``gcp_mode`` ``bundle`` or
    ``similarity``), else to the images' EXIF GPS positions in their UTM
    zone (or ``crs``).  With ``products``, the georeferenced model, DSM and
    orthophoto too (the DSM from the dense cloud where there is one).  The
    record's ``georeference`` says how (``method``, ``crs``, ``gps_rmse``:
    the cameras against their GPS fixes where the images have them) and
    where the rasters are.  A failure is recorded in the result but not in
    the ledger, so the next run tries again."""
    from ..geo import gps as G
    from ..geo.georeference import GeoError, georeference as fit
    from ..geo.products import write_model
    from ..geo.raster import dsm_and_ortho

    o = exp.opts
    v = exp.ws.variant(spec.name)
    dres = (densified.record.get("result") or {}) if densified is not None else {}
    cloud = (dres.get("paths") or {}).get("cloud") if products else None
    colours = spec.source if spec.kind == "reference" else exp.images  # the camera's images, with their EXIF
    fixes, gps_warnings = G.image_fixes(colours, exp.names_of(spec))
    key = fingerprint(["geo", GEO_VERSION, mapped.record["fingerprint"],
                       Path(o.gcp).read_bytes().hex() if exp.gcp is not None else None, exp.split,
                       o.geo_max_error, o.gcp_mode, o.gcp_std_xy, o.gcp_std_z, o.crs, products,
                       sorted((n, f.lat, f.lon, f.alt) for n, f in fixes.items()),
                       densified.record["fingerprint"] if cloud and densified is not None else None])
    name = f"geo-{seed}"

    def check(rec: dict) -> str | None:
        g = rec.get("georeference") or {}
        if "error" in g or "error" in (rec.get("accuracy") or {}):
            return "it had failed"
        missing = [k for k in ("dsm", "orthophoto") if products and "raster_error" not in g
                   and not Path(g.get(k) or "").is_file()]
        return f"its {' and '.join(missing)} are missing" if missing else None

    def work() -> dict[str, Any]:
        if not mapped.record["models"]:
            raise GeoError("no model to georeference")
        model = R.load_models(v.sparse(seed))[0]
        out: dict[str, Any] = {}
        if exp.gcp is not None:
            acc, geo = fit(model, exp.gcp, *exp.split, max_error=o.geo_max_error, seed=seed, mode=o.gcp_mode,
                           std_xy=o.gcp_std_xy, std_z=o.gcp_std_z)
            transform, crs_wkt = acc["transform"], exp.gcp.crs_wkt
            g = {"method": acc["method"], "crs": G.crs_name(crs_wkt) if crs_wkt else None}
            if fixes and crs_wkt:  # the control decides; the GPS fixes only say how far the cameras are from them
                g["gps_rmse"] = G.rmse_against(geo, G.projected(fixes, crs_wkt)[0])
            out["accuracy"] = acc
            if acc.get("warning"):
                exp.log(f"  {spec.name}: warning: {acc['warning']}")
        else:
            g, geo, crs_wkt = G.georeference(model, fixes, o.crs, o.geo_max_error, seed)
            transform = g["transform"]
        g["gps_warnings"] = gps_warnings
        if products:
            v.geo.mkdir(parents=True, exist_ok=True)
            write_model(geo, v.geo / "model")
            try:
                xyz = None
                if cloud:
                    m = np.asarray(transform, float)
                    xyz = load_points(Path(cloud)) @ m[:, :3].T + m[:, 3]
                rasters = dsm_and_ortho(geo, colours, v.geo, crs_wkt, xyz)
                rasters["dsm_from"] = "dense" if cloud else "sparse"
            except (ValueError, OSError) as e:
                rasters = {"raster_error": str(e)}
            g.update(rasters)
            if "accuracy" in out:  # where the report reads them, beside the check points
                out["accuracy"].update(rasters)
            said = [g["method"]] + ([f"GPS RMSE {g['gps_rmse']:.2f} m"] if "gps_rmse" in g else [])
            if "accuracy" in out:
                said.append(f"check points RMSE XY {out['accuracy']['rmse_xy']:.3f}, Z {out['accuracy']['rmse_z']:.3f}")
            exp.log(f"  {spec.name}: georeferenced ({'; '.join(said)}); "
                    f"DSM {g.get('dsm_resolution_cm', float('nan')):.1f} cm/px")
        out["georeference"] = g
        return out

    t0 = time.perf_counter()
    try:
        return run_stage(v, name, key, check, work, exp.log, spec.name)
    except GeoError as e:
        failed = {"georeference": {"error": str(e)}}
        if exp.gcp is not None:
            failed["accuracy"] = {"error": str(e)}
        return StageRun(name, {"fingerprint": key, **failed}, time.perf_counter() - t0)


class _LogFile:
    """A file-like ``log`` for the batch engine that goes to the experiment's log."""

    def __init__(self, log: Callable[[str], None], who: str):
        self.log, self.who = log, who

    def write(self, text: str) -> None:
        if text.strip():
            self.log(f"  {self.who}: {text.strip()}")

    def flush(self) -> None:
        pass
