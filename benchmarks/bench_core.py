"""Benchmark of the image core on one thread, as ratios to a baseline
measured in the same run (the machines are noisy).

    python benchmarks/bench_core.py [--repeat 3] [--copr ../shared/data/copr/images/IMG_0022.jpg]

For a 5472x3648 RGB uint8 image (the Phantom 4 Pro size of the first paper)
and for a real copr image, it prints:
* each method's time against decoding plus encoding the same image as JPEG
  (goal: proposed <= 1.5x);
* the Table 2/3 metrics of one image pair, all but edges, against the decode
  time (goal <= 0.5x), and the edge comparison (goal <= 1x);
* the clahe step against OpenCV's own CLAHE on the same plane (goal <= 1.1x);
* peak memory of each method per megapixel (tracemalloc: NumPy and OpenCV
  arrays).
"""

from __future__ import annotations

import argparse
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

from tiepoint import enhance
from tiepoint.methods import METHODS
from tiepoint.methods import steps as S
from tiepoint.methods.colour import luminance, to_float
from tiepoint.metrics import edge_stats, metrics

ROOT = Path(__file__).resolve().parents[1]


def best(func, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        func()
        times.append(time.perf_counter() - t)
    return min(times)


def peak_mb(func):
    tracemalloc.start()
    func()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2 ** 20


def synthetic_phantom(seed=0):
    """A 5472x3648 RGB image with texture at every scale (low contrast)."""
    rng = np.random.default_rng(seed)
    small = rng.random((114, 171, 3)).astype(np.float32)
    img = cv2.resize(small, (5472, 3648), interpolation=cv2.INTER_CUBIC)
    img += cv2.resize(rng.random((912, 1368, 3)).astype(np.float32), (5472, 3648)) * 0.3
    img += rng.normal(0, 0.03, img.shape).astype(np.float32)
    return (np.clip(img / 1.4, 0, 1) * 120 + 40).astype(np.uint8)


def bench(name, img, repeat):
    mp = img.shape[0] * img.shape[1] / 1e6
    ok, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    t_dec = best(lambda: cv2.imdecode(jpeg, cv2.IMREAD_UNCHANGED), repeat)
    t_enc = best(lambda: cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95]), repeat)
    base = t_dec + t_enc
    print(f"\n## {name}: {img.shape[1]}x{img.shape[0]} ({mp:.1f} MP)")
    print(f"baseline JPEG decode {t_dec * 1000:.0f} ms + encode {t_enc * 1000:.0f} ms = {base * 1000:.0f} ms")
    print(f"{'method':<12}{'ms':>8}{'x JPEG d+e':>12}{'peak MB/MP':>12}")
    for m in METHODS:
        t = best(lambda: enhance(img, m), repeat)
        mem = peak_mb(lambda: enhance(img, m))
        print(f"{m:<12}{t * 1000:>8.0f}{t / base:>12.2f}{mem / mp:>12.1f}")
    out = enhance(img, "proposed")

    def table_metrics():
        metrics(img, out, edges=False)

    t_m = best(table_metrics, repeat)
    t_e = best(lambda: (edge_stats(img), edge_stats(out)), repeat)
    print(f"metrics of one pair, all but edges: {t_m * 1000:.0f} ms = {t_m / t_dec:.2f}x decode (goal <= 0.5)")
    print(f"edge comparison of one pair: {t_e * 1000:.0f} ms = {t_e / t_dec:.2f}x decode (goal <= 1)")
    y = luminance(to_float(img))
    y8 = S.to_levels8(y)
    op = cv2.createCLAHE(clipLimit=4.0, tileGridSize=(8, 8))
    t_cv = best(lambda: op.apply(y8), repeat)
    t_tp = best(lambda: S.clahe(y8, clip=4.0, tiles=8), repeat)
    print(f"clahe step on the 8-bit Y plane {t_tp * 1000:.0f} ms vs OpenCV CLAHE on the same plane "
          f"{t_cv * 1000:.0f} ms = {t_tp / t_cv:.2f}x (goal <= 1.1)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--copr", default=str(ROOT.parent / "shared/data/copr/images/IMG_0022.jpg"))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    print(f"OpenCV {cv2.__version__}, {args.threads} thread(s), best of {args.repeat}")
    bench("synthetic Phantom 4 Pro frame", synthetic_phantom(), args.repeat)
    p = Path(args.copr)
    if p.exists():
        img = cv2.cvtColor(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGR2RGB)
        bench(f"copr {p.name}", img, args.repeat)
    else:
        print(f"\n(skipped the real image: {p} is missing)")


if __name__ == "__main__":
    main()
