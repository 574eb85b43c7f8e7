"""The experiment: does an enhancement help Structure-from-Motion?

The same images are reconstructed, with identical options and seeds, as
they are, after each chosen enhancement, and with a lowered SIFT peak
threshold (the control any honest claim must beat: a short sweep whose best
member is the control), optionally beside a reference set such as
normal-light twins (:func:`~tiepoint.experiment.options.plan_variants`).
Enhanced variants take their point colours from the original images
(OpenDroneMap issue 1301): geometry from the enhanced set, colour from the
camera.

Each variant's stages are those of the stage table
(:data:`tiepoint.experiment.stages.STAGES`), run in this process, each
step on a local pool of processes as soon as the steps it needs are done
(:func:`run_on_pool`), or each step as a task on a Dask cluster: the same
steps, so the same results.  Each measure is the paper's: images,
keypoints per image, verified matches, number of models, and for the
largest model registered images, 3D points, observations (tie points),
mean track length and mean reprojection error; with a reference model,
camera position and rotation errors after a similarity alignment.  With
``repeats`` > 1 the mapping runs with seeds ``seed .. seed + repeats - 1``
and the figures are means with a ``spread`` (standard deviation).
"""

from __future__ import annotations

import json
import math
import platform
import time
from concurrent.futures import FIRST_COMPLETED, Executor, Future, as_completed, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pycolmap

from .. import __version__
from ..geo.georeference import control_disagrees
from ..io.files import remove_stale_parts, room_problem, write_atomic, write_json
from ..runtime import FolderInUse, dask_client, pool_size, process_pool
from ..sfm import reconstruct as R
from ..sfm.ledger import StageError, StageRun
from ..text import duration
from . import look
from . import stages as S
from .context import StageContext, log as default_log
from .options import (PROCESS_DIED, ExperimentError, ExperimentOptions, VariantSpec, WorkFailed,
                      plan_variants)
from .results import pick_control, summarise, tables_markdown
from .workspace import Workspace

#: the memory a process reconstructing one variant may take, for :func:`~tiepoint.runtime.pool_size`
VARIANT_MEMORY = 1 << 30
#: the least free room a compare starts with (its databases and models alone take tens of MB)
MIN_FREE = 256 << 20


