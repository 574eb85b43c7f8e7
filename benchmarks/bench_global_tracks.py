"""The global mapper's track limit (``--global-tracks``), in one call: the
same database mapped with each limit, its time, its model and, against a
model of the true cameras, its camera errors (docs/scale.md).

    python benchmarks/bench_global_tracks.py DATABASE IMAGES [--tracks 1000,0,300] [--truth MODEL] [--seed 0]

DATABASE is a variant's ``database.db`` of a finished ``compare`` (say the
original of ``bench_survey_scale.py``'s 165-image run); it is copied, never
changed.  Each limit maps with the global mapper, one thread, the seed given
(0: every track, as until 23 December).  Prints one Markdown row per limit
with the ratio of its seconds to the first limit's, then all rows as one line
of JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from tiepoint.sfm import reconstruct as R  # tiepoint first: it loads zlib before pycolmap

import pycolmap  # noqa: E402


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("database", type=Path)
    ap.add_argument("images", type=Path)
    ap.add_argument("--tracks", default="1000,0", help="comma-separated limits, 0: every track")
    ap.add_argument("--truth", type=Path, default=None, help="a COLMAP model of the true cameras")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if not a.database.is_file():
        sys.exit(f"{a.database}: no such database")
    try:
        limits = [int(t) for t in a.tracks.split(",") if t.strip()]
    except ValueError:
        limits = []
    if not limits or min(limits) < 0:
        sys.exit("--tracks: one or more whole numbers, 0 or more")
    ref = R.read_model(a.truth) if a.truth else None
    pycolmap.logging.minloglevel = 2
    rows, first = [], None
    print("| tracks per image | map (s) | ratio | registered | 3D points | reprojection (px) | camera error median / max |")
    print("|---:|---:|---:|---:|---:|---:|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for limit in limits:
            t = time.perf_counter()
            models = R.mapping(a.database, a.images, Path(tmp) / f"t{limit}", R.SfmOptions(global_tracks=limit),
                               a.seed, "global")
            wall = time.perf_counter() - t
            first = first or wall
            m = models[0] if models else None
            pose = R.pose_errors(m, ref) if m is not None and ref is not None else None
            row = {"tracks": limit, "seconds": wall, "registered": m.num_reg_images() if m else 0,
                   "points3D": m.num_points3D() if m else 0, "models": len(models),
                   "reprojection": m.compute_mean_reprojection_error() if m else None, "pose": pose}
            rows.append(row)
            said = f"{pose['position_median']:.3f} / {pose['position_max']:.3f} m" if pose else "-"
            print(f"| {limit or 'every'} | {wall:.0f} | {wall / first:.2f} | {row['registered']} | "
                  f"{row['points3D']:,} | {row['reprojection'] or 0:.3f} | {said} |", flush=True)
    print(json.dumps(rows))


if __name__ == "__main__":
    main(sys.argv[1:])
