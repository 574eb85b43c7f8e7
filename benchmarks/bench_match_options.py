"""COLMAP's matching options on a finished variant, in one call: its
database's features matched again on the compare's own pairs with each
option set, then mapped (the default mapper options), so that the
matching's time, its verified matches, the model and, against a model of
the true cameras, its camera errors compare (docs/scale.md).

    python benchmarks/bench_match_options.py DATABASE IMAGES PAIRS
        [--configs '{"cross": {}, "nocross": {"sift.cross_check": false}}'] [--truth MODEL] [--mapper global]

DATABASE is a variant's ``database.db`` (copied, never changed), PAIRS the
compare's pairs file (``WORKSPACE/pairs/*.txt``).  A configuration sets
``pycolmap.FeatureMatchingOptions`` fields by dotted name.  One thread,
seed 0.  Prints one Markdown row per configuration.
"""

from __future__ import annotations

import argparse
import functools
import json
import shutil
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
    ap.add_argument("pairs", type=Path)
    ap.add_argument("--configs", default='{"cross": {}, "nocross": {"sift.cross_check": false}}')
    ap.add_argument("--truth", type=Path, default=None)
    ap.add_argument("--mapper", default="global", choices=("incremental", "global"))
    a = ap.parse_args(argv)
    for path in (a.database, a.pairs):
        if not path.is_file():
            sys.exit(f"{path}: no such file")
    configs = json.loads(a.configs)
    ref = R.read_model(a.truth) if a.truth else None
    pycolmap.logging.minloglevel = 2
    print("| configuration | match (s) | matches | map (s) | registered | 3D points | camera error median / max |")
    print("|---|---:|---:|---:|---:|---:|---|")
    for name, fields in configs.items():
        with tempfile.TemporaryDirectory() as tmp:
            db = Path(tmp) / "database.db"
            shutil.copyfile(a.database, db)
            d = pycolmap.Database.open(db)
            d.clear_matches()
            d.clear_two_view_geometries()
            d.close()
            mo = pycolmap.FeatureMatchingOptions()
            mo.num_threads = 1
            for key, value in fields.items():
                *owners, name = key.split(".")
                setattr(functools.reduce(getattr, owners, mo), name, value)
            vo = pycolmap.TwoViewGeometryOptions()
            vo.ransac.random_seed = 0
            po = pycolmap.ImportedPairingOptions()
            po.match_list_path = str(a.pairs)
            pycolmap.set_random_seed(0)
            t = time.perf_counter()
            pycolmap.match_image_pairs(db, pairing_options=po, matching_options=mo, verification_options=vo,
                                       device=pycolmap.Device.cpu)
            matched = time.perf_counter() - t
            stats = R.feature_stats(db)
            t = time.perf_counter()
            models = R.mapping(db, a.images, Path(tmp) / "sparse", R.SfmOptions(), 0, a.mapper)
            mapped = time.perf_counter() - t
            m = models[0] if models else None
            pose = R.pose_errors(m, ref) if m is not None and ref is not None else None
            said = f"{pose['position_median']:.4f} / {pose['position_max']:.4f} m" if pose else "-"
            print(f"| {name} | {matched:.0f} | {stats.matches:,} | {mapped:.0f} | {m.num_reg_images() if m else 0} | "
                  f"{m.num_points3D() if m else 0:,} | {said} |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
