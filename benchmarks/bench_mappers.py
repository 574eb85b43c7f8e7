"""Mappers side by side on one image set: incremental, global (GLOMAP) and
hierarchical, from the same features and matches, with one thread and with
several (three runs each, to show the spread that threads cost).

    python benchmarks/bench_mappers.py IMAGES WORKDIR [--reference MODEL] [--max-image-size 1200]
        [--mappers incremental,global,hierarchical] [--threads 1,2] [--runs 3]

Prints one Markdown row per mapper and thread count: registered images,
3D points, mean reprojection error, camera position error against the
reference model (median, in % of its camera spread) and mapping seconds;
with several runs, the range over them.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

from tiepoint.io.images import list_images  # tiepoint first: it loads zlib before pycolmap
from tiepoint.cli import add_camera_model
from tiepoint.sfm import reconstruct as R

import pycolmap  # noqa: E402


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("images")
    ap.add_argument("workdir")
    ap.add_argument("--reference")
    ap.add_argument("--max-image-size", type=int, default=3200)
    ap.add_argument("--mappers", default="incremental,global,hierarchical")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--label", default="")
    add_camera_model(ap)
    a = ap.parse_args(argv)
    pycolmap.logging.minloglevel = 2
    images, work = Path(a.images), Path(a.workdir)
    names = [str(p.relative_to(images)) for p in list_images(images)]
    sfm = R.SfmOptions(max_image_size=a.max_image_size, camera_model=a.camera_model)
    db = work / "database.db"
    if not db.exists():
        t = time.perf_counter()
        R.extract(db, images, names, sfm)
        R.match(db, R.choose_matcher(names, R.has_gps(db)), sfm)
        print(f"features and matches: {time.perf_counter() - t:.0f} s", file=sys.stderr)
    ref = pycolmap.Reconstruction(a.reference) if a.reference else None
    label = a.label or images.name
    for mapper in a.mappers.split(","):
        for threads in (int(x) for x in a.threads.split(",")):
            rows = []
            for run in range(a.runs if threads > 1 else 1):
                t = time.perf_counter()
                models = R.mapping(db, images, work / f"{mapper}-t{threads}-r{run}", replace(sfm, threads=threads),
                                   0, mapper)
                dt = time.perf_counter() - t
                m = models[0] if models else None
                pose = R.pose_errors(m, ref) if (m is not None and ref is not None) else None
                rows.append((m.num_reg_images() if m else 0, m.num_points3D() if m else 0,
                             m.compute_mean_reprojection_error() if m and m.num_points3D() else float("nan"),
                             pose["position_median_pct"] if pose else float("nan"), dt, len(models)))

            def span(i: int, fmt: str) -> str:
                lo, hi = min(r[i] for r in rows), max(r[i] for r in rows)
                return fmt.format(lo) if lo == hi else f"{fmt.format(lo)}-{fmt.format(hi)}"

            print(f"| {label} | {mapper} | {threads} | {len(rows)} | {span(0, '{}')}/{len(names)} | "
                  f"{span(5, '{}')} | {span(1, '{:,}')} | {span(2, '{:.3f}')} | {span(3, '{:.2f}')} % | "
                  f"{span(4, '{:.1f}')} |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
