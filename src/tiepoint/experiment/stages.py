"""The stages of one variant, each a function of its own, and the table
that declares them once (:data:`STAGES`).

As in OpenSfM's one module per action, a stage has one entry point, of the
same shape for all: ``stage(ctx, spec, seed, deps)``, the experiment's
:class:`~tiepoint.experiment.context.StageContext`, the variant, the
mapping seed (None for a stage done once per variant) and the runs of the
stages it needs, by name.  Each does the ledger's four things
(:func:`~tiepoint.sfm.ledger.run_stage`): its fingerprint from the options
it depends on and the stage before it; skip where the ledger holds that
fingerprint and its outputs still pass the stage's check; else forget,
run, check and record.

    enhance      the variant's images, through the batch engine (metadata kept and checked)
    extract      SIFT features into database.db (checked: every image is in it)
    match        matching and geometric verification (checked: the recorded pairs are in it)
    tracks       the tracks the verified matches chain (the candidates for 3D points)
    quality      image quality metrics of the images as written
    map-SEED     mapping (checked: the models load with the recorded sizes)
    dense-SEED   dense cloud and mesh of the largest model (checked: the cloud has its points)
    geo-SEED     georeferencing to control points (check point accuracy) or to EXIF GPS; DSM and
                 orthophoto for the first seed (checked: the files exist)

:func:`plan` turns the table into the steps of one variant, each with the
steps it needs; :func:`run_steps` runs them in order in this process.  The
experiment runs the same steps inline, each on a local pool as soon as
the steps it needs are done, or as tasks on a Dask cluster; ``tune`` runs
the first ones on its sample.
Adding a stage is one function and one entry in :data:`STAGES`
(docs/architecture.md); what a stage records under ``measures`` joins the
variant's row in ``results.json``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np
import pycolmap

from .. import __version__
from ..io.colmap_arrays import load_points, ply_counts
from ..io.files import fingerprint
from ..io.images import ImageError, long_side, read_image
from ..metrics import metrics
from ..sfm import reconstruct as R
from ..sfm.ledger import StageError, StageRun, listing, run_stage
from ..text import duration
from ..geo.service import Fitted, fit as fit_model
from .context import StageContext
from .options import VariantSpec

DENSE_VERSION = 1  # bump when the dense results would change
GEO_VERSION = 5  # bump when the georeferencing results would change, so resumed runs redo them

Deps = dict[str, StageRun]


def enhance(ctx: StageContext, spec: VariantSpec, seed: None = None, deps: Deps | None = None) -> StageRun:
    """The variant's enhanced images, written by the batch engine (format,
    metadata byte for byte, COLMAP's camera check on the first image,
    atomic writes, a manifest that resumes per file)."""
    from ..batch import BatchError, run_batch

    v = ctx.ws.variant(spec.name)
    key = fingerprint(["enhance", __version__, spec.pipeline, ctx.opts.jpeg_quality,
                       listing(ctx.images, ctx.names, ctx.ws.digests)])

    def check(rec: dict) -> str | None:
        missing = [n for n in ctx.names if not (v.images / n).is_file()]
        return f"{len(missing)} enhanced image(s) are missing ({missing[0]} ...)" if missing else None

    def work() -> dict[str, Any]:
        try:
            s = run_batch(ctx.images, v.images, spec.pipeline, quality=ctx.opts.jpeg_quality, jobs=1,
                          verify="first", progress=False, log=_LogFile(ctx.log, spec.name),
                          only=ctx.names if ctx.opts.names is not None else None, inside=ctx.inside)
        except BatchError as e:
            raise StageError(f"{spec.name}: cannot enhance {ctx.images}: {e}") from None
        if s.failed:
            raise StageError(f"{spec.name}: {s.failed} image(s) could not be enhanced, so the variant cannot be "
                             f"compared: {s.errors[0]}")
        return {"pipeline": spec.pipeline, "written": s.done, "up_to_date": s.skipped, "seconds": s.seconds}

    return run_stage(v, "enhance", key, check, work, ctx.log, spec.name)


def quality(ctx: StageContext, spec: VariantSpec, seed: None = None, deps: Deps | None = None) -> StageRun:
    """Image quality metrics of each image as written (against the originals
    for an enhanced variant)."""
    v = ctx.ws.variant(spec.name)
    image_dir, names = ctx.image_dir(spec), ctx.names_of(spec)
    against = ctx.images if spec.kind == "enhanced" else None
    key = fingerprint(["quality", __version__, listing(image_dir, names, ctx.ws.digests),
                       None if against is None else listing(against, names, ctx.ws.digests)])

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

    return run_stage(v, "quality", key, check, work, ctx.log, spec.name)


#: the lowest peak threshold an OpenCV detection serves (the sweep's lowest; a variant's own where it is lower)
SHARED_FLOOR = 0.001
CVSIFT_VERSION = 1  # bump when an OpenCV detection of the same image and options would change


def octave_then(image_dir: Path, names: list[str], sfm: R.SfmOptions) -> int:
    """The first octave a variant of a workspace saved from 23 to 24
    December 2026 was extracted at where none was given: that version chose
    0 for COLMAP's SIFT on images read (the smaller of their longest side
    and the variant's ``max_image_size``) at 1,000 px or more, -1 below and
    for OpenCV's.  Read back so (:attr:`ExperimentOptions.octave_by_size`),
    ``dense`` on it reuses its features and models instead of extracting
    them all again at today's default (-1)."""
    side = long_side(image_dir, names)
    big = side is not None and min(side, sfm.max_image_size) >= 1000
    return 0 if big and sfm.extractor == "colmap" else -1


