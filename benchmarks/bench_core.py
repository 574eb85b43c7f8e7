"""Benchmark of the image core on one thread, as ratios to a baseline
measured in the same run (the machines are noisy).

    python benchmarks/bench_core.py [--repeat 5] [--copr ../shared/data/copr/images/IMG_0022.jpg]

For a 5472x3648 RGB uint8 image (the Phantom 4 Pro size of the first paper)
and for a real copr image, it prints:
* each method's time against decoding plus encoding the same image as JPEG
  (goal: proposed <= 1.5x);
* the Table 2/3 metrics of one image pair, all but edges, against the decode
  time (goal <= 0.5x), and the edge comparison (goal <= 1x);
* the clahe step against OpenCV's own CLAHE on the same plane (goal <= 1.1x);
* the share of proposed's bilateral filter (OpenCV's 8-bit kernel), which
  no other step can win back;
* peak memory of each method per megapixel (tracemalloc: NumPy and OpenCV
  arrays).

It runs with the system allocator's settings.  ``--keep-freed-memory``
makes glibc keep freed blocks for reuse, which takes the page faults of
fresh buffers out of every figure; the JPEG decode, which writes a fresh
image each time, gains the most from it.  The baselines and the steps are
always measured under the same settings.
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


def keep_freed_memory():
    """glibc only: serve large blocks from the heap and keep freed ones
    (mallopt M_MMAP_MAX = 0, M_TRIM_THRESHOLD = 1 GB), so that a buffer
    freed by one call is reused by the next instead of being mapped and
    faulted in again 4 KiB at a time.  Returns whether it took effect."""
    import ctypes
    import ctypes.util

    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    return bool(mallopt(-4, 0)) and bool(mallopt(-1, 1 << 30))


def best_interleaved(funcs, repeat):
    """The best time of each function over ``repeat`` rounds, every round
    running all of them in turn: a slow spell of the machine then touches
    the baseline and the measured step alike, not one of them only."""
    times = {k: [] for k in funcs}
    for _ in range(repeat):
        for k, func in funcs.items():
            t = time.perf_counter()
            func()
            times[k].append(time.perf_counter() - t)
    return {k: min(v) for k, v in times.items()}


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
    out = enhance(img, "proposed")
    y8 = S.to_levels8(luminance(to_float(img)))
    op = cv2.createCLAHE(clipLimit=4.0, tileGridSize=(8, 8))
    funcs = {
        "decode": lambda: cv2.imdecode(jpeg, cv2.IMREAD_UNCHANGED),
        "encode": lambda: cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95]),
        **{m: (lambda m=m: enhance(img, m)) for m in METHODS},
        "bilateral": lambda: S.bilateral8(out),
        "metrics": lambda: metrics(img, out, edges=False),
        "edges": lambda: (edge_stats(img), edge_stats(out)),
        "opencv clahe": lambda: op.apply(y8),
        "clahe step": lambda: S.clahe(y8, clip=4.0, tiles=8),
    }
    t = best_interleaved(funcs, repeat)
    base = t["decode"] + t["encode"]
    print(f"\n## {name}: {img.shape[1]}x{img.shape[0]} ({mp:.1f} MP)")
    print(f"baseline JPEG decode {t['decode'] * 1000:.0f} ms + encode {t['encode'] * 1000:.0f} ms = {base * 1000:.0f} ms")
    print(f"{'method':<12}{'ms':>8}{'x JPEG d+e':>12}{'peak MB/MP':>12}")
    for m in METHODS:
        mem = peak_mb(lambda: enhance(img, m))
        print(f"{m:<12}{t[m] * 1000:>8.0f}{t[m] / base:>12.2f}{mem / mp:>12.1f}")
    print(f"of which the bilateral filter alone (OpenCV's 8-bit kernel): {t['bilateral'] * 1000:.0f} ms = "
          f"{t['bilateral'] / base:.2f}x JPEG d+e")
    print(f"metrics of one pair, all but edges: {t['metrics'] * 1000:.0f} ms = {t['metrics'] / t['decode']:.2f}x decode "
          "(goal <= 0.5)")
    print(f"edge comparison of one pair: {t['edges'] * 1000:.0f} ms = {t['edges'] / t['decode']:.2f}x decode (goal <= 1)")
    print(f"clahe step on the 8-bit Y plane {t['clahe step'] * 1000:.0f} ms vs OpenCV CLAHE on the same plane "
          f"{t['opencv clahe'] * 1000:.0f} ms = {t['clahe step'] / t['opencv clahe']:.2f}x (goal <= 1.1)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--copr", default=str(ROOT.parent / "shared/data/copr/images/IMG_0022.jpg"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--keep-freed-memory", action="store_true",
                    help="glibc keeps freed blocks for reuse: no page faults for fresh buffers")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    kept = keep_freed_memory() if args.keep_freed_memory else False
    print(f"OpenCV {cv2.__version__}, {args.threads} thread(s), best of {args.repeat}, "
          f"{'freed memory kept for reuse' if kept else 'system allocator settings'}")
    bench("synthetic Phantom 4 Pro frame", synthetic_phantom(), args.repeat)
    p = Path(args.copr)
    if p.exists():
        img = cv2.cvtColor(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGR2RGB)
        bench(f"copr {p.name}", img, args.repeat)
    else:
        print(f"\n(skipped the real image: {p} is missing)")


if __name__ == "__main__":
    main()
