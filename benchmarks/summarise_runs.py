"""One compact Markdown table from several experiment workspaces:
registered images / 3D points (and camera position error in % of the
camera spread, where a reference model was given) per variant.

    python benchmarks/summarise_runs.py ws-sofa ws-buu ...
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(paths: list[str]) -> None:
    docs = [(Path(p).name, json.loads((Path(p) / "results.json").read_text())) for p in paths]
    names = list(dict.fromkeys(v["name"] for _, d in docs for v in d["variants"]))
    print("| Set | " + " | ".join(names) + " | control | winner on points |")
    print("|---|" + "---:|" * len(names) + "---|---|")
    for label, d in docs:
        by = {v["name"]: v for v in d["variants"]}
        cells = []
        for n in names:
            v = by.get(n)
            if v is None:
                cells.append("")
                continue
            c = f"{v['registered']:.0f}/{v['images']} · {v['points3D']:.0f}"
            if v.get("pose"):
                c += f" · {v['pose']['position_median_pct']:.2f} %"
            cells.append(c)
        cands = [v for v in d["variants"] if v["kind"] != "reference"]
        best = max(cands, key=lambda v: (v["registered"], v["points3D"]))
        print(f"| {label} | " + " | ".join(cells) + f" | {d.get('control') or ''} | {best['name']} |")


if __name__ == "__main__":
    main(sys.argv[1:])
