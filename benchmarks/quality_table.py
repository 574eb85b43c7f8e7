"""Image quality of every method on real images, in the layout of the first
paper's Table 3 (E, SD, PSNR, AMBE, fuzziness gamma, CM, CEF; means over the
images of a set).

    python benchmarks/quality_table.py copr   # copr after contrast reduction (alpha 0.5)
    python benchmarks/quality_table.py lom    # the low-light views of all five lom scenes

PSNR, AMBE and CEF compare each method's output with its input (the
contrast-reduced or low-light image), as the paper does.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from tiepoint import enhance
from tiepoint.degrade import reduce_contrast
from tiepoint.io.images import list_images, read_image
from tiepoint.methods import METHODS
from tiepoint.metrics import metrics

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
COLS = (("entropy", "E"), ("sd", "SD"), ("psnr", "PSNR"), ("ambe", "AMBE"), ("fuzziness", "gamma"),
        ("colorfulness", "CM"), ("cef", "CEF"))


def rows_for(images, prepare):
    sums: dict[str, dict[str, list[float]]] = {}
    for p in images:
        src = prepare(read_image(p).pixels)
        outs = {"input": src} | {m: enhance(src, m) for m in METHODS}
        for name, img in outs.items():
            m = metrics(src, img, edges=False)
            e = m["enhanced"]
            vals = {"entropy": e["entropy"], "sd": e["sd"], "fuzziness": e["fuzziness"],
                    "colorfulness": e["colorfulness"], "psnr": m["psnr"], "ambe": m["ambe"], "cef": m["cef"]}
            for k, v in vals.items():
                sums.setdefault(name, {}).setdefault(k, []).append(v)
    return sums


def table(title, sums, n):
    print(f"\n{title} ({n} images; means)\n")
    print("| Method | " + " | ".join(c for _, c in COLS) + " |")
    print("|---|" + "---:|" * len(COLS))
    for name, vals in sums.items():
        cells = []
        for k, _ in COLS:
            v = [x for x in vals[k] if math.isfinite(x)]
            cells.append("inf" if not v else f"{np.mean(v):.3f}" if k in ("fuzziness", "cef") else f"{np.mean(v):.2f}")
        print(f"| {name} | " + " | ".join(cells) + " |")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("set", choices=("copr", "lom"))
    ap.add_argument("--alpha", type=float, default=0.5, help="contrast reduction for copr")
    ap.add_argument("--limit", type=int, default=0, help="use only the first N images")
    args = ap.parse_args()
    if args.set == "copr":
        images = list_images(SHARED / "copr" / "images")
        prepare = lambda a: reduce_contrast(a, args.alpha)  # noqa: E731
        title = f"copr, contrast reduced (alpha {args.alpha})"
    else:
        images = [p for s in sorted((SHARED / "lom").iterdir()) if (s / "low").is_dir()
                  for p in list_images(s / "low")]
        prepare = lambda a: a  # noqa: E731
        title = "lom, low-light views of bike, buu, chair, shrub, sofa"
    if not images:
        sys.exit(f"no images found under {SHARED}")
    if args.limit:
        images = images[: args.limit]
    table(title, rows_for(images, prepare), len(images))


if __name__ == "__main__":
    main()