class Experiment:
    #: how a local pool of two or more processes runs the variants: ``steps``, every step as soon as the steps it
    #: needs are done (:func:`run_on_pool`); ``variants``, each variant whole in one process (until 24 December,
    #: kept as the benchmarks' baseline). The results are the same; only the wall time differs.
    schedule = "steps"

    @classmethod
    def reopen(cls, workspace: str | Path, log: Callable[[str], None] = default_log,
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
                 log: Callable[[str], None] = default_log, inside: Path | None = None):
        self.ctx = StageContext.open(images, workspace, opts, log, inside)

    # the context's parts, as the experiment's
    images = property(lambda self: self.ctx.images)
    ws = property(lambda self: self.ctx.ws)
    names = property(lambda self: self.ctx.names)
    log = property(lambda self: self.ctx.log)
    gcp = property(lambda self: self.ctx.control.gcp)
    split = property(lambda self: self.ctx.control.split)

    @property
    def opts(self) -> ExperimentOptions:
        return self.ctx.opts

    @opts.setter
    def opts(self, value: ExperimentOptions) -> None:
        self.ctx.opts = value

    # -------------------------------------------------------------- whole

    def run(self, command: str = "", annotate: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
        """Every variant, then ``results.json`` and ``tables.md``, holding
        the workspace's lock (a second run at once is refused); ``annotate``
        may add to the results before they are written."""
        self.ws.root.mkdir(parents=True, exist_ok=True)
        full = room_problem(self.ws.root, MIN_FREE)
        if full:
            raise WorkFailed(f"{self.ws.root}: {full}")
        try:
            lock = self.ws.lock().acquire()
        except FolderInUse as e:
            raise ExperimentError(str(e)) from None
        try:
            self.ws.claim()
            return self._run(command, annotate)
        except StageError as e:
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
        remove_stale_parts(self.ctx.features)  # the kept detections' folder too; a killed run's half files go
        write_json(self.ws.experiment, {"images": str(self.images), "options": self.opts.todict(),
                                        "command": command, "versions": versions()})
        self._share_pairs()
        t_variants = time.perf_counter()
        results, jobs = self._variants(specs)
        t_variants = time.perf_counter() - t_variants
        check_cameras(results)
        control = pick_control(results)
        doc = {
            "tiepoint": __version__, "versions": versions(), "images": str(self.images), "command": command,
            "options": self.opts.todict(), "control": control, "variants": results,
            "gcp": self._gcp_record(), "summary": summarise(results, control),
            "timing": timing(results, time.perf_counter() - t0, t_variants, jobs),
        }
        if doc["timing"]["colmap_seconds"] == 0.0 and doc["timing"]["dense_seconds"] == 0.0 \
                and doc["timing"]["georeference_seconds"] == 0.0:  # nothing computed now: keep the timing of the
            doc["timing"] = self._timing_before(doc["timing"])  # run that did it
        doc["verdict"] = doc["summary"]["verdict"]
        if annotate is not None:
            annotate(doc)
        write_json(self.ws.results, doc)
        write_atomic(self.ws.tables, tables_markdown(doc).encode())
        return doc

    def _variants(self, specs: list[VariantSpec]) -> tuple[list[dict[str, Any]], int]:
        """Every variant's results, and how many processes ran at once: as
        steps on a Dask cluster, step by step on a local pool
        (:func:`run_on_pool`), or one variant after the other here."""
        if self.opts.scheduler is not None:
            return self._run_dask(specs), len(specs)
        at_most = len(specs) * (self.opts.repeats if self.schedule == "steps" else 1)  # the seeds map at once
        jobs = pool_size(self.opts.jobs, at_most, VARIANT_MEMORY)
        if jobs > 1:
            with process_pool(jobs, colmap_log=int(pycolmap.logging.minloglevel)) as pool:
                return run_on_pool(pool, jobs, self.ctx, specs, self.schedule == "variants"), jobs
        pace = Pace(len(specs), jobs, self.log)
        return [pace.done(run_variant(self.ctx, s)) for s in specs], jobs

    def _gcp_record(self) -> dict[str, Any] | None:
        gcp = self.gcp
        if gcp is None:
            return None
        return {"file": str(self.opts.gcp), "projection": gcp.projection, "targets": len(gcp.targets),
                "control": self.split[0], "check": self.split[1],
                "split": "explicit" if self.opts.check is not None else self.opts.check_auto,
                "z_meaningful": not gcp.flat_z}

    def _timing_before(self, now: dict[str, Any]) -> dict[str, Any]:
        """The timing of the run that computed the results, where this run
        only read them (``resumed``), else this run's."""
        try:
            before = json.loads(self.ws.results.read_text())["timing"]
            if before.get("colmap_seconds", 0) > 0:
                return {**before, "resumed": True, "resume_seconds": now["wall_seconds"]}
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            pass
        return now

    def _share_pairs(self) -> None:
        """Spatial and retrieval matching: the pairs, chosen once from the
        originals (their GPS, or their appearance), that every variant then
        matches, so that variants differ only in their features."""
        sfm = self.opts.sfm
        if self.opts.pairs is not None or sfm.matcher not in ("auto", "spatial", "retrieval", "sequential"):
            return
        positions = None
        if sfm.matcher != "retrieval" and (sfm.matcher == "spatial" or len(self.names) > R.EXHAUSTIVE_UP_TO):
            from ..geo.gps import ONE_PLACE, projected, spread_out

            positions = projected(self.ctx.control.fixes)[0]
            if positions and not spread_out(positions):
                if sfm.matcher == "spatial":
                    raise ExperimentError(f"{self.images}: spatial matching needs GPS that tells the images apart; "
                                          f"every image's is within {ONE_PLACE:g} m of one place")
                self.log(f"  warning: every image's GPS is within {ONE_PLACE:g} m of one place: pairs are chosen by "
                         "the images, not by their GPS")
                positions = {}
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
            path = look.shared_pairs(self.ws, self.images, self.names, sfm, matcher, positions, self.log)
            self.opts = replace(self.opts, pairs=path)

    def _run_dask(self, specs: list[VariantSpec]) -> list[dict[str, Any]]:
        """Every step of every variant as a task on a Dask cluster (its
        workers see the same file system), each after the steps it needs;
        the same steps as a local run, so the same results."""
        try:
            client, owned = dask_client(self.opts.scheduler)
        except ValueError as e:
            raise ExperimentError(str(e)) from None
        ctx = replace(self.ctx, opts=replace(self.opts, scheduler=None))
        level = int(pycolmap.logging.minloglevel)
        try:
            futures = []
            for spec in specs:
                runs: dict[str, Any] = {}
                for step in S.plan(ctx, spec):
                    runs[step.key] = client.submit(_step_task, ctx, level, spec, step, *(runs[k] for k in step.needs),
                                                   pure=False, key=_task_key(spec.name, step.key))
                futures.append(client.submit(_collect_task, ctx, spec, list(runs), *runs.values(), pure=False,
                                             key=_task_key(spec.name, "collect")))
            return client.gather(futures)
        finally:
            if owned:
                client.close()


def _task_key(variant: str, step: str) -> str:
    import os

    return f"tiepoint-{variant}-{step}-{os.getpid()}-{time.time_ns()}"


class Pace:
    """The time an experiment has left, said as each variant finishes: the
    variants still to run at the pace of those done so far (their seconds,
    ``jobs`` at once); nothing for a variant that was only read back."""

    def __init__(self, total: int, jobs: int, log: Callable[[str], None]):
        self.total, self.jobs, self.log = total, max(1, jobs), log
        self.finished, self.ran = 0, []

    def done(self, result: dict[str, Any]) -> dict[str, Any]:
        self.finished += 1
        if result.get("run_seconds", 0) > 1:
            self.ran.append(float(result["run_seconds"]))
        left = self.total - self.finished
        if left and self.ran:
            eta = sum(self.ran) / len(self.ran) * math.ceil(left / self.jobs)
            self.log(f"  {result['name']} done ({self.finished} of {self.total} variants): about "
                     f"{duration(eta)} left at this pace")
        return result


def announce(ctx: StageContext, spec: VariantSpec) -> None:
    """The log's line as a variant starts: its name, kind and pipeline or threshold."""
    ctx.log(f"[{spec.name}] {spec.kind}" + (f": {spec.pipeline}" if spec.pipeline else
                                             f", SIFT peak threshold {spec.peak_threshold:g}"))


def run_variant(ctx: StageContext, spec: VariantSpec) -> dict[str, Any]:
    """Every step of one variant (:func:`~tiepoint.experiment.stages.plan`),
    in this process, then its results."""
    announce(ctx, spec)
    t0 = time.perf_counter()
    ctx.ws.variant(spec.name).root.mkdir(parents=True, exist_ok=True)
    runs = S.run_steps(ctx, spec, S.plan(ctx, spec))
    return variant_results(ctx, spec, runs, time.perf_counter() - t0)



#: the collection of a variant's results, the last step of its plan on a pool
COLLECT = "collect"
_COLLECT_STEP = S.Step(COLLECT, COLLECT, None, ())


def run_on_pool(pool: Executor, jobs: int, ctx: StageContext, specs: list[VariantSpec],
                by_variant: bool = False) -> list[dict[str, Any]]:
    """Every step of every variant on a local pool of ``jobs`` processes,
    each as soon as the steps it needs are done: of the steps ready to run,
    that of the variant with the most steps not yet started
    (:class:`StepQueue`), so that the third of three variants on two
    processes starts when the first's extraction ends instead of running
    alone after the others, and a variant's seeds map at once.  The steps
    are those of a variant run in one process, with the same options and
    seeds, so the results are too (``tests/test_schedule.py``).  A step
    that ran a minute or more, and each variant as it finishes, says the
    time left at the pace of the steps done (:class:`StepPace`).
    ``by_variant`` runs each variant whole in one process instead, as
    until 24 December (``bench_survey_scale.py --configs by-variant``).
    Results in the variants' order; a variant that failed is said after
    the others have finished, the first in that order."""
    if by_variant:
        pace = Pace(len(specs), jobs, ctx.log)
        futures = [pool.submit(run_variant, ctx, s) for s in specs]
        for f in as_completed(futures):
            if f.exception() is None:
                pace.done(f.result())
        return [f.result() for f in futures]  # a failure said in the variants' order
    level = int(pycolmap.logging.minloglevel)
    queue, pace = StepQueue(ctx, specs), StepPace(jobs)
    running: dict[Future, tuple[VariantSpec, S.Step, float]] = {}
    while True:
        while len(running) < jobs and (taken := queue.take()) is not None:
            spec, step, deps = taken
            if queue.starting(spec):
                announce(ctx, spec)
            task = (_collect_task, ctx, spec, list(deps)) if step.key == COLLECT else (_step_task, ctx, level, spec,
                                                                                         step)
            running[pool.submit(*task, *deps.values())] = (spec, step, time.perf_counter())
        if not running:
            break
        for f in wait(running, return_when=FIRST_COMPLETED).done:
            spec, step, _ = running.pop(f)
            if (e := f.exception()) is not None:
                if isinstance(e, BrokenProcessPool) or not isinstance(e, Exception):
                    raise e  # a worker killed, or interrupted: the run ends here
                queue.failed(spec, step, e)
                continue
            if step.key == COLLECT:
                queue.collected(spec, f.result())
                said = f"  {spec.name} done ({len(queue.done)} of {len(specs)} variants)"
            else:
                run = f.result()
                queue.finished(spec, step, run)
                pace.add(step, run)
                if run.ran < PACE_STEP:
                    continue
                said = f"  {spec.name}: {step.key} done ({queue.steps_done} of {queue.steps} steps)"
            left = pace.left(queue, running.values(), time.perf_counter())
            ctx.log(said + (f": about {duration(left)} left at this pace" if left else ""))
    return queue.results()


#: a step that ran this many seconds says how long the run has left (every variant does as it finishes)
PACE_STEP = 60.0


class StepQueue:
    """The steps of the variants still to run, and of those that are
    ready (every step they need has finished) the one to run next: that of
    the variant with the most steps not yet started, the earlier variant on
    a tie; a variant's last step is ``collect``, given its runs in the
    plan's order once nothing else of it runs.  A variant with a failed
    step starts nothing more."""

    def __init__(self, ctx: StageContext | None, specs: list[VariantSpec],
                 plans: dict[str, list[S.Step]] | None = None):
        self.specs = specs
        self.plans = plans if plans is not None else {s.name: S.plan(ctx, s) for s in specs}
        self.todo = {s.name: list(self.plans[s.name]) + [_COLLECT_STEP] for s in specs}
        self.steps = sum(len(p) for p in self.plans.values())
        self.runs: dict[str, dict[str, Any]] = {s.name: {} for s in specs}
        self.busy = {s.name: 0 for s in specs}
        self.started: set[str] = set()
        self.errors: dict[str, dict[str, BaseException]] = {}
        self.done: dict[str, dict[str, Any]] = {}

    @property
    def steps_done(self) -> int:
        return sum(len(r) for r in self.runs.values())

    def take(self) -> tuple[VariantSpec, S.Step, dict[str, Any]] | None:
        """The next step to run with the runs it needs by key (every run of
        the variant for ``collect``), marked running; None if none is ready."""
        best = None
        for i, spec in enumerate(self.specs):
            todo, runs = self.todo[spec.name], self.runs[spec.name]
            if spec.name in self.errors or not todo or (best is not None and best[0] <= -len(todo)):
                continue
            for step in todo:
                if (step.key == COLLECT and len(todo) == 1 and not self.busy[spec.name]) or \
                        (step.key != COLLECT and all(k in runs for k in step.needs)):
                    best = (-len(todo), i, spec, step)
                    break
        if best is None:
            return None
        _, _, spec, step = best
        self.todo[spec.name].remove(step)
        self.busy[spec.name] += 1
        runs = self.runs[spec.name]
        keys = [s.key for s in self.plans[spec.name]] if step.key == COLLECT else step.needs
        return spec, step, {k: runs[k] for k in keys}

    def starting(self, spec: VariantSpec) -> bool:
        """Whether this is the variant's first step taken (once per variant)."""
        first = spec.name not in self.started
        self.started.add(spec.name)
        return first

    def finished(self, spec: VariantSpec, step: S.Step, run: Any) -> None:
        self.busy[spec.name] -= 1
        self.runs[spec.name][step.key] = run

    def failed(self, spec: VariantSpec, step: S.Step, error: BaseException) -> None:
        self.busy[spec.name] -= 1
        self.errors.setdefault(spec.name, {})[step.key] = error

    def collected(self, spec: VariantSpec, result: dict[str, Any]) -> None:
        self.busy[spec.name] -= 1
        self.done[spec.name] = result

    def results(self) -> list[dict[str, Any]]:
        """The variants' results in their order; once every variant has
        finished or failed, the first failure in that order raised instead
        (of a variant's failed steps, the first in its plan, as one process
        running the plan in order would have met it)."""
        for spec in self.specs:
            if spec.name in self.errors:
                errors = self.errors[spec.name]
                raise next(errors[s.key] for s in self.plans[spec.name] + [_COLLECT_STEP] if s.key in errors)
        return [self.done[s.name] for s in self.specs]


class StepPace:
    """The time a pool's run has left: every step not yet finished at the
    mean recorded seconds of the finished steps of its stage (a running one
    less the time it has run), over the ``jobs`` processes, but never less
    than the longest chain of steps one variant still has to run one after
    the other; None until every stage still to run has a finished step to
    go by.  Steps a resumed run will find done count in full."""

    def __init__(self, jobs: int):
        self.jobs = max(1, jobs)
        self.seconds: dict[str, list[float]] = {}

    def add(self, step: S.Step, run: StageRun) -> None:
        self.seconds.setdefault(step.stage, []).append(run.seconds)

    def left(self, queue: StepQueue, running: Any, now: float) -> float | None:
        pace = {k: sum(v) / len(v) for k, v in self.seconds.items()}
        ran = {(spec.name, st.key): now - t0 for spec, st, t0 in running}
        total, chain = 0.0, 0.0
        for spec in queue.specs:
            if spec.name in queue.errors:
                continue
            ends: dict[str, float] = {}  # when each step not yet finished would end, from now
            for st in queue.plans[spec.name]:
                if st.key in queue.runs[spec.name]:
                    continue
                if st.stage not in pace:
                    return None
                own = max(pace[st.stage] - ran.get((spec.name, st.key), 0.0), 0.0)
                total += own
                ends[st.key] = own + max((ends.get(k, 0.0) for k in st.needs), default=0.0)
            chain = max([chain, *ends.values()])
        return max(total / self.jobs, chain)


def _step_task(ctx: StageContext, level: int, spec: VariantSpec, step: S.Step, *deps: StageRun) -> StageRun:
    """One step of one variant (a task of a local pool or of Dask)."""
    pycolmap.logging.minloglevel = level
    ctx.ws.variant(spec.name).root.mkdir(parents=True, exist_ok=True)
    return S.run_step(ctx, spec, step, *deps)


def _collect_task(ctx: StageContext, spec: VariantSpec, keys: list[str], *runs: StageRun) -> dict[str, Any]:
    """A variant's results from its stage runs (a Dask task)."""
    t = time.perf_counter()
    out = variant_results(ctx, spec, dict(zip(keys, runs)), 0.0)
    out["run_seconds"] = sum(r.ran for r in runs) + time.perf_counter() - t
    return out


def timing(results: list[dict[str, Any]], total: float, variants: float, jobs: int) -> dict[str, Any]:
    """Where an experiment's time went: wall time, the work of the variants
    (COLMAP, georeferencing, dense, enhancement) and everything else."""
    colmap = sum(r["run_colmap_seconds"] for r in results)
    enhance = sum(r["enhance_seconds"] for r in results if r["run_colmap_seconds"] > 0)
    busy = sum(r["run_seconds"] for r in results) + (total - variants)
    geo = sum(r.get("geo_run_seconds", 0.0) for r in results)
    dense = sum(r.get("dense_run_seconds", 0.0) for r in results)
    own = busy - colmap - geo - dense
    return {"wall_seconds": total, "jobs": jobs, "busy_seconds": busy, "colmap_seconds": colmap,
            "georeference_seconds": geo, "dense_seconds": dense,
            "enhance_seconds": enhance, "other_seconds": max(own - enhance, 0.0),
            "overhead_fraction": own / busy if busy else 0.0,
            "other_fraction": max(own - enhance, 0.0) / busy if busy else 0.0}


# ------------------------------------------------------- one variant's results


def _repeats(ctx: StageContext, spec: VariantSpec, runs: dict[str, StageRun]) -> tuple[list[dict], dict | None]:
    """Per mapping seed, the measures of its models (read from disk, so a
    resumed run reads the same), pose errors and georeferencing; and the
    dense result of the first seed."""
    v = ctx.ws.variant(spec.name)
    names = ctx.names_of(spec)
    repeats, dense = [], None
    for seed in ctx.seeds():
        m = runs[f"map-{seed}"]
        models = R.load_models(v.sparse(seed))
        stats = R.model_stats(models, names)
        stats["seed"] = seed
        stats["map_seconds"] = m.seconds
        if ctx.reference is not None and models:
            stats["pose"] = R.pose_errors(models[0], ctx.reference)
        if f"dense-{seed}" in runs:
            d = runs[f"dense-{seed}"]
            dense = {**d.record["result"], "fingerprint": d.record["fingerprint"], "run_seconds": d.ran}
        if f"geo-{seed}" in runs:
            geo = runs[f"geo-{seed}"].record
            stats["georeference"] = geo["georeference"]
            if "accuracy" in geo:
                stats["accuracy"] = geo["accuracy"]
        repeats.append(stats)
    return repeats, dense


def variant_results(ctx: StageContext, spec: VariantSpec, runs: dict[str, StageRun], wall: float) -> dict[str, Any]:
    """The variant's results from its stage records and the models on disk
    (measured from disk, so a resumed run reads the same)."""
    v = ctx.ws.variant(spec.name)
    feats = R.feature_stats(v.database)
    repeats, dense = _repeats(ctx, spec, runs)
    maps = [runs[f"map-{s}"] for s in ctx.seeds()]
    colmap_s = runs["extract"].seconds + runs["match"].seconds + sum(m.seconds for m in maps)
    out = {
        "name": spec.name, "kind": spec.kind, "pipeline": spec.pipeline, "peak_threshold": spec.peak_threshold,
        "detector": spec.detector,
        "images": feats.images, "keypoints": feats.keypoints, "matches": feats.matches,
        "verified_pairs": feats.verified_pairs, "matcher": runs["match"].record.get("matcher"),
        "mapper": maps[0].record.get("mapper", "incremental"),
    }
    out.update(aggregate(repeats))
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
    for run in runs.values():  # what a stage measured for the row (a stage of the table may add measures so)
        measures = run.record.get("measures")
        if isinstance(measures, dict):
            out.update(measures)
    out["paths"] = {"images": str(ctx.image_dir(spec)), "database": str(v.database),
                    "models": [str(v.sparse(r["seed"])) for r in repeats],
                    "ply": [str(v.ply(r["seed"])) for r in repeats if v.ply(r["seed"]).exists()]}
    if dense is not None and "paths" in dense:
        out["paths"]["dense_cloud"] = dense["paths"]["cloud"]
        out["paths"]["mesh"] = dense["paths"].get("mesh")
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


def _aggregate_accuracy(repeats: list[dict[str, Any]], out: dict[str, Any], spread: dict[str, float]) -> None:
    accs = [r["accuracy"] for r in repeats if r.get("accuracy") and "error" not in r["accuracy"]]
    if accs:
        out["accuracy"] = dict(accs[0])
        for k in ("rmse_xy", "rmse_z", "control_rmse_xy", "control_rmse_z"):
            vals = [a[k] for a in accs if isinstance(a[k], float) and math.isfinite(a[k])]
            out["accuracy"][k] = float(np.mean(vals)) if vals else math.nan
            spread[k] = float(np.std(vals)) if vals else math.nan
        out["accuracy"].pop("warning", None)  # said again of the means the table shows, not of one repeat
        prior = accs[0].get("bundle")  # bundle mode: the priors every repeat had (fixed: estimated ones fit)
        if prior and not (accs[0].get("control_std") or {}).get("estimated"):
            warning = control_disagrees(out["accuracy"]["control_rmse_xy"], out["accuracy"]["control_rmse_z"],
                                        prior["std_xy"], prior["std_z"])
            if warning:
                out["accuracy"]["warning"] = warning
    elif repeats and repeats[0].get("accuracy"):
        out["accuracy"] = repeats[0]["accuracy"]


def aggregate(repeats: list[dict[str, Any]]) -> dict[str, Any]:
    """The measures of a variant over its mapping seeds: means, and their
    standard deviations in ``spread``."""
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
    _aggregate_accuracy(repeats, out, spread)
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


def densify(workspace: Path, dense: Any, mapper: str | None = None, one_variant_at_a_time: bool = False,
            command: str = "") -> dict[str, Any]:
    """``tiepoint dense WORKSPACE``: the experiment a workspace holds again,
    with the dense stage (``dense``, DenseOptions), its sparse stages reused
    (with ``mapper``, mapped again with it first); with
    ``one_variant_at_a_time`` the dense stage's processes work on one
    variant's images at once."""
    changes = {"dense": dense, **({"jobs": 1} if one_variant_at_a_time else {})}
    exp, before = Experiment.reopen(workspace, **changes)
    if mapper:  # another mapper: the sparse models are made again with it, then densified
        exp.opts = replace(exp.opts, sfm=replace(exp.opts.sfm, mapper=mapper))
    return exp.run(command=before + " ; " + command)
