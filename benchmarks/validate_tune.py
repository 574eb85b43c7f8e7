"""Does ``tiepoint tune`` pick what a full compare of every candidate would,
and what does it cost against the compare a user would run instead?

For one image set, in one call: the default full compare (the original,
every registry method and the threshold sweep, one mapping seed), timed;
``tune`` with each seed, timed; then the full runs of every other
candidate any seed's tune scored (the same options and workspace, so the
default compare's variants are reused), and the comparison: Spearman's
rank correlation of the two rankings, the pick's registered images and 3D
points against the best full variant's, whether the seeds agree, and the
tune's cost: its wall time over the default compare's (the issue's goal),
and its summed stage seconds over the full runs' of the candidates it
scored (which hold where a work folder is reused).

    python benchmarks/validate_tune.py IMAGES WORKDIR [--seeds 0,1,2] [--max-image-size 3200] [--jobs 2]

Writes WORKDIR/validation.json and prints one Markdown row.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from dataclasses import replace
from pathlib import Path

from tiepoint.experiment.compare import Experiment
from tiepoint.experiment.options import DEFAULT_SWEEP, ExperimentOptions  # tiepoint first: it loads zlib before pycolmap
from tiepoint.methods import METHODS
from tiepoint.cli import add_camera_model
from tiepoint.experiment.results import rank_key
from tiepoint.experiment.tune import TuneOptions, spearman, tune
from tiepoint.sfm.reconstruct import SfmOptions
from tiepoint.io.files import write_json

import pycolmap  # noqa: E402


def cpu() -> float:
    """CPU seconds of this process and its finished children."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def tune_work(doc: dict) -> float:
    """Summed stage seconds of a tune (its ``stage_seconds``): the look and
    the neighbours where the sample is chosen by appearance, and every
    candidate's runs on the sample."""
    return sum(doc["stage_seconds"].values())


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("images")
    ap.add_argument("workdir")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--max-image-size", type=int, default=3200)
    ap.add_argument("--candidates", default="default")
    ap.add_argument("--sample", type=int, default=0)
    ap.add_argument("--patch", type=int, default=8)
    ap.add_argument("--sample-image-size", type=int, default=0)
    ap.add_argument("--window", type=float, default=0.5)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--label", default="")
    add_camera_model(ap)
    a = ap.parse_args(argv)
    pycolmap.logging.minloglevel = 2
    work = Path(a.workdir)
    seeds = [int(s) for s in a.seeds.split(",")]
    sfm = SfmOptions(max_image_size=a.max_image_size, seed=seeds[0], camera_model=a.camera_model)
    t, c = time.perf_counter(), cpu()
    default = Experiment(a.images, work / "full", ExperimentOptions(
        methods=list(METHODS), thresholds=list(DEFAULT_SWEEP), quality=False, georeference=False, jobs=a.jobs,
        sfm=sfm)).run(command="validate_tune: the default compare")
    default_seconds, default_cpu = time.perf_counter() - t, cpu() - c
    default_whole = all(v["run_seconds"] >= 0.9 * v["seconds"] for v in default["variants"])
    tunes, tune_cpu = {}, {}
    for s in seeds:
        opts = TuneOptions(candidates=a.candidates, sample=a.sample, patch=a.patch, image_size=a.sample_image_size,
                           window=a.window, jobs=a.jobs, sfm=replace(sfm, seed=s))
        c = cpu()
        tunes[s] = tune(a.images, work / f"tune-seed{s}", opts, log=lambda m: None)
        tune_cpu[s] = cpu() - c
    cands: dict[str, dict] = {}
    for doc in tunes.values():  # every candidate any seed scored, the original first
        for r in doc["ranking"]:
            cands.setdefault(r["name"], {k: r[k] for k in ("name", "pipeline", "peak_threshold", "detector")})
    cands = sorted(cands.values(), key=lambda c: c["name"] != "original")
    full = Experiment(a.images, work / "full", ExperimentOptions(
        candidates=cands, methods=[], thresholds=[], quality=False, georeference=False, jobs=a.jobs, sfm=sfm)
    ).run(command="validate_tune: every candidate scored")
    fv = {v["name"]: v for v in full["variants"]}
    full_order = [v["name"] for v in sorted(full["variants"], key=rank_key, reverse=True)]
    best = fv[full_order[0]]
    rows = {}
    for s, doc in tunes.items():
        pick = fv[doc["choice"]["name"]]
        scored = [r["name"] for r in doc["ranking"]]
        rows[s] = {"pick": pick["name"], "spearman": spearman(scored, full_order),
                   "tune_work_seconds": tune_work(doc), "full_work_seconds": sum(fv[n]["seconds"] for n in scored),
                   "pick_registered": pick["registered"], "best_registered": best["registered"],
                   "pick_points": pick["points3D"], "best_points": best["points3D"],
                   "points_ratio": pick["points3D"] / max(best["points3D"], 1),
                   "tune_seconds": doc["seconds"], "tune_cpu_seconds": tune_cpu[s],
                   "sample": len(doc["sample"]["images"]), "sample_image_size": doc["sample"].get("image_size"),
                   "candidates": len(scored)}
    out = {"images": a.images, "full_order": full_order, "default_seconds": default_seconds,
           "default_cpu_seconds": default_cpu, "default_whole": default_whole, "seeds": rows,
           "full": {n: {"registered": v["registered"], "points3D": v["points3D"], "models": v["models"],
                        "seconds": v["seconds"]} for n, v in fv.items()},
           "tune_rankings": {s: [[r["name"], r["connected"], r["tracks"], r["keypoints"]] for r in d["ranking"]]
                             for s, d in tunes.items()},
           "same_pick": len({r["pick"] for r in rows.values()}) == 1}
    write_json(work / "validation.json", out)
    r0 = rows[seeds[0]]
    span = lambda xs: f"{min(xs):.2f}-{max(xs):.2f}"
    work_ratios = [r["tune_work_seconds"] / max(r["full_work_seconds"], 1e-9) for r in rows.values()]
    wall = cpu_cell = "n/a (the default compare was partly computed before)"
    if default_whole:
        wall = f"{span([r['tune_seconds'] / default_seconds for r in rows.values()])} ({default_seconds:.0f} s)"
        cpu_cell = f"{span([r['tune_cpu_seconds'] / max(default_cpu, 1e-9) for r in rows.values()])}"
    print(f"| {a.label or Path(a.images).name} | {fv['original']['images']} | {r0['sample']} | "
          f"{', '.join(sorted({r['pick'] for r in rows.values()}))} | {best['name']} | "
          f"{span([r['spearman'] for r in rows.values()])} | "
          f"{r0['pick_registered']}/{r0['best_registered']} | "
          f"{100 * min(r['points_ratio'] for r in rows.values()):.0f} % | "
          f"{'yes' if out['same_pick'] else 'no'} | {wall} | {cpu_cell} | {span(work_ratios)} |")


if __name__ == "__main__":
    main(sys.argv[1:])