def extract(ctx: StageContext, spec: VariantSpec, seed: None = None, deps: Deps | None = None) -> StageRun:
    """SIFT features of the variant's images into its database: by COLMAP,
    or by OpenCV from the detections every variant of the same images
    shares (one detection serves the whole threshold sweep)."""
    v = ctx.ws.variant(spec.name)
    image_dir, names = ctx.image_dir(spec), ctx.names_of(spec)
    sfm = ctx.sfm(spec)
    if sfm.first_octave is None and ctx.opts.octave_by_size:
        sfm = replace(sfm, first_octave=octave_then(image_dir, names, sfm))
    sfm = sfm.resolved()  # the first octave as COLMAP's extraction will take it (its fingerprint)
    listed = listing(image_dir, names, ctx.ws.digests)
    # the images by their content only, so a moved workspace or a survey copied again resumes
    key = fingerprint(["extract", pycolmap.__version__, listed, sfm.fields("extract")])

    def check(rec: dict) -> str | None:
        held = R.database_images(v.database)
        return None if held == sorted(names) else f"its database holds {len(held)} of the {len(names)} images"

    def work() -> dict[str, Any]:
        shared, reads = None, None
        try:
            kept = ctx.features if sfm.extractor == "opencv" or sfm.window < 1 else None
        except ValueError as e:  # made a link since the run began
            raise StageError(f"{spec.name}: {e}") from None
        if sfm.extractor == "opencv":
            floor = min(SHARED_FLOOR, sfm.peak_threshold)
            opts = [CVSIFT_VERSION, sfm.max_image_size, sfm.max_features, floor]
            shared = R.SharedDetections(kept, {n: fingerprint([digest, opts]) for n, _, digest in listed},
                                        floor, _progress(ctx, spec.name, "features"))
        if sfm.window < 1:  # tune's sample: its candidates share the reads of the same files
            reads = R.ReadCache(kept, {n: digest for n, _, digest in listed})
        R.extract(v.database, image_dir, names, sfm, shared, reads)
        ctx.log(f"  {spec.name}: features extracted")
        if reads is None:
            return {"images": len(names)}
        return {"images": len(names), "reads": reads.read_seconds, "kept_reads": reads.kept_seconds}

    return run_stage(v, "extract", key, check, work, ctx.log, spec.name)


def _progress(ctx: StageContext, who: str, what: str, every: float = 30.0, unit: str = "images"):
    """A progress line for a long stage, at most every ``every`` seconds:
    how far, and about how long is left at the pace so far."""
    said = [0.0]

    def report(done: int, total: int, seconds: float) -> None:
        if done < total and seconds - said[0] < every:
            return
        said[0] = seconds
        left = seconds / max(done, 1) * (total - done)
        ctx.log(f"  {who}: {what} {done}/{total} {unit}, {seconds / max(done, 1):.2g} s each"
                + (f", about {duration(left)} left" if done < total else ""))

    return report


