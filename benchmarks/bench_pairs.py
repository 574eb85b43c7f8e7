"""Matching that scales, against exhaustive matching on one image set: the
recall of the pairs that retrieval (a vocabulary tree trained on the set's
own low-resolution features, then verified) and GPS neighbours propose, and
the model each gives.

    python benchmarks/bench_pairs.py IMAGES WORKDIR [--max-image-size 1200] [--neighbours 5,10,20]

Reference: exhaustive matching of the full features, and its verified pairs
(15 inliers or more).  Per way and neighbour count: pairs matched, recall of
the reference's verified pairs (by count and weighted by inliers),
matching seconds, and the model's registered images and 3D points.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

from tiepoint.experiment import look  # tiepoint first: it loads zlib before pycolmap
from tiepoint.cli import add_camera_model
from tiepoint.geo.gps import image_fixes, projected
from tiepoint.io.images import list_images
from tiepoint.sfm import pairs as P
from tiepoint.sfm import reconstruct as R
from tiepoint.experiment.workspace import Workspace

import pycolmap  # noqa: E402


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("images")
    ap.add_argument("workdir")
    ap.add_argument("--max-image-size", type=int, default=3200)
    ap.add_argument("--neighbours", default="5,10,20")
    ap.add_argument("--label", default="")
    add_camera_model(ap)
    a = ap.parse_args(argv)
    pycolmap.logging.minloglevel = 2
    images, work = Path(a.images), Path(a.workdir)
    ws = Workspace(work)
    names = [str(p.relative_to(images)) for p in list_images(images)]
    sfm = R.SfmOptions(max_image_size=a.max_image_size, camera_model=a.camera_model)
    label = a.label or images.name
    features = work / "features.db"
    if not features.exists():
        R.extract(features, images, names, sfm)
    exhaustive = work / "exhaustive.db"
    if not exhaustive.exists():
        shutil.copyfile(features, exhaustive)
        t = time.perf_counter()
        R.match(exhaustive, "exhaustive", sfm)
        (work / "exhaustive.seconds").write_text(f"{time.perf_counter() - t}")
    reference = P.verified_pairs(exhaustive)
    t_ex = float((work / "exhaustive.seconds").read_text())
    ways = []
    for k in (int(x) for x in a.neighbours.split(",")):
        t = time.perf_counter()
        pairs = sorted(look.neighbours(ws, images, names, sfm, k, lambda m: None))
        ways.append((f"retrieval {k}", pairs, time.perf_counter() - t))
    fixes = image_fixes(images, names)[0]
    if len(fixes) == len(names):
        positions = projected(fixes)[0]
        for k in (int(x) for x in a.neighbours.split(",")):
            ways.append((f"spatial {k}", P.spatial(positions, k), 0.0))
    rows = [("exhaustive", P.exhaustive(names), 0.0, exhaustive, t_ex)]
    for name, pairs, choose in ways:
        db = work / f"{name.replace(' ', '-')}.db"
        shutil.copyfile(features, db)
        listed = work / f"{name.replace(' ', '-')}.txt"
        P.write_pairs(listed, pairs)
        t = time.perf_counter()
        R.match(db, "pairs", sfm, listed)
        rows.append((name, pairs, choose, db, time.perf_counter() - t))
    for name, pairs, choose, db, t_match in rows:
        rec = P.recall(pairs, reference)
        models = R.mapping(db, images, work / f"map-{name.replace(' ', '-')}", replace(sfm), 0)
        m = models[0] if models else None
        print(f"| {label} | {len(names)} | {name} | {rec['pairs']:,} | {100 * rec['recall']:.1f} % | "
              f"{100 * rec['inlier_recall']:.1f} % | {choose:.1f} | {t_match:.1f} | "
              f"{m.num_reg_images() if m else 0} | {m.num_points3D() if m else 0:,} |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
