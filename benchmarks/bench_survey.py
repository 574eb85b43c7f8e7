"""What rendering the built-in survey costs as it grows: seconds and peak
memory for about 50, 200 and 800 images (``tiepoint demo --images N``'s
flight, GPS in the EXIF).

    python benchmarks/bench_survey.py [--images 50 200 800] [--terrain auto] [--jobs 1] [--out DIR]

Each size renders in a child process of its own, so the peak resident
memory (``ru_maxrss``) is that survey's alone: the process's own and,
with ``--jobs`` above 1, the largest of its rendering workers'.  The
survey folders are kept under ``--out`` (a temporary folder by default,
removed after).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

CHILD = r"""
import json, resource, sys, time
from tiepoint.survey.render import SurveySpec, make_survey, terrain_kind
n, terrain, jobs, out = int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), sys.argv[4]
spec = SurveySpec.for_images(n, terrain=terrain, crs="EPSG:32632", gps_noise_m=2.0)
t = time.perf_counter()
survey = make_survey(out, spec, jobs=jobs)
dt = time.perf_counter() - t
print(json.dumps({"asked": n, "jobs": jobs, "images": len(survey.centres), "grid": [spec.cols, spec.rows],
                  "terrain": terrain_kind(spec), "seconds": dt, "seconds_per_image": dt / len(survey.centres),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "worker_peak_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, nargs="+", default=[50, 200, 800])
    ap.add_argument("--terrain", default="auto", choices=("auto", "raster", "procedural"))
    ap.add_argument("--jobs", type=int, default=1, help="rendering processes (0: one per core)")
    ap.add_argument("--out", help="keep the surveys here")
    args = ap.parse_args()
    jobs = args.jobs or os.cpu_count()
    with tempfile.TemporaryDirectory() as tmp:
        base = args.out or tmp
        print(f"{'asked':>6} {'images':>6} {'grid':>7} {'terrain':>10} {'jobs':>4} {'seconds':>8} {'s/image':>8} "
              f"{'peak MB':>8} {'worker MB':>9}")
        for n in args.images:
            r = subprocess.run([sys.executable, "-c", CHILD, str(n), args.terrain, str(jobs),
                                f"{base}/survey-{n}"],
                               capture_output=True, text=True, check=True)
            m = json.loads(r.stdout.strip().splitlines()[-1])
            print(f"{m['asked']:>6} {m['images']:>6} {'%dx%d' % tuple(m['grid']):>7} {m['terrain']:>10} {jobs:>4} "
                  f"{m['seconds']:>8.1f} {m['seconds_per_image']:>8.2f} {m['peak_rss_mb']:>8.0f} "
                  f"{m['worker_peak_mb'] if jobs > 1 else 0:>9.0f}", flush=True)


if __name__ == "__main__":
    main()