def match(ctx: StageContext, spec: VariantSpec, seed: None, deps: Deps) -> StageRun:
    extracted = deps["extract"]
    v = ctx.ws.variant(spec.name)
    sfm = ctx.sfm(spec)
    pairs = ctx.opts.pairs
    if pairs is not None and (spec.kind != "reference" or ctx.names_of(spec) == ctx.names):
        matcher = "pairs"
        listed = Path(pairs).read_bytes()
    else:
        pairs = None
        matcher = R.choose_matcher(ctx.names_of(spec), R.has_gps(v.database), sfm.matcher)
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
        R.match(v.database, matcher, sfm, pairs, _progress(ctx, spec.name, "matching", unit="pairs"))
        f = R.feature_stats(v.database)
        ctx.log(f"  {spec.name}: {matcher} matching, {f.verified_pairs} verified pairs")
        return {"matcher": matcher, "verified_pairs": f.verified_pairs, "matches": f.matches}

    return run_stage(v, "match", key, check, work, ctx.log, spec.name)


def tracks(ctx: StageContext, spec: VariantSpec, seed: None, deps: Deps) -> StageRun:
    """The tracks of the variant's verified matches before any mapping
    (:func:`~tiepoint.sfm.reconstruct.match_stats`): features chained across
    images, the candidates for 3D points; what tune's score counts on its
    sample, here for the whole set."""
    v = ctx.ws.variant(spec.name)
    key = fingerprint(["tracks", deps["match"].record["fingerprint"]])

    def check(rec: dict) -> str | None:
        return None if isinstance(rec.get("measures"), dict) else "its measures are missing"

    def work() -> dict[str, Any]:
        m = R.match_stats(v.database)
        return {"measures": {"tracks": m["tracks"], "tracks3": m["tracks3"], "matched_features": m["matched"]}}

    return run_stage(v, "tracks", key, check, work, ctx.log, spec.name)


def _model_sizes(models: list[pycolmap.Reconstruction]) -> list[list[int]]:
    return [[int(m.num_reg_images()), int(m.num_points3D())] for m in models]


def mapping(ctx: StageContext, spec: VariantSpec, seed: int, deps: Deps) -> StageRun:
    """Mapping with ``seed``; enhanced variants take their point colours
    from the original images (OpenDroneMap issue 1301)."""
    matched = deps["match"]
    v = ctx.ws.variant(spec.name)
    sfm = ctx.sfm(spec)
    image_dir, names = ctx.image_dir(spec), ctx.names_of(spec)
    colour_from = str(ctx.images) if spec.kind == "enhanced" and ctx.opts.colours == "original" else ""
    # the originals' content is in the fingerprint already, through the enhance stage's (whose batch knows a
    # changed original by its content and writes its enhanced image again): not their path
    mapper = R.mapper_for(sfm, len(names))
    key = fingerprint(["map", matched.record["fingerprint"], seed, sfm.map_fields(mapper), ctx.opts.colours,
                       bool(colour_from)])
    out = v.sparse(seed)

    def check(rec: dict) -> str | None:
        try:
            sizes = _model_sizes(R.load_models(out)) if out.is_dir() else None
        except Exception as e:  # a model folder that does not load
            return f"its models do not load ({type(e).__name__})"
        return None if sizes == rec.get("models") else "its model folder does not hold the recorded models"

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
        ctx.log(f"  {spec.name}: seed {seed}: {mapper} mapping, {len(models)} model(s), "
                f"{ctx.registered(models)}/{len(names)} registered, {models[0].num_points3D() if models else 0} "
                "points")
        return {"models": _model_sizes(models), "mapper": mapper,
                **({"global_tracks": sfm.global_tracks} if mapper == "global" else {})}

    return run_stage(v, f"map-{seed}", key, check, work, ctx.log, spec.name)


def no_dense(why: str) -> dict[str, Any]:
    return {"error": why, "dense_points": 0, "mesh_vertices": 0, "mesh_faces": 0, "dense_seconds": 0.0}


def dense(ctx: StageContext, spec: VariantSpec, seed: int, deps: Deps) -> StageRun:
    """Dense cloud and Poisson mesh of the largest model: depth from the
    variant's own images, colours as its sparse points have them."""
    mapped = deps["map"]
    from ..sfm.dense import DenseError, dense_reconstruct

    v = ctx.ws.variant(spec.name)
    dopts = ctx.opts.dense
    image_dir = ctx.image_dir(spec)
    colours = ctx.images if spec.kind == "enhanced" and ctx.opts.colours == "original" else image_dir
    try:
        backend = "cuda" if dopts.uses_cuda() else "cpu"  # what runs, not "auto"
    except DenseError as e:
        return StageRun(f"dense-{seed}", {"fingerprint": "", "result": no_dense(str(e))})
    key = fingerprint(["dense", DENSE_VERSION, pycolmap.__version__, mapped.record["fingerprint"],
                       {**dopts.todict(), "backend": backend}, "original" if colours == ctx.images else "own"])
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
                                    log=lambda m: ctx.log(f"  {spec.name}:{m}"))
        except DenseError as e:
            raise StageError(f"{spec.name}: dense stage: {e}") from None
        ctx.log(f"  {spec.name}: dense {res['dense_points']} points, mesh {res['mesh_vertices']} vertices, "
                f"{res['dense_seconds']:.1f} s")
        return {"result": res, "seconds": res["dense_seconds"]}

    try:
        return run_stage(v, f"dense-{seed}", key, check, work, ctx.log, spec.name)
    except StageError as e:  # a variant without a dense cloud is still a result
        return StageRun(f"dense-{seed}", {"fingerprint": key, "result": no_dense(str(e))})


