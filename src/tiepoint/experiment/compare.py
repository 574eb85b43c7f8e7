"""The experiment: does an enhancement help Structure-from-Motion?

The same images are reconstructed, with identical options and seeds, as
they are, after each chosen enhancement, and with a lowered SIFT peak
threshold (the control any honest claim must beat: a short sweep whose best
member is the control), optionally beside a reference set such as
normal-light twins.  Enhanced variants take their point colours from the
original images (OpenDroneMap issue 1301): geometry from the enhanced set,
colour from the camera.

Each measure is the paper's: images, keypoints per image, verified matches,
number of models, and for the largest model registered images, 3D points,
observations (tie points), mean track length and mean reprojection error;
with a reference model, camera position and rotation errors after a
similarity alignment.  With ``repeats`` > 1 the mapping runs with seeds
``seed .. seed + repeats - 1`` and the figures are means with a ``spread``
(standard deviation).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pycolmap

from .. import __version__
from ..geo.georeference import MODES as GCP_MODES, control_disagrees
from ..io.images import RAW_SUFFIXES, list_images, write_atomic
from ..methods import METHODS, resolve
from ..runtime import FolderInUse, die_with_parent
from ..sfm import reconstruct as R
from ..sfm.dense import DenseOptions
from ..sfm.workspace import Workspace, write_json
from . import stages as S
from .results import pick_control, summarise, tables_markdown

DEFAULT_SWEEP = (0.004, 0.002, 0.001)


class ExperimentError(Exception):
    """An experiment that cannot run as asked (bad inputs or options)."""


#: what a run says where one of its processes was killed (by hand, or by the kernel for memory)
PROCESS_DIED = ("a process running the variants died (killed by a signal, or by the system for memory); the "
                "stages it finished are kept: run the same command again to resume")


class WorkFailed(ExperimentError):
    """An experiment that ran and failed (a stage's work, not its inputs)."""


@dataclass
class ExperimentOptions:
    methods: list[str] = field(default_factory=lambda: ["clahe", "proposed"])
    pipelines: dict[str, str] = field(default_factory=dict)
    thresholds: list[float] = field(default_factory=lambda: list(DEFAULT_SWEEP))
    reference_images: Path | None = None
    reference_model: Path | None = None
    repeats: int = 1
    colours: str = "original"
    jpeg_quality: int = 95
    jobs: int = 0  # variants reconstructed at once, each in its own process (0: one per core)
    gcp: Path | None = None  # OpenDroneMap gcp_list.txt: georeference every variant, measure check points
    check: list[str] | None = None  # explicit check point names
    check_auto: str = "corners"  # or "spread"
    geo_max_error: float | None = None  # robust fit threshold in the file's units (metres for GPS)
    gcp_mode: str = "bundle"  # control in the bundle adjustment, or "similarity": one similarity fit
    gcp_std_xy: float = 0.01  # prior standard deviations of the surveyed coordinates (bundle mode)
    gcp_std_z: float = 0.1
    crs: str | None = None  # GPS georeferencing: the frame (default: the images' UTM zone)
    sfm: R.SfmOptions = field(default_factory=R.SfmOptions)
    dense: DenseOptions | None = None  # a dense cloud and mesh of each variant's first model
    # explicit variants instead of methods/pipelines/thresholds: [{"name", "pipeline", "peak_threshold", "detector"}]
    candidates: list[dict[str, Any]] | None = None
    names: list[str] | None = None  # reconstruct only these images of the folder (relative names)
    pairs: Path | None = None  # match exactly the image pairs of this file (COLMAP's match-list format)
    quality: bool = True  # the image quality metrics of every variant
    scheduler: str | None = None  # a Dask scheduler address: stages as tasks on its cluster (same results)
    georeference: bool = True  # to the control points, or else to the images' EXIF GPS where they have it

    @classmethod
    def fromdict(cls, d: dict[str, Any]) -> "ExperimentOptions":
        """The inverse of :meth:`todict` (an ``experiment.json``'s options)."""
        d = dict(d)
        d["sfm"] = R.SfmOptions(**d["sfm"])
        if d.get("dense"):
            d["dense"] = DenseOptions(**d["dense"])
        for k in ("reference_images", "reference_model", "gcp", "pairs"):
            if d.get(k):
                d[k] = Path(d[k])
        return cls(**d)

    def __post_init__(self) -> None:
        if self.repeats < 1:
            raise ValueError("repeats must be at least 1")
        if self.check_auto not in ("corners", "spread"):
            raise ValueError("check_auto must be 'corners' or 'spread'")
        if self.gcp_mode not in GCP_MODES:
            raise ValueError(f"gcp_mode must be one of {', '.join(GCP_MODES)}")
        if not (self.gcp_std_xy > 0 and self.gcp_std_z > 0):
            raise ValueError("the control standard deviations must be positive")
        if self.colours not in ("original", "enhanced"):
            raise ValueError("colours must be 'original' or 'enhanced'")
        for m in self.methods:
            if m not in METHODS:
                raise ValueError(f"unknown method {m!r} (known: {', '.join(METHODS)}); "
                                 "give a pipeline as NAME=PIPELINE instead")
        for name, text in self.pipelines.items():
            resolve(text)  # parse now: a typo fails before hours of work
            if name in METHODS or name in ("original", "reference") or name.startswith("sift-"):
                raise ValueError(f"pipeline name {name!r} is taken")
        if self.candidates is not None:
            names = [c["name"] for c in self.candidates]
            if len(set(names)) != len(names) or not names or names[0] != "original":
                raise ValueError("candidates must have distinct names, the first being 'original'")
            for c in self.candidates:
                if c.get("pipeline"):
                    resolve(c["pipeline"])
                detector_options(c.get("detector"))

    def todict(self) -> dict[str, Any]:
        d = asdict(replace(self, scheduler=None))  # where it runs is not what it computes
        d.pop("scheduler")
        d["sfm"] = self.sfm.todict()
        d["dense"] = self.dense.todict() if self.dense else None
        return d


@dataclass
class VariantSpec:
    name: str
    kind: str  # original | enhanced | sweep | reference
    source: Path
    pipeline: str = ""
    peak_threshold: float = R.COLMAP_PEAK_THRESHOLD
    #: the detector's own options (:data:`SfmOptions.DETECTOR <tiepoint.sfm.reconstruct.SfmOptions>`) where the
    #: variant sets them; empty: the run's
    detector: dict[str, Any] = field(default_factory=dict)


def detector_options(d: Any) -> dict[str, Any]:
    """A candidate's ``detector`` checked: a JSON object of the options
    :data:`~tiepoint.sfm.reconstruct.SfmOptions.DETECTOR` names, each valid."""
    if d is None:
        return {}
    if not isinstance(d, dict) or not set(d) <= set(R.SfmOptions.DETECTOR):
        raise ValueError(f"a candidate's detector must be an object of {', '.join(R.SfmOptions.DETECTOR)}, "
                         f"not {d!r}")
    R.SfmOptions(**d)  # each value checked as the options check it
    if "max_image_size" in d and not (type(d["max_image_size"]) is int and d["max_image_size"] >= 1):
        raise ValueError(f"a candidate's max_image_size must be a whole number of pixels, not {d['max_image_size']!r}")
    return dict(sorted(d.items()))


def plan_variants(images: Path, opts: ExperimentOptions) -> list[VariantSpec]:
    base = opts.sfm.peak_threshold
    if opts.candidates is not None:
        out = []
        for c in opts.candidates:
            t = float(c.get("peak_threshold", base))
            pipe = str(resolve(c["pipeline"])) if c.get("pipeline") else ""
            det = detector_options(c.get("detector"))
            kind = "enhanced" if pipe else ("original" if t == base and not det and not out else "sweep")
            out.append(VariantSpec(c["name"], kind, images, pipe, t, det))
        if opts.reference_images:
            out.append(VariantSpec("reference", "reference", Path(opts.reference_images), peak_threshold=base))
        return out
    out = [VariantSpec("original", "original", images, peak_threshold=base)]
    for m in opts.methods:
        out.append(VariantSpec(m, "enhanced", images, str(resolve(m)), base))
    for name, text in opts.pipelines.items():
        out.append(VariantSpec(name, "enhanced", images, str(resolve(text)), base))
    for t in opts.thresholds:
        out.append(VariantSpec(f"sift-{t:g}", "sweep", images, peak_threshold=float(t)))
    if opts.reference_images:
        out.append(VariantSpec("reference", "reference", Path(opts.reference_images), peak_threshold=base))
    return out


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _refuse_raw(folder: Path, names: list[str]) -> None:
    raw = [n for n in names if Path(n).suffix.lower() in RAW_SUFFIXES]
    if raw:
        raise ExperimentError(
            f"{folder}: {len(raw)} camera RAW file(s) ({raw[0]} ...), which COLMAP cannot read; "
            f"develop them to 16-bit TIFF first (tiepoint enhance {folder} TIFF_DIR --method \"gamma g=1\") "
            f"and compare the TIFFs")


def refuse_overlap(images: Path, workspace: Path) -> None:
    """The workspace may not lie inside the images folder (a second run
    would read its own enhanced images as inputs), nor the images inside
    the workspace."""
    i, w = images.resolve(), workspace.resolve()
    if w == i or i in w.parents:
        raise ExperimentError(f"{workspace}: refusing a workspace inside the images folder {images} "
                              "(its enhanced images would be read as inputs); choose a folder beside it")
    if w in i.parents:
        raise ExperimentError(f"{images}: the images folder is inside the workspace {workspace}; "
                              "choose a workspace elsewhere")


class Experiment:
    @classmethod
    def reopen(cls, workspace: str | Path, log: Callable[[str], None] = _log,
               **changes: Any) -> tuple["Experiment", str]:
        """The experiment a workspace holds, from its ``experiment.json``
        (images, options with ``changes`` applied, and the command line that
        made it)."""
        ws = Workspace(workspace)
        if not ws.experiment.is_file():
            raise ExperimentError(f"{workspace}: not an experiment workspace (no experiment.json)")
        try:
            doc = json.loads(ws.experiment.read_text())
            opts = replace(ExperimentOptions.fromdict(doc["options"]), **changes)
            images = doc["images"]
        except (ValueError, KeyError, TypeError) as e:
            raise ExperimentError(f"{ws.experiment}: not a readable experiment record ({type(e).__name__}: {e})") \
                from None
        return cls(images, workspace, opts, log), doc.get("command", "")

    def __init__(self, images: str | Path, workspace: str | Path, opts: ExperimentOptions,
                 log: Callable[[str], None] = _log):
        self.images = Path(images)
        self.ws = Workspace(workspace)
        self.opts = opts
        self.log = log
        if not self.images.is_dir():
            raise ExperimentError(f"{self.images}: not a folder of images")
        refuse_overlap(self.images, self.ws.root)
        self.names = [str(p.relative_to(self.images)) for p in list_images(self.images)]
        if opts.names is not None:
            unknown = sorted(set(opts.names) - set(self.names))
            if unknown:
                raise ExperimentError(f"{self.images}: has no image {unknown[0]}")
            self.names = sorted(opts.names)
        _refuse_raw(self.images, self.names)
        if opts.reference_images and Path(opts.reference_images).is_dir():
            _refuse_raw(opts.reference_images, [p.name for p in list_images(opts.reference_images)])
        if len(self.names) < 2:
            raise ExperimentError(f"{self.images}: needs at least two images, found {len(self.names)}")
        self.gcp = None
        self.split: tuple[list[str], list[str]] = ([], [])
        if opts.gcp:
            from ..geo.gcp import parse_gcp, split_targets

            self.gcp = parse_gcp(opts.gcp)
            try:
                self.split = split_targets(self.gcp.targets, opts.check, opts.check_auto, opts.sfm.seed)
            except ValueError as e:
                raise ExperimentError(str(e)) from None
        # without control, images that carry GPS are georeferenced to it
        self.gps_images = 0
        if self.gcp is None and opts.georeference:
            from ..geo.gps import image_fixes

            self.gps_images = len(image_fixes(self.images, self.names)[0])
        self._reference: pycolmap.Reconstruction | None = None
        if opts.reference_model and not Path(opts.reference_model).is_dir():
            raise ExperimentError(f"{opts.reference_model}: not a COLMAP model folder")

    @property
    def reference(self) -> pycolmap.Reconstruction | None:
        """The reference model for pose errors (read when first needed)."""
        if self._reference is None and self.opts.reference_model:
            try:
                self._reference = R.read_model(Path(self.opts.reference_model))
            except Exception as e:
                raise ExperimentError(f"{self.opts.reference_model}: not a COLMAP model ({e})") from None
        return self._reference

    # ------------------------------------------------------- per variant

    def image_dir(self, spec: VariantSpec) -> Path:
        """The images the variant reconstructs."""
        return self.ws.variant(spec.name).images if spec.kind == "enhanced" else spec.source

    def names_of(self, spec: VariantSpec) -> list[str]:
        if spec.kind != "reference" or self.opts.names is not None:
            return self.names
        return [str(p.relative_to(spec.source)) for p in list_images(spec.source)]

    def sfm(self, spec: VariantSpec) -> R.SfmOptions:
        return replace(self.opts.sfm, peak_threshold=spec.peak_threshold, **spec.detector)

    @property
    def georeferenced(self) -> bool:
        """Whether the variants are georeferenced: to control points, or
        else to the EXIF GPS of the images."""
        return self.opts.georeference and (self.gcp is not None or self.gps_images > 0)

    def seeds(self) -> list[int]:
        return [self.opts.sfm.seed + i for i in range(self.opts.repeats)]

    def run_variant(self, spec: VariantSpec) -> dict[str, Any]:
        """Every stage of one variant, in this process, then its results."""
        t0 = time.perf_counter()
        self.ws.variant(spec.name).root.mkdir(parents=True, exist_ok=True)
        runs: dict[str, S.StageRun] = {}
        if spec.kind == "enhanced":
            runs["enhance"] = S.enhance(self, spec)
        runs["extract"] = S.extract(self, spec)
        runs["match"] = S.match(self, spec, runs["extract"])
        if self.opts.quality and spec.kind in ("enhanced", "original", "reference"):
            runs["quality"] = S.quality(self, spec)
        for i, seed in enumerate(self.seeds()):
            m = runs[f"map-{seed}"] = S.mapping(self, spec, seed, runs["match"])
            d = None
            if i == 0 and self.opts.dense is not None:
                d = runs[f"dense-{seed}"] = S.dense(self, spec, seed, m)
            if self.georeferenced:
                runs[f"geo-{seed}"] = S.georeference(self, spec, seed, m, products=(i == 0), densified=d)
        return self.collect(spec, runs, time.perf_counter() - t0)

    def collect(self, spec: VariantSpec, runs: dict[str, S.StageRun], wall: float) -> dict[str, Any]:
        """The variant's results from its stage records and the models on
        disk (measured from disk, so a resumed run reads the same)."""
        v = self.ws.variant(spec.name)
        names = self.names_of(spec)
        feats = R.feature_stats(v.database)
        repeats = []
        dense = None
        for i, seed in enumerate(self.seeds()):
            m = runs[f"map-{seed}"]
            models = R.load_models(v.sparse(seed))
            stats = R.model_stats(models, names)
            stats["seed"] = seed
            stats["map_seconds"] = m.seconds
            if self.reference is not None and models:
                stats["pose"] = R.pose_errors(models[0], self.reference)
            if f"dense-{seed}" in runs:
                d = runs[f"dense-{seed}"]
                dense = {**d.record["result"], "fingerprint": d.record["fingerprint"], "run_seconds": d.ran}
            if f"geo-{seed}" in runs:
                geo = runs[f"geo-{seed}"].record
                stats["georeference"] = geo["georeference"]
                if "accuracy" in geo:
                    stats["accuracy"] = geo["accuracy"]
            repeats.append(stats)
        maps = [runs[f"map-{s}"] for s in self.seeds()]
        colmap_s = runs["extract"].seconds + runs["match"].seconds + sum(m.seconds for m in maps)
        out = {
            "name": spec.name, "kind": spec.kind, "pipeline": spec.pipeline, "peak_threshold": spec.peak_threshold,
            "detector": spec.detector,
            "images": feats.images, "keypoints": feats.keypoints, "matches": feats.matches,
            "verified_pairs": feats.verified_pairs, "matcher": runs["match"].record.get("matcher"),
            "mapper": maps[0].record.get("mapper", "incremental"),
        }
        out.update(_aggregate(repeats))
        if "georeference" in repeats[0]:  # the first seed's, which made the DSM and orthophoto
            out["georeference"] = repeats[0]["georeference"]
        out["unregistered"] = repeats[0]["unregistered"]
        out["per_model"] = repeats[0]["per_model"]
        out["repeats"] = repeats
        quality = runs["quality"].record["quality"] if "quality" in runs else {}
        out["quality"] = quality_summary(quality)
        out["quality_per_image"] = quality
        out["cameras"] = feats.cameras
        out["keypoints_per_image"] = feats.keypoints_per_image
        out["colmap_seconds"] = colmap_s
        out["enhance_seconds"] = runs["enhance"].seconds if "enhance" in runs else 0.0
        out["seconds"] = colmap_s + out["enhance_seconds"]
        # this run only (stages skipped on a resume cost nothing here)
        out["run_seconds"] = wall
        out["run_colmap_seconds"] = runs["extract"].ran + runs["match"].ran + sum(m.ran for m in maps)
        out["geo_run_seconds"] = sum(r.ran for k, r in runs.items() if k.startswith("geo-"))
        if dense is not None:
            for k in ("dense_points", "mesh_vertices", "mesh_faces", "dense_seconds"):
                out[k] = dense[k]
            out["dense"] = {k: dense[k] for k in dense if k not in ("fingerprint", "run_seconds", "paths")}
            out["dense_run_seconds"] = dense.get("run_seconds", 0.0)
        out["paths"] = {"images": str(self.image_dir(spec)), "database": str(v.database),
                        "models": [str(v.sparse(r["seed"])) for r in repeats],
                        "ply": [str(v.ply(r["seed"])) for r in repeats if v.ply(r["seed"]).exists()]}
        if dense is not None and "paths" in dense:
            out["paths"]["dense_cloud"] = dense["paths"]["cloud"]
            out["paths"]["mesh"] = dense["paths"].get("mesh")
        return out

    # -------------------------------------------------------------- whole

    def run(self, command: str = "", annotate: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
        """Every variant, then ``results.json`` and ``tables.md``, holding
        the workspace's lock (a second run at once is refused); ``annotate``
        may add to the results before they are written."""
        self.ws.root.mkdir(parents=True, exist_ok=True)
        try:
            lock = self.ws.lock().acquire()
        except FolderInUse as e:
            raise ExperimentError(str(e)) from None
        try:
            self.ws.claim()
            return self._run(command, annotate)
        except S.StageError as e:
            raise WorkFailed(str(e)) from None
        except BrokenProcessPool:
            raise WorkFailed(PROCESS_DIED) from None
        finally:
            lock.release()

    def _run(self, command: str, annotate: Callable[[dict[str, Any]], None] | None) -> dict[str, Any]:
        t0 = time.perf_counter()
        specs = plan_variants(self.images, self.opts)
        for spec in specs:  # a folder of the workspace that is a link is refused now, before any work
            self.ws.variant(spec.name).images
        write_json(self.ws.experiment, {"images": str(self.images), "options": self.opts.todict(),
                                        "command": command, "versions": versions()})
        self._share_pairs()
        jobs = min(self.opts.jobs or os.cpu_count() or 1, len(specs))
        t_variants = time.perf_counter()
        if self.opts.scheduler is not None:
            results = self._run_dask(specs)
            jobs = len(specs)
        elif jobs > 1:
            ctx = multiprocessing.get_context("spawn")
            level = int(pycolmap.logging.minloglevel)
            with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_start,
                                     initargs=(os.getpid(), level)) as pool:
                results = list(pool.map(_run_in_process, [(self.images, self.ws.root, self.opts, s) for s in specs]))
        else:
            results = [self._announce_and_run(s) for s in specs]
        t_variants = time.perf_counter() - t_variants
        check_cameras(results)
        control = pick_control(results)
        total = time.perf_counter() - t0
        colmap = sum(r["run_colmap_seconds"] for r in results)
        enhance = sum(r["enhance_seconds"] for r in results if r["run_colmap_seconds"] > 0)
        busy = sum(r["run_seconds"] for r in results) + (total - t_variants)
        geo = sum(r.get("geo_run_seconds", 0.0) for r in results)
        dense = sum(r.get("dense_run_seconds", 0.0) for r in results)
        own = busy - colmap - geo - dense
        doc = {
            "tiepoint": __version__, "versions": versions(), "images": str(self.images), "command": command,
            "options": self.opts.todict(), "control": control, "variants": results,
            "gcp": None if self.gcp is None else {
                "file": str(self.opts.gcp), "projection": self.gcp.projection, "targets": len(self.gcp.targets),
                "control": self.split[0], "check": self.split[1],
                "split": "explicit" if self.opts.check is not None else self.opts.check_auto,
                "z_meaningful": not self.gcp.flat_z},
            "summary": summarise(results, control),
            "timing": {"wall_seconds": total, "jobs": jobs, "busy_seconds": busy, "colmap_seconds": colmap,
                       "georeference_seconds": geo, "dense_seconds": dense,
                       "enhance_seconds": enhance, "other_seconds": max(own - enhance, 0.0),
                       "overhead_fraction": own / busy if busy else 0.0,
                       "other_fraction": max(own - enhance, 0.0) / busy if busy else 0.0},
        }
        if colmap == 0.0 and dense == 0.0 and geo == 0.0:  # nothing computed now: keep the timing of the run that did it
            try:
                before = json.loads(self.ws.results.read_text())["timing"]
                if before.get("colmap_seconds", 0) > 0:
                    doc["timing"] = {**before, "resumed": True, "resume_seconds": total}
            except (OSError, ValueError, KeyError, TypeError):
                pass
        if annotate is not None:
            annotate(doc)
        write_json(self.ws.results, doc)
        write_atomic(self.ws.tables, tables_markdown(doc).encode())
        return doc

    def _share_pairs(self) -> None:
        """Spatial and retrieval matching: the pairs, chosen once from the
        originals (their GPS, or their appearance), that every variant then
        matches, so that variants differ only in their features."""
        sfm = self.opts.sfm
        if self.opts.pairs is not None or sfm.matcher not in ("auto", "spatial", "retrieval", "sequential"):
            return
        positions = None
        if sfm.matcher != "retrieval" and (sfm.matcher == "spatial" or len(self.names) > R.EXHAUSTIVE_UP_TO):
            from ..geo.gps import image_fixes, projected

            positions = projected(image_fixes(self.images, self.names)[0])[0]
            if len(positions) < len(self.names):
                if sfm.matcher == "spatial":
                    raise ExperimentError(f"{self.images}: spatial matching needs GPS in every image's EXIF; "
                                          f"{len(self.names) - len(positions)} have none")
                positions = None
        matcher = R.choose_matcher(self.names, positions is not None, sfm.matcher)
        if any(c.isspace() for n in self.names for c in n):  # COLMAP's pair lists are "name name" lines
            self.log(f"  image names with spaces: COLMAP's own {matcher} matcher instead of shared pairs")
            if matcher == "retrieval":
                self.opts = replace(self.opts, sfm=replace(sfm, matcher="exhaustive"))
            return
        if matcher in ("spatial", "retrieval", "sequential"):
            path = S.shared_pairs(self.ws, self.images, self.names, sfm, matcher, positions, self.log)
            self.opts = replace(self.opts, pairs=path)

    def _run_dask(self, specs: list[VariantSpec]) -> list[dict[str, Any]]:
        """Every stage of every variant as a task on a Dask cluster (its
        workers see the same file system), each after the stages it needs;
        the same stage functions as a local run, so the same results."""
        try:
            from distributed import Client
        except ImportError:
            raise ExperimentError("--scheduler needs Dask: pip install 'tiepoint[dask]'") from None
        sched = self.opts.scheduler
        client = sched if isinstance(sched, Client) else Client(sched)
        job = (self.images, self.ws.root, replace(self.opts, scheduler=None), int(pycolmap.logging.minloglevel))
        try:
            futures = []
            for spec in specs:
                def task(stage: str, *deps: Any, seed: int | None = None):
                    return client.submit(_stage_task, job, spec, stage, seed, *deps, pure=False,
                                         key=f"tiepoint-{spec.name}-{stage}-{seed}-{os.getpid()}-{time.time_ns()}")
                runs = {}
                if spec.kind == "enhanced":
                    runs["enhance"] = task("enhance")
                runs["extract"] = task("extract", *runs.values())
                runs["match"] = task("match", runs["extract"])
                if self.opts.quality and spec.kind in ("enhanced", "original", "reference"):
                    runs["quality"] = task("quality", runs.get("enhance", runs["extract"]))
                for i, seed in enumerate(self.seeds()):
                    m = runs[f"map-{seed}"] = task("map", runs["match"], seed=seed)
                    d = None
                    if i == 0 and self.opts.dense is not None:
                        d = runs[f"dense-{seed}"] = task("dense", m, seed=seed)
                    if self.georeferenced:
                        runs[f"geo-{seed}"] = task("geo", m, *([d] if d is not None else []), seed=seed)
                futures.append(client.submit(_collect_task, job, spec, list(runs), *runs.values(), pure=False,
                                             key=f"tiepoint-{spec.name}-collect-{os.getpid()}-{time.time_ns()}"))
            return client.gather(futures)
        finally:
            if client is not sched:
                client.close()

    def _announce_and_run(self, spec: VariantSpec) -> dict[str, Any]:
        self.log(f"[{spec.name}] {spec.kind}" + (f": {spec.pipeline}" if spec.pipeline else
                                                  f", SIFT peak threshold {spec.peak_threshold:g}"))
        return self.run_variant(spec)


def _worker_start(parent: int, level: int) -> None:
    """A variant worker: dies with the run that started it, logs as it does."""
    die_with_parent(parent)
    pycolmap.logging.minloglevel = level


def _run_in_process(job: tuple) -> dict[str, Any]:
    images, root, opts, spec = job
    return Experiment(images, root, opts)._announce_and_run(spec)


_EXPERIMENTS: dict[str, "Experiment"] = {}


def _task_experiment(job: tuple) -> Experiment:
    """The experiment of a Dask task, made once per worker process."""
    images, root, opts, level = job
    pycolmap.logging.minloglevel = level
    key = json.dumps([str(images), str(root), opts.todict()], sort_keys=True, default=str)
    if key not in _EXPERIMENTS:
        _EXPERIMENTS[key] = Experiment(images, root, opts)
    return _EXPERIMENTS[key]


def _stage_task(job: tuple, spec: VariantSpec, stage: str, seed: int | None, *deps: S.StageRun) -> S.StageRun:
    """One stage of one variant (a Dask task); ``deps`` are the runs of the
    stages it follows."""
    exp = _task_experiment(job)
    if stage == "enhance":
        return S.enhance(exp, spec)
    if stage == "extract":
        return S.extract(exp, spec)
    if stage == "quality":
        return S.quality(exp, spec)
    if stage == "match":
        return S.match(exp, spec, deps[0])
    if stage == "map":
        return S.mapping(exp, spec, seed, deps[0])
    if stage == "dense":
        return S.dense(exp, spec, seed, deps[0])
    if stage == "geo":
        first = seed == exp.seeds()[0]
        return S.georeference(exp, spec, seed, deps[0], products=first, densified=deps[1] if len(deps) > 1 else None)
    raise ValueError(f"unknown stage {stage!r}")


def _collect_task(job: tuple, spec: VariantSpec, names: list[str], *runs: S.StageRun) -> dict[str, Any]:
    """A variant's results from its stage runs (a Dask task)."""
    exp = _task_experiment(job)
    t = time.perf_counter()
    out = exp.collect(spec, dict(zip(names, runs)), 0.0)
    out["run_seconds"] = sum(r.ran for r in runs) + time.perf_counter() - t
    return out


def quality_summary(per_image: dict[str, dict]) -> dict[str, Any]:
    """Means over the images of the per-image metrics (``metrics()`` dicts);
    infinite PSNRs (identical images) are left out of the PSNR mean."""
    if not per_image:
        return {}
    out: dict[str, Any] = {}
    first = next(iter(per_image.values()))
    for side in ("original", "enhanced"):
        if side in first:
            out[side] = {k: float(np.mean([m[side][k] for m in per_image.values()])) for k in first[side]}
    for k in ("mse", "psnr", "ambe", "cef"):
        if k in first:
            vals = [m[k] for m in per_image.values() if isinstance(m[k], (int, float)) and math.isfinite(m[k])]
            out[k] = float(np.mean(vals)) if vals else math.inf
    return out


def versions() -> dict[str, str]:
    import cv2

    return {"tiepoint": __version__, "pycolmap": pycolmap.__version__, "opencv": cv2.__version__,
            "numpy": np.__version__, "python": platform.python_version(), "platform": platform.platform()}


def _aggregate(repeats: list[dict[str, Any]]) -> dict[str, Any]:
    keys = ("models", "registered", "points3D", "observations", "track_length", "reprojection_error")
    out: dict[str, Any] = {}
    spread: dict[str, float] = {}
    for k in keys:
        vals = np.array([r[k] for r in repeats], dtype=np.float64)
        finite = vals[np.isfinite(vals)]
        out[k] = float(finite.mean()) if finite.size else math.nan
        spread[k] = float(finite.std()) if finite.size else math.nan
        if k in ("models", "registered", "points3D", "observations") and len(repeats) == 1:
            out[k] = int(vals[0])
    accs = [r["accuracy"] for r in repeats if r.get("accuracy") and "error" not in r["accuracy"]]
    if accs:
        out["accuracy"] = dict(accs[0])
        for k in ("rmse_xy", "rmse_z", "control_rmse_xy", "control_rmse_z"):
            vals = [a[k] for a in accs if isinstance(a[k], float) and math.isfinite(a[k])]
            out["accuracy"][k] = float(np.mean(vals)) if vals else math.nan
            spread[k] = float(np.std(vals)) if vals else math.nan
        out["accuracy"].pop("warning", None)  # said again of the means the table shows, not of one repeat
        prior = accs[0].get("bundle")  # bundle mode: the priors every repeat had
        if prior:
            warning = control_disagrees(out["accuracy"]["control_rmse_xy"], out["accuracy"]["control_rmse_z"],
                                        prior["std_xy"], prior["std_z"])
            if warning:
                out["accuracy"]["warning"] = warning
    elif repeats and repeats[0].get("accuracy"):
        out["accuracy"] = repeats[0]["accuracy"]
    poses = [r.get("pose") for r in repeats if r.get("pose")]
    if poses:
        out["pose"] = {k: float(np.mean([p[k] for p in poses])) for k in poses[0]}
        spread["position_median"] = float(np.std([p["position_median"] for p in poses]))
    out["spread"] = spread
    return out


def check_cameras(results: list[dict[str, Any]]) -> None:
    """The camera COLMAP infers (model, size, focal prior) must be the same
    for the originals and every variant made from them: otherwise EXIF was
    lost and the comparison would be unfair.  Fails loudly."""
    base = next(r for r in results if r["kind"] == "original")
    key = [(c["model"], c["width"], c["height"], round(c["params"][0], 6), c["prior_focal_length"])
           for c in base["cameras"]]
    for r in results:
        if r["kind"] in ("enhanced", "sweep"):
            k = [(c["model"], c["width"], c["height"], round(c["params"][0], 6), c["prior_focal_length"])
                 for c in r["cameras"]]
            if k != key:
                raise ExperimentError(f"variant {r['name']}: COLMAP inferred cameras {k} from its images, "
                                      f"but {key} from the originals (metadata lost?)")
