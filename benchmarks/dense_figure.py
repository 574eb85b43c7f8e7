"""The dense clouds of one or more experiment workspaces (run with
``--dense``): a Markdown table of sparse and dense figures per variant, and
optionally the report's top-view figure of the clouds as a PNG (256
colours, for docs/results.md).

    python benchmarks/dense_figure.py ws-sofa [ws-buu ...] [--png docs/dense-sofa.png]

With several workspaces and ``--png``, the figure is of the first.
"""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

from tiepoint.io.files import write_atomic
from tiepoint.report.html import dense_figure


def _palette_png(png: bytes) -> bytes:
    """The figure with a 256-colour palette: a third of the size, for a
    picture kept in the repository."""
    from PIL import Image

    im = Image.open(io.BytesIO(png)).convert("RGB")
    out = io.BytesIO()
    im.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(out, "PNG", optimize=True)
    return out.getvalue()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workspaces", nargs="+")
    ap.add_argument("--png", help="write the first workspace's figure here")
    args = ap.parse_args()
    print("| Set | variant | registered | sparse points | dense points | mesh faces | dense s | vs original "
          "| vs control |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for ws in args.workspaces:
        doc = json.loads((Path(ws) / "results.json").read_text())
        dense = {v["name"]: v.get("dense_points") for v in doc["variants"]}
        base, control = dense.get("original"), dense.get(doc.get("control") or "")

        def ratio(n, d):
            return f"{n / d:.2f}x" if d else ""

        for v in doc["variants"]:
            if "dense_points" not in v:
                continue
            n = v["dense_points"]
            name = v["name"] + (" (control)" if v["name"] == doc.get("control") else "")
            print(f"| {Path(ws).name} | {name} | {v['registered']:.0f}/{v['images']} | {v['points3D']:,.0f} | "
                  f"{n:,} | {v['mesh_faces']:,} | {v['dense_seconds']:.0f} | {ratio(n, base)} | {ratio(n, control)} |")
    if args.png:
        png = dense_figure(json.loads((Path(args.workspaces[0]) / "results.json").read_text()))
        if png is None:
            raise SystemExit(f"{args.workspaces[0]}: no dense clouds (run compare with --dense)")
        write_atomic(args.png, _palette_png(png))


if __name__ == "__main__":
    main()
