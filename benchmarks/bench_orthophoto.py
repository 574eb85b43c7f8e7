"""The orthophoto of a georeferenced model, before and after a change to
``tiepoint.geo.raster``: the module as it was at a git revision against
the working tree's, in the same call, rounds alternating; seconds, their
ratio, and whether the two orthophotos are identical (docs/scale.md).

    python benchmarks/bench_orthophoto.py MODEL IMAGES DSM --before 36d286c [--rounds 2]

MODEL is a georeferenced COLMAP model (a variant's ``geo/model``), IMAGES
the photographs its cameras saw, DSM its ``geo/dsm.tif``.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tiepoint.geo import raster as after  # tiepoint first: it loads zlib before pycolmap

import pycolmap  # noqa: E402
import rasterio  # noqa: E402


def module_at(revision: str, path: str = "src/tiepoint/geo/raster.py"):
    """``tiepoint.geo.raster`` as it was at ``revision`` (its relative import made absolute)."""
    root = Path(__file__).resolve().parents[1]
    text = subprocess.run(["git", "-C", str(root), "show", f"{revision}:{path}"], capture_output=True, text=True,
                          check=True).stdout.replace("from ..io.images import", "from tiepoint.io.images import")
    tmp = Path(tempfile.mkdtemp()) / "raster_before.py"
    tmp.write_text(text)
    spec = importlib.util.spec_from_file_location("raster_before", tmp)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model", type=Path)
    ap.add_argument("images", type=Path)
    ap.add_argument("dsm", type=Path)
    ap.add_argument("--before", required=True, help="the git revision whose geo/raster.py is the baseline")
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args(argv)
    before = module_at(a.before)
    rec = pycolmap.Reconstruction(a.model)
    with rasterio.open(a.dsm) as d:
        dsm, t = d.read(1), d.transform
    grid = (t.c, t.f, t.a)
    xyz = np.array([p.xyz for p in rec.points3D.values()], float)
    gsd = after.ground_sampling_distance(rec, float(np.median(xyz[:, 2])))
    for k in range(a.rounds):
        out = {}
        for name, mod in ((("before", before), ("after", after)) if k % 2 == 0 else
                          (("after", after), ("before", before))):
            t0 = time.perf_counter()
            img, g = mod.orthophoto(rec, a.images, dsm, grid, gsd)
            out[name] = (time.perf_counter() - t0, img, g)
        same = np.array_equal(out["before"][1], out["after"][1]) and out["before"][2] == out["after"][2]
        print(f"round {k + 1}: before {out['before'][0]:.1f} s, after {out['after'][0]:.1f} s, "
              f"ratio {out['after'][0] / out['before'][0]:.2f}, {out['after'][1].shape[1]} x "
              f"{out['after'][1].shape[0]} px, identical {same}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
