"""What the threshold sweep's extraction costs: COLMAP's SIFT once per
threshold, against OpenCV's SIFT detecting once at the lowest threshold
(``--extractor opencv``, :mod:`tiepoint.sfm.cvsift`), and each against one
extraction of its own detector at the highest threshold, in one call
(docs/scale.md, "One extraction for the sweep").

    python benchmarks/bench_sweep_extraction.py IMAGES [--images 4] [--repeats 2] [--max-image-size 3200]

IMAGES is a folder of photographs (the 2000 x 1500 renders of ``tiepoint
demo WS --images 400 --image-size 2000x1500 --render-only``); the first
``--images`` in name order are extracted, one thread, COLMAP's SIFT at its
default first octave (-1; the rows of docs/scale.md ran on 23 December with
the first octave 0, that day's default from 1,000 px).  Prints seconds per
image and the ratios, one line per repetition.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from tiepoint.experiment.options import DEFAULT_SWEEP as SWEEP  # tiepoint first: it loads zlib before pycolmap
from tiepoint.sfm import cvsift
from tiepoint.sfm import reconstruct as R

import pycolmap  # noqa: E402


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("images")
    ap.add_argument("--images", dest="count", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--max-image-size", type=int, default=3200)
    a = ap.parse_args(argv)
    pycolmap.logging.minloglevel = 2
    src = Path(a.images)
    if not src.is_dir():
        ap.error(f"{src}: not a folder")
    if a.count < 1 or a.repeats < 1:
        ap.error("--images and --repeats must be at least 1")
    names = sorted(p.name for p in src.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png", ".tif"))[:a.count]
    if not names:
        ap.error(f"{src}: no .jpg, .jpeg, .png or .tif images")
    cap = R.SfmOptions().max_features  # COLMAP's and OpenCV's alike
    with tempfile.TemporaryDirectory() as tmp:
        def colmap(t: float) -> float:
            o = R.SfmOptions(peak_threshold=t, max_image_size=a.max_image_size).resolved()
            t0 = time.perf_counter()
            R.extract(Path(tmp) / f"c{t}-{time.perf_counter_ns()}.db", src, names, o)
            return (time.perf_counter() - t0) / len(names)

        def opencv(t: float) -> float:
            t0 = time.perf_counter()
            for n in names:
                cvsift.detect(src / n, a.max_image_size, t, cap)
            return (time.perf_counter() - t0) / len(names)

        for rep in range(a.repeats):
            c = {t: colmap(t) for t in SWEEP}
            o = {t: opencv(t) for t in (SWEEP[0], SWEEP[-1])}
            print(f"repeat {rep}: COLMAP s/image " + " ".join(f"{t:g}: {v:.2f}" for t, v in c.items())
                  + f" (sweep {sum(c.values()):.2f}); OpenCV s/image {SWEEP[0]:g}: {o[SWEEP[0]]:.2f}, "
                  f"{SWEEP[-1]:g}: {o[SWEEP[-1]]:.2f} | COLMAP's sweep / one COLMAP {sum(c.values()) / c[SWEEP[0]]:.2f}; "
                  f"OpenCV's one detection / one OpenCV {o[SWEEP[-1]] / o[SWEEP[0]]:.2f}, / one COLMAP "
                  f"{o[SWEEP[-1]] / c[SWEEP[0]]:.2f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
