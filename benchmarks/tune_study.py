"""What a sample can tell about a full run: every candidate of a fixed
universe reconstructed on ``tune``'s sample (each seed's, with every
measure the score could use) and in full (three mapping seeds), for
choosing the score on some sets and checking it on others
(docs/tune.md, "A score that sees noise").

    python benchmarks/tune_study.py IMAGES WORKDIR [--max-image-size 3200] [--seeds 0,1,2]
        [--sample-image-size 0] [--window 1] [--universe default|small] [--jobs 2] [--no-full]

Writes WORKDIR/study.json: per candidate its full run (registered images,
3D points over the seeds with their spread, and the tracks of its verified
matches) and, per seed, its sample measures (keypoints, verified inliers,
tracks of the verified matches, and from the sample's models the
registration counted per patch and its 3D points).  The sample is taken
at the full run's own size unless ``--sample-image-size`` says otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from tiepoint.experiment.compare import Experiment  # tiepoint first: it loads zlib before pycolmap
from tiepoint.experiment import stages as S
from tiepoint.experiment.context import StageContext
from tiepoint.experiment.options import ExperimentOptions, VariantSpec
from tiepoint.experiment.tune import Candidate, TuneOptions, draw_sample, sample_measures
from tiepoint.experiment.workspace import Workspace
from tiepoint.io.files import write_json
from tiepoint.methods import resolve
from tiepoint.runtime import process_pool
from tiepoint.sfm import reconstruct as R
from tiepoint.sfm.reconstruct import SfmOptions

import pycolmap  # noqa: E402

BASE = R.COLMAP_PEAK_THRESHOLD
METHODS = {"he": "he", "clahe": "clahe", "amce": "amce", "proposed": "proposed"}
NEIGHBOURS = {"clahe-clip2": "clahe clip=2 tiles=8", "clahe-tiles16": "clahe clip=4 tiles=16",
              "proposed-nobilateral": "sigmoid, clahe clip_matlab=0.01 tiles=8, autocontrast",
              "amce-clahe-first": "clahe clip=4 tiles=8, sigmoid, autocontrast"}


def universe(kind: str) -> list[Candidate]:
    """The candidates studied: the original, the sweep, each method alone and
    with the 0.001 threshold, the methods' neighbours, and DSP-SIFT with the
    best of them."""
    out = [Candidate("original", "", BASE)] + [Candidate(f"sift-{t:g}", "", t) for t in (0.004, 0.002, 0.001)]
    for name, m in METHODS.items():
        out += [Candidate(name, str(resolve(m)), BASE), Candidate(f"{name}+sift-0.001", str(resolve(m)), 0.001)]
    out += [Candidate(n, str(resolve(p)), BASE) for n, p in NEIGHBOURS.items()]
    dsp = (("dsp", True),)
    out += [Candidate("sift-0.001+dsp", "", 0.001, dsp), Candidate("sift-0.002+dsp", "", 0.002, dsp)]
    for name, m in METHODS.items():
        out += [Candidate(f"{name}+dsp", str(resolve(m)), BASE, dsp),
                Candidate(f"{name}+sift-0.001+dsp", str(resolve(m)), 0.001, dsp)]
    if kind == "small":
        keep = {"original", "sift-0.001", "he", "proposed", "he+sift-0.001", "proposed+sift-0.001",
                "sift-0.001+dsp", "he+dsp", "proposed+dsp", "proposed+sift-0.001+dsp"}
        out = [c for c in out if c.name in keep]
    return out


def _sample_task(job: tuple) -> dict:
    ctx, c, seed, sample, stages = job
    spec = VariantSpec(c.name, c.kind, ctx.images, c.pipeline, c.peak_threshold, dict(c.detector))
    t = time.perf_counter()
    runs = S.run_steps(ctx, spec, S.plan(ctx, spec, only=stages))
    return {"name": c.name, **sample_measures(ctx.ws, c.name, seed, sample), "stage_seconds":
            {k: r.seconds for k, r in runs.items()}, "wall": time.perf_counter() - t}


def study_sample(images: Path, work: Path, cands: list[Candidate], seed: int, a) -> dict:
    """Every candidate on the sample ``tune`` draws with ``seed``."""
    ws = Workspace(work / f"tune-seed{seed}")
    ws.root.mkdir(parents=True, exist_ok=True)
    sfm = SfmOptions(max_image_size=a.max_image_size, seed=seed, camera_model=a.camera_model)
    opts = TuneOptions(sample=a.sample, patch=a.patch, image_size=a.sample_image_size, sfm=sfm)
    probe = StageContext.open(images, ws.tune, ExperimentOptions(methods=[], thresholds=[], sfm=sfm), lambda m: None)
    drawn = draw_sample(probe, ws, opts, lambda m: None)
    px = a.sample_image_size or min(a.max_image_size, drawn.side or a.max_image_size)
    eo = ExperimentOptions(names=drawn.sample.images, pairs=drawn.pairs_file, patches=drawn.sample.patches,
                           quality=False, georeference=False,
                           jobs=1, sfm=replace(sfm, max_image_size=px, window=a.window), methods=[], thresholds=[])
    ctx = StageContext.open(images, ws.tune, eo, lambda m: None, inside=ws.root)
    t = time.perf_counter()
    with process_pool(a.jobs, colmap_log=2) as pool:
        stages = ("enhance", "extract", "match") + (() if a.no_map else ("map",))
        rows = list(pool.map(_sample_task, [(ctx, c, seed, drawn.sample, stages) for c in cands]))
    return {"sample": {**drawn.sample.todict(), "image_size": px, "window": a.window}, "wall": time.perf_counter() - t,
            "rows": {r["name"]: r for r in rows}}


def study_full(images: Path, work: Path, cands: list[Candidate], a) -> dict:
    """Every candidate in full, with three mapping seeds."""
    t = time.perf_counter()
    doc = Experiment(images, work / "full", ExperimentOptions(
        candidates=[c.todict() for c in cands], methods=[], thresholds=[], quality=False, georeference=False,
        jobs=a.jobs, repeats=a.full_repeats,
        sfm=SfmOptions(max_image_size=a.max_image_size, seed=0, camera_model=a.camera_model))).run("tune_study")
    out = {}
    for v in doc["variants"]:
        out[v["name"]] = {"registered": v["registered"], "points3D": v["points3D"], "models": v["models"],
                          "spread": v["spread"], "repeats": [[r["registered"], r["points3D"]] for r in v["repeats"]],
                          "keypoints": v["keypoints"], "seconds": v["seconds"],
                          **R.match_stats(Path(v["paths"]["database"]))}
    return {"variants": out, "wall": time.perf_counter() - t}


def main(argv: list[str]) -> None:
    from tiepoint.cli import add_camera_model

    ap = argparse.ArgumentParser()
    ap.add_argument("images")
    ap.add_argument("workdir")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--max-image-size", type=int, default=3200)
    ap.add_argument("--sample", type=int, default=0)
    ap.add_argument("--patch", type=int, default=8)
    ap.add_argument("--sample-image-size", type=int, default=0, help="0: the full run's own size")
    ap.add_argument("--window", type=float, default=1.0, help="the sample's features in this centred share of "
                    "each image's width and height (tune's default 0.5)")
    ap.add_argument("--universe", choices=("default", "small"), default="default")
    ap.add_argument("--full-repeats", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--no-full", action="store_true")
    ap.add_argument("--no-map", action="store_true", help="no mapping of the samples (tune maps none)")
    add_camera_model(ap)
    a = ap.parse_args(argv)
    pycolmap.logging.minloglevel = 2
    images, work = Path(a.images), Path(a.workdir)
    cands = universe(a.universe)
    out_path = work / "study.json"
    out = json.loads(out_path.read_text()) if out_path.is_file() else {}
    out.update({"images": str(images), "universe": [c.todict() for c in cands], "options": vars(a)})
    for s in (int(x) for x in a.seeds.split(",")):
        out.setdefault("samples", {})[str(s)] = study_sample(images, work, cands, s, a)
        write_json(out_path, out)
        print(f"seed {s}: sample done in {out['samples'][str(s)]['wall']:.0f} s", file=sys.stderr, flush=True)
    if not a.no_full:
        out["full"] = study_full(images, work, cands, a)
        write_json(out_path, out)
        print(f"full runs done in {out['full']['wall']:.0f} s", file=sys.stderr, flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
