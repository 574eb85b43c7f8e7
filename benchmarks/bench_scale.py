"""How the cost of a compare grows with the survey: rendered surveys of 50 to
800 images (GPS in EXIF, true cameras), three variants (the original, CLAHE
and the threshold control), with the global mapper and the incremental one.

    python benchmarks/bench_scale.py WORKDIR [--images 50,100,200,400,800] [--mappers global,incremental] [--jobs 2]

Per survey and mapper: wall seconds of the whole compare and of each stage
(summed over the variants), peak memory of a worker, and per variant the
registered images, 3D points and the camera position error against the
true cameras (median, metres; GSD 0.108 m).  Each mapper has a workspace
of its own, so each wall time is a whole compare.  Then the growth: the
exponent of a power law fitted to wall time against images from 100 up.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import time
from pathlib import Path

import numpy as np

from tiepoint.experiment.compare import Experiment
from tiepoint.experiment.options import ExperimentOptions  # tiepoint first: zlib before pycolmap
from tiepoint.cli import add_camera_model
from tiepoint.survey.render import SurveySpec, make_survey, open_survey, survey_problem
from tiepoint.sfm.reconstruct import SfmOptions

import pycolmap  # noqa: E402


def stage_seconds(ws: Path) -> dict[str, float]:
    out: dict[str, float] = {}
    for f in ws.glob("variants/*/stages.json"):
        for name, rec in json.loads(f.read_text()).items():
            key = name.split("-")[0]
            out[key] = out.get(key, 0.0) + float(rec.get("seconds", 0.0))
    return out


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("workdir")
    ap.add_argument("--images", default="50,100,200,400,800")
    ap.add_argument("--mappers", default="global,incremental")
    ap.add_argument("--jobs", type=int, default=2)
    add_camera_model(ap)
    a = ap.parse_args(argv)
    pycolmap.logging.minloglevel = 2
    work = Path(a.workdir)
    rows = []
    for n in (int(x) for x in a.images.split(",")):
        spec = SurveySpec.for_images(n, crs="EPSG:32632", origin=(500000.0, 5300000.0, 600.0), gps_noise_m=2.0)
        where = work / f"survey-{n}"
        t = time.perf_counter()
        survey = open_survey(where) if survey_problem(where, spec) is None else make_survey(where, spec, jobs=a.jobs)
        render = time.perf_counter() - t
        for mapper in a.mappers.split(","):
            ws = work / f"ws-{n}-{mapper}"
            opts = ExperimentOptions(methods=["clahe"], thresholds=[0.002], reference_model=survey.truth,
                                     quality=False, georeference=False, jobs=a.jobs,
                                     sfm=SfmOptions(mapper=mapper, camera_model=a.camera_model))
            t = time.perf_counter()
            doc = Experiment(survey.dark, ws, opts, log=lambda m: None).run(command=f"bench_scale {n} {mapper}")
            wall = time.perf_counter() - t
            stages = stage_seconds(ws)
            peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
            vs = {v["name"]: v for v in doc["variants"]}
            row = {"images": len(survey.centres), "mapper": mapper, "wall_seconds": wall, "render_seconds": render,
                   "stage_seconds": stages, "peak_worker_mb": peak, "matcher": doc["variants"][0]["matcher"],
                   "variants": {k: {"registered": v["registered"], "points3D": v["points3D"], "models": v["models"],
                                    "position_median_m": (v.get("pose") or {}).get("position_median")}
                                for k, v in vs.items()}}
            rows.append(row)
            (work / "scale.json").write_text(json.dumps(rows, indent=1))
            cells = " | ".join(f"{v['registered']}/{row['images']} · {v['points3D']:,} · "
                               + (f"{100 * v['position_median_m']:.1f} cm" if v["position_median_m"] is not None
                                  else "n/a") for v in row["variants"].values())
            print(f"| {row['images']} | {mapper} | {wall:.0f} | {stages.get('enhance', 0):.0f} | "
                  f"{stages.get('extract', 0):.0f} | {stages.get('match', 0):.0f} | {stages.get('map', 0):.0f} | "
                  f"{peak:.0f} | {cells} |", flush=True)
    for mapper in a.mappers.split(","):
        pts = [(r["images"], r["wall_seconds"]) for r in rows if r["mapper"] == mapper and r["images"] >= 100]
        if len(pts) >= 2:
            x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
            slope = float(np.polyfit(x, y, 1)[0])
            print(f"{mapper}: wall time grows as N^{slope:.2f} from {pts[0][0]} to {pts[-1][0]} images")


if __name__ == "__main__":
    main(sys.argv[1:])
