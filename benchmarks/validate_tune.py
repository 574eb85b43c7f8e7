"""Does ``tiepoint tune`` pick what a full compare of every candidate would?

For one image set: ``tune`` with each seed, then the full experiment of
every candidate any seed's tune scored (the same options, one mapping
seed), and the comparison: Spearman's rank correlation of the two
rankings, the pick's registered images and 3D points against the best full
variant's (the regret), whether the seeds agree on the pick, and the
tune's cost against the full run's: the summed stage seconds of the
candidates that seed scored (what each stage recorded, so it holds when a
work folder is reused), and, where this call computed the full run whole,
its wall time and CPU time (this process and its workers).

    python benchmarks/validate_tune.py IMAGES WORKDIR [--seeds 0,1,2] [--max-image-size 1600] [--jobs 2]

Writes WORKDIR/validation.json and prints one Markdown row.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

from tiepoint.experiment.compare import Experiment
from tiepoint.experiment.options import ExperimentOptions  # tiepoint first: it loads zlib before pycolmap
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
    the neighbours where the sample is chosen by appearance, every
    candidate's features on the sample, and the mappings it ran."""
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
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--label", default="")
    add_camera_model(ap)
    a = ap.parse_args(argv)
    pycolmap.logging.minloglevel = 2
    work = Path(a.workdir)
    seeds = [int(s) for s in a.seeds.split(",")]
    tunes, tune_cpu = {}, {}
    for s in seeds:
        opts = TuneOptions(candidates=a.candidates, sample=a.sample, patch=a.patch, image_size=a.sample_image_size,
                           jobs=a.jobs,
                           sfm=SfmOptions(max_image_size=a.max_image_size, seed=s, camera_model=a.camera_model))
        c = cpu()
        tunes[s] = tune(a.images, work / f"tune-seed{s}", opts, log=lambda m: None)
        tune_cpu[s] = cpu() - c
    cands: dict[str, dict] = {}
    for doc in tunes.values():  # every candidate any seed scored, the original first
        for r in doc["ranking"]:
            cands.setdefault(r["name"], {k: r[k] for k in ("name", "pipeline", "peak_threshold")})
    cands = sorted(cands.values(), key=lambda c: c["name"] != "original")
    t, c = time.perf_counter(), cpu()
    full = Experiment(a.images, work / "full", ExperimentOptions(
        candidates=cands, methods=[], thresholds=[], quality=False, georeference=False, jobs=a.jobs,
        sfm=SfmOptions(max_image_size=a.max_image_size, seed=seeds[0], camera_model=a.camera_model))
    ).run(command="validate_tune")
    full_seconds, full_cpu = time.perf_counter() - t, cpu() - c
    whole = sum(v["run_seconds"] for v in full["variants"]) >= 0.9 * sum(v["seconds"] for v in full["variants"])
    if not whole:  # some variants were computed by an earlier call: this call's times say nothing
        full_seconds = full_cpu = None
    fv = {v["name"]: v for v in full["variants"]}
    full_order = [v["name"] for v in sorted(full["variants"], key=rank_key, reverse=True)]
    best = fv[full_order[0]]
    rows = {}
    for s, doc in tunes.items():
        pick = fv[doc["choice"]["name"]]
        scored = [r["name"] for r in doc["ranking"]]
        rows[s] = {"pick": pick["name"], "spearman": spearman(scored, full_order),
                   "tune_work_seconds": tune_work(doc), "mapped": sum(bool(r["mapped"]) for r in doc["ranking"]),
                   "full_work_seconds": sum(fv[n]["seconds"] for n in scored),
                   "pick_registered": pick["registered"], "best_registered": best["registered"],
                   "pick_points": pick["points3D"], "best_points": best["points3D"],
                   "points_ratio": pick["points3D"] / max(best["points3D"], 1),
                   "tune_seconds": doc["seconds"], "tune_cpu_seconds": tune_cpu[s],
                   "full_seconds": full_seconds, "full_cpu_seconds": full_cpu,
                   "sample": len(doc["sample"]["images"]), "sample_image_size": doc["sample"].get("image_size")}
    out = {"images": a.images, "full_order": full_order, "full_seconds": full_seconds, "full_cpu_seconds": full_cpu,
           "full_whole": whole,
           "seeds": rows,
           "full": {n: {"registered": v["registered"], "points3D": v["points3D"], "models": v["models"]}
                    for n, v in fv.items()},
           "tune_rankings": {s: [[r["name"], r["registered"], r["points3D"]] for r in d["ranking"]]
                             for s, d in tunes.items()},
           "same_pick": len({r["pick"] for r in rows.values()}) == 1}
    write_json(work / "validation.json", out)
    r0 = rows[seeds[0]]
    span = lambda xs: f"{min(xs):.2f}-{max(xs):.2f}"
    work_ratios = [r["tune_work_seconds"] / max(r["full_work_seconds"], 1e-9) for r in rows.values()]
    wall = cpu_cell = "n/a (the full run was partly computed before)"
    if full_seconds is not None:
        wall = f"{span([r['tune_seconds'] / full_seconds for r in rows.values()])} ({full_seconds:.0f} s)"
        cpu_cell = f"{span([r['tune_cpu_seconds'] / max(full_cpu, 1e-9) for r in rows.values()])} ({full_cpu:.0f} s)"
    print(f"| {a.label or Path(a.images).name} | {fv['original']['images']} | {r0['sample']} | "
          f"{', '.join(sorted({r['pick'] for r in rows.values()}))} | {best['name']} | "
          f"{span([r['spearman'] for r in rows.values()])} | "
          f"{r0['pick_registered']}/{r0['best_registered']} | "
          f"{100 * min(r['points_ratio'] for r in rows.values()):.0f} % | "
          f"{'yes' if out['same_pick'] else 'no'} | {span(work_ratios)} | {wall} | {cpu_cell} |")


if __name__ == "__main__":
    main(sys.argv[1:])
