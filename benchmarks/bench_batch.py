"""Batch throughput on copr-sized images, as ratios to the single-process run
measured in the same session, and the cost of deciding that a finished batch
is up to date.

    python benchmarks/bench_batch.py [--images 12] [--method proposed]

Goals (issue 3): 2 processes >= 1.8x one process; Dask LocalCluster overhead
under 10 % against the same number of local processes; the up-to-date check
under 2 % of enhancing.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from tiepoint.batch import run_batch
from tiepoint.methods import resolve

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "copr" / "images"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=41)
    ap.add_argument("--method", default="proposed")
    args = ap.parse_args()
    files = sorted(SHARED.glob("*.jpg"))[: args.images]
    if not files:
        raise SystemExit(f"{SHARED} is missing")
    pipe = str(resolve(args.method))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        src = tmp / "in"
        src.mkdir()
        for f in files:
            shutil.copy(f, src / f.name)
        run_batch(src, tmp / "warm", pipe, jobs=1)  # compile and cache the kernels first
        rows = []
        for label, kw in (("1 process", {"jobs": 1}), ("2 processes", {"jobs": 2})):
            s = run_batch(src, tmp / label.replace(" ", "_"), pipe, **kw)
            rows.append((label, s.seconds, s.done))
        from distributed import Client, LocalCluster

        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c, \
                Client(c) as client:
            client.run(lambda: __import__("tiepoint.batch"))  # workers import Tiepoint before the clock starts
            s = run_batch(src, tmp / "dask", pipe, scheduler=client)
            rows.append(("Dask LocalCluster, 2 workers", s.seconds, s.done))
        t = time.perf_counter()
        s = run_batch(src, tmp / "1_process", pipe, jobs=1)
        check = time.perf_counter() - t
        assert s.done == 0 and s.skipped == len(files)
    base = rows[0][1]
    print(f"{len(files)} copr images (4272x2848 JPEG), method {args.method}\n")
    print("| Run | seconds | images/s | speed-up vs 1 process |")
    print("|---|---:|---:|---:|")
    for label, sec, n in rows:
        print(f"| {label} | {sec:.2f} | {n / sec:.2f} | {base / sec:.2f}x |")
    print(f"\nDask overhead against 2 local processes: {100 * (rows[2][1] / rows[1][1] - 1):+.1f} %")
    print(f"Up-to-date check of the finished batch: {check * 1000:.1f} ms = {100 * check / base:.2f} % of "
          "enhancing it in one process")


if __name__ == "__main__":
    main()
