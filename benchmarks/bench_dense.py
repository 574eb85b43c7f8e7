"""The dense stage (CPU depth maps, consistency, COLMAP fusion, Poisson
mesh) on one lom scene, at the images' full size, at half and at a quarter
of its pixels, each in a fresh child process.

    python benchmarks/bench_dense.py ../shared/data/lom/buu [--images high] [--jobs 2]

Uses the scene's reference COLMAP model and its own images, so the sparse
stage is not part of the figure.  Prints one row per size: images, total
megapixels, fused points, seconds per step and in all, seconds per
megapixel, and that cost as a ratio to the full-size run measured in the
same invocation, and a straight-line fit of the time against the pixels
(a fixed part plus a part per megapixel; the fit's worst residual says
whether the cost grows linearly).  The issue's goal: the full-size run (500 x 375) under 3 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

CHILD = r"""
import json, sys, resource
from pathlib import Path
from tiepoint.sfm.dense import DenseOptions, dense_reconstruct
model, images, size, jobs, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
res = dense_reconstruct(Path(model), Path(images), Path(images), Path(out) / "dense",
                        DenseOptions(max_image_size=size, jobs=jobs), log=lambda m: None)
import pycolmap
rec = pycolmap.Reconstruction(Path(out) / "dense" / "sparse")
px = sum(rec.camera(im.camera_id).width * rec.camera(im.camera_id).height for im in rec.images.values())
print(json.dumps({"size": size, "images": res["dense_images"], "megapixels": px / 1e6,
                  "points": res["dense_points"], "mesh_faces": res["mesh_faces"],
                  "steps": res["seconds_by_step"], "seconds": res["dense_seconds"],
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", help="a lom scene folder (with colmap_reference/ and high/ or low/)")
    ap.add_argument("--images", default="high", help="which of the scene's image folders (default high)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--sizes", default="500,354,250",
                    help="max image sizes, the first is the baseline (default: full, half and a quarter of the pixels)")
    args = ap.parse_args()
    model = os.path.join(args.scene, "colmap_reference")
    images = os.path.join(args.scene, args.images)
    rows = []
    for size in (int(s) for s in args.sizes.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            r = subprocess.run([sys.executable, "-c", CHILD, model, images, str(size), str(args.jobs), tmp],
                               capture_output=True, text=True)
        if r.returncode:
            sys.exit(f"dense run at size {size} failed:\n{r.stderr[-2000:]}")
        rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
    base = rows[0]["seconds"] / rows[0]["megapixels"]
    print(f"Dense stage on {args.scene} ({args.images}), {args.jobs} workers, {os.cpu_count()} cores\n")
    print("| max size | images | Mpx | fused points | mesh faces | depth maps s | consistency s | fusion s "
          "| mesh s | total s | s per Mpx | per-Mpx cost vs first | peak RSS MB |")
    print("|" + "---:|" * 13)
    for d in rows:
        s = d["steps"]
        per = d["seconds"] / d["megapixels"]
        print(f"| {d['size']} | {d['images']} | {d['megapixels']:.2f} | {d['points']:,} | {d['mesh_faces']:,} | "
              f"{s.get('depth_maps', 0):.1f} | {s.get('consistency', 0):.1f} | {s.get('fusion', 0):.1f} | "
              f"{s.get('mesh', 0):.1f} | {d['seconds']:.1f} | {per:.1f} | {per / base:.2f} | {d['peak_rss_mb']:.0f} |")
    # is the time an affine function of the pixels (a fixed part plus a part per megapixel)?
    import numpy as np

    for key, label in (("depth_maps", "depth maps"), (None, "whole stage")) if len(rows) >= 3 else ():
        y = np.array([d["steps"].get(key, 0) if key else d["seconds"] for d in rows])
        x = np.array([d["megapixels"] for d in rows])
        b, a = np.polyfit(x, y, 1)
        worst = float(np.max(np.abs(a + b * x - y) / y))
        print(f"{label}: {a:.1f} s + {b:.2f} s per Mpx fits every size within {100 * worst:.1f} %")
    verdict = "meets" if rows[0]["seconds"] < 180 else "misses"
    print(f"\nFull size: {rows[0]['seconds']:.0f} s, {verdict} the goal of under 180 s on 2 cores.")


if __name__ == "__main__":
    main()
