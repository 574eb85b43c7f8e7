"""The mappers on one large rendered survey, from the same features and
matches: the original images only, extraction and spatial matching once
(the first run), then the map stage with each mapper on that database
(later runs reuse the first's extraction and matching), one after the
other under the same load.

    python benchmarks/bench_one_database.py 400 WORKDIR [--mappers incremental,global]

Prints one JSON line per mapper: wall seconds of the run, seconds of each
stage, registered images, 3D points, models, and the median camera
position error against the true cameras (metres).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from tiepoint.experiment.compare import Experiment
from tiepoint.experiment.options import ExperimentOptions  # tiepoint first: zlib before pycolmap
from tiepoint.cli import add_camera_model
from tiepoint.survey.render import SurveySpec, make_survey, open_survey, survey_problem
from tiepoint.sfm.reconstruct import SfmOptions

import pycolmap  # noqa: E402


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("images", type=int)
    ap.add_argument("workdir")
    ap.add_argument("--mappers", default="incremental,global")
    add_camera_model(ap)
    a = ap.parse_args(argv)
    pycolmap.logging.minloglevel = 2
    work = Path(a.workdir)
    spec = SurveySpec.for_images(a.images, crs="EPSG:32632", origin=(500000.0, 5300000.0, 600.0), gps_noise_m=2.0)
    where = work / f"survey-{a.images}"
    t = time.perf_counter()
    survey = open_survey(where) if survey_problem(where, spec) is None else make_survey(where, spec, jobs=2)
    print(f"render {time.perf_counter() - t:.0f} s, {len(survey.centres)} images", flush=True)
    ws = work / f"ws-{a.images}-one"
    for mapper in a.mappers.split(","):
        opts = ExperimentOptions(methods=[], thresholds=[], reference_model=survey.truth, quality=False,
                                 georeference=False, jobs=1, sfm=SfmOptions(mapper=mapper, camera_model=a.camera_model))
        t = time.perf_counter()
        doc = Experiment(survey.dark, ws, opts, log=lambda m: None).run(command=f"bench_one_database {mapper}")
        wall = time.perf_counter() - t
        stages = json.loads((ws / "variants" / "original" / "stages.json").read_text())
        v = doc["variants"][0]
        print(json.dumps({"mapper": mapper, "wall": round(wall),
                          "stages": {k: round(r.get("seconds", 0)) for k, r in stages.items()},
                          "registered": v["registered"], "points3D": v["points3D"], "models": v["models"],
                          "position_median_m": (v.get("pose") or {}).get("position_median")}), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