def georeference(ctx: StageContext, spec: VariantSpec, seed: int, deps: Deps) -> StageRun:
    """Georeference the largest model through the georeferencing service
    (:func:`tiepoint.geo.service.fit`): to the control points where there
    are any (accuracy on the check points; ``gcp_mode`` ``bundle`` or
    ``similarity``), else to the images' EXIF GPS positions in their UTM
    zone (or ``crs``).  For the first seed, the georeferenced model, DSM and
    orthophoto too (the DSM from the dense cloud where there is one).  The
    record's ``georeference`` says how (``method``, ``crs``, ``gps_rmse``:
    the cameras against their GPS fixes where the images have them) and
    where the rasters are.  A failure is recorded in the result but not in
    the ledger, so the next run tries again."""
    from ..geo.georeference import GeoError

    o, control = ctx.opts, ctx.control
    mapped, densified = deps["map"], deps.get("dense")
    products = seed == ctx.seeds()[0]
    v = ctx.ws.variant(spec.name)
    dres = (densified.record.get("result") or {}) if densified is not None else {}
    cloud = (dres.get("paths") or {}).get("cloud") if products else None
    colours = ctx.camera_images(spec)  # the camera's images, with their EXIF
    fixes, gps_warnings = control.fixes_of(colours, ctx.names_of(spec), ctx.images)
    key = fingerprint(["geo", GEO_VERSION, mapped.record["fingerprint"],
                       Path(o.gcp).read_bytes().hex() if control.gcp is not None else None, control.split,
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
        fitted = fit_model(R.load_models(v.sparse(seed))[0], control, fixes, ctx.geo_options(), seed)
        out: dict[str, Any] = {}
        g = fitted.record
        if fitted.accuracy is not None:
            out["accuracy"] = fitted.accuracy
            if fitted.accuracy.get("warning"):
                ctx.log(f"  {spec.name}: warning: {fitted.accuracy['warning']}")
        g["gps_warnings"] = gps_warnings
        if products:
            g.update(_products(ctx, spec, fitted, colours, cloud, out.get("accuracy")))
        out["georeference"] = g
        return out

    t0 = time.perf_counter()
    try:
        return run_stage(v, name, key, check, work, ctx.log, spec.name)
    except GeoError as e:
        failed = {"georeference": {"error": str(e)}}
        if control.gcp is not None:
            failed["accuracy"] = {"error": str(e)}
        return StageRun(name, {"fingerprint": key, **failed}, time.perf_counter() - t0)


def _products(ctx: StageContext, spec: VariantSpec, fitted: "Fitted", colours: Path, cloud: str | None,
              accuracy: dict[str, Any] | None) -> dict[str, Any]:
    """The georeferenced model, DSM and orthophoto of a variant (the DSM from
    its dense ``cloud`` where there is one); the raster keys of the record
    (also written into ``accuracy``, where the report reads them)."""
    from ..geo.products import write_model
    from ..geo.raster import dsm_and_ortho

    v = ctx.ws.variant(spec.name)
    v.geo.mkdir(parents=True, exist_ok=True)
    write_model(fitted.model, v.geo / "model")
    try:
        xyz = None
        if cloud:
            m = np.asarray(fitted.transform, float)
            xyz = load_points(Path(cloud)) @ m[:, :3].T + m[:, 3]
        rasters = dsm_and_ortho(fitted.model, colours, v.geo, fitted.crs_wkt, xyz)
        rasters["dsm_from"] = "dense" if cloud else "sparse"
    except (ValueError, OSError) as e:
        rasters = {"raster_error": str(e)}
    g = fitted.record
    if accuracy is not None:
        accuracy.update(rasters)
    said = [g["method"]] + ([f"GPS RMSE {g['gps_rmse']:.2f} m"] if "gps_rmse" in g else [])
    if accuracy is not None:
        said.append(f"check points RMSE XY {accuracy['rmse_xy']:.3f}, Z {accuracy['rmse_z']:.3f}")
    ctx.log(f"  {spec.name}: georeferenced ({'; '.join(said)}); "
            f"DSM {rasters.get('dsm_resolution_cm', float('nan')):.1f} cm/px")
    return rasters


class _LogFile:
    """A file-like ``log`` for the batch engine that goes to the experiment's log."""

    def __init__(self, log: Callable[[str], None], who: str):
        self.log, self.who = log, who

    def write(self, text: str) -> None:
        if text.strip():
            self.log(f"  {self.who}: {text.strip()}")

    def flush(self) -> None:
        pass


# ------------------------------------------------------------- the table


def _enhanced(ctx: StageContext, spec: VariantSpec, seed: int | None) -> bool:
    return spec.kind == "enhanced"


def _measured(ctx: StageContext, spec: VariantSpec, seed: int | None) -> bool:
    return ctx.opts.quality and spec.kind in ("enhanced", "original", "reference")


def _densified(ctx: StageContext, spec: VariantSpec, seed: int | None) -> bool:
    return ctx.opts.dense is not None and seed == ctx.seeds()[0]


def _georeferenced(ctx: StageContext, spec: VariantSpec, seed: int | None) -> bool:
    return ctx.georeferenced


def _always(ctx: StageContext, spec: VariantSpec, seed: int | None) -> bool:
    return True


@dataclass(frozen=True)
class Stage:
    """A stage of a variant: its ``name`` (its record's, with ``-SEED`` where
    it runs ``per_seed``), its function, the stages whose runs it takes
    (``needs``; one that does not apply to the variant is left out) and
    whether it applies to a variant and seed (``applies``)."""

    name: str
    run: Callable[[StageContext, VariantSpec, int | None, Deps], StageRun]
    needs: tuple[str, ...] = ()
    per_seed: bool = False
    applies: Callable[[StageContext, VariantSpec, int | None], bool] = _always


#: every stage of a variant, in the order they run
STAGES = (
    Stage("enhance", enhance, applies=_enhanced),
    Stage("extract", extract, needs=("enhance",)),
    Stage("match", match, needs=("extract",)),
    Stage("tracks", tracks, needs=("match",)),
    Stage("quality", quality, needs=("enhance",), applies=_measured),
    Stage("map", mapping, needs=("match",), per_seed=True),
    Stage("dense", dense, needs=("map",), per_seed=True, applies=_densified),
    Stage("geo", georeference, needs=("map", "dense"), per_seed=True, applies=_georeferenced),
)
BY_NAME = {s.name: s for s in STAGES}


class Step(NamedTuple):
    """One stage of one variant: its ``key`` (the stage's record name), the
    stage, the seed (None for a stage done once), and the keys of the steps
    whose runs it takes."""

    key: str
    stage: str
    seed: int | None
    needs: tuple[str, ...]


def plan(ctx: StageContext, spec: VariantSpec, only: tuple[str, ...] | None = None) -> list[Step]:
    """The steps of a variant, in order: the stages done once, then those
    done per seed, seed by seed; ``only`` these stages where given."""
    steps: list[Step] = []
    keys: set[str] = set()
    for seed in [None] + ctx.seeds():
        for st in STAGES:
            if st.per_seed != (seed is not None) or (only is not None and st.name not in only) \
                    or not st.applies(ctx, spec, seed):
                continue
            key = st.name if seed is None else f"{st.name}-{seed}"
            needs = tuple(k for k in (n if n in keys else f"{n}-{seed}" for n in st.needs) if k in keys)
            steps.append(Step(key, st.name, seed, needs))
            keys.add(key)
    return steps


def run_step(ctx: StageContext, spec: VariantSpec, step: Step, *deps: StageRun) -> StageRun:
    """One step, given the runs of the steps it needs (in ``step.needs``'
    order): what every driver calls, in this process or as a task."""
    named = {k.split("-")[0] if k not in BY_NAME else k: r for k, r in zip(step.needs, deps)}
    return BY_NAME[step.stage].run(ctx, spec, step.seed, named)


def run_steps(ctx: StageContext, spec: VariantSpec, steps: list[Step]) -> dict[str, StageRun]:
    """The steps in order in this process; their runs by key."""
    runs: dict[str, StageRun] = {}
    for step in steps:
        runs[step.key] = run_step(ctx, spec, step, *(runs[k] for k in step.needs))
    return runs
