"""DSM and orthophoto cost on a georeferenced model, at two sizes, to show
that it grows linearly with points and output pixels.

    python benchmarks/bench_geo.py WORKSPACE/variants/original/geo/model IMAGES [--crs-from gcp_list.txt]

Prints, for the full cloud and for half of it, and for orthophotos limited
to two sizes, the seconds and the peak resident memory of a child process
doing just that work.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile

CHILD = r"""
import json, sys, time, resource
import tiepoint
import numpy as np, pycolmap
from pathlib import Path
from tiepoint.geo import raster
model, images, frac, side, out = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
rec = pycolmap.Reconstruction(model)
xyz = np.array([p.xyz for p in rec.points3D.values()])
xyz = xyz[np.random.default_rng(0).random(len(xyz)) < frac]
t = time.perf_counter()
dsm, grid = raster.dsm_from_points(xyz)
t_dsm = time.perf_counter() - t
gsd = raster.ground_sampling_distance(rec, float(np.median(xyz[:, 2])))
t = time.perf_counter()
ortho, og = raster.orthophoto(rec, Path(images), dsm, grid, gsd, max_side=side)
t_ortho = time.perf_counter() - t
print(json.dumps({"points": len(xyz), "dsm_cells": int(dsm.size), "dsm_seconds": t_dsm,
                  "ortho_pixels": int(ortho.shape[0] * ortho.shape[1]), "ortho_seconds": t_ortho,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("images")
    args = ap.parse_args()
    print("| points | DSM cells | DSM s | orthophoto pixels | orthophoto s | s per Mpx | peak RSS MB |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for frac, side in ((0.5, 2000), (1.0, 2000), (1.0, 4000)):
        with tempfile.TemporaryDirectory() as tmp:
            r = subprocess.run([sys.executable, "-c", CHILD, args.model, args.images, str(frac), str(side), tmp],
                               capture_output=True, text=True, check=True)
        d = json.loads(r.stdout.strip().splitlines()[-1])
        print(f"| {d['points']} | {d['dsm_cells']} | {d['dsm_seconds']:.3f} | {d['ortho_pixels']:,} | "
              f"{d['ortho_seconds']:.1f} | {d['ortho_seconds'] / d['ortho_pixels'] * 1e6:.2f} | {d['peak_rss_mb']:.0f} |")


if __name__ == "__main__":
    main()
