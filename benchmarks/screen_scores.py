"""Which score picks what the full runs say is best?  Reads the
``study.json`` of benchmarks/tune_study.py for each set and, for each rule,
each seed's pick among the universe (or a subset of it), the pick's full 3D
points against the best full variant's, its registration, and whether the
seeds agree.

    python benchmarks/screen_scores.py STUDY_DIR [STUDY_DIR ...] [--rules NAME,...] [--universe all|plain]

A rule is a measure of the sample to rank by (keypoints, inliers,
tracks, tracks3, points3D, ...) behind a gate (registration per patch of
the sample at least half the best's, or the images the verified matches
connect, ``connected``).  ``--truth`` takes the full runs from other
studies of the same sets (a sample studied with ``tune_study.py --no-full``,
e.g. in a window).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

MEASURES = ("keypoints", "inliers", "matched", "tracks", "tracks3", "points3D", "observations")


def gates(rows: dict[str, dict], kind: str) -> dict[str, bool]:
    """Which candidates pass: ``registered`` per patch at least half the
    best's, ``none`` all."""
    if kind == "none":
        return {n: True for n in rows}
    best = max((r[kind] for r in rows.values()), default=0)
    return {n: r[kind] >= 0.5 * best and r[kind] >= 3 for n, r in rows.items()}


def pick(rows: dict[str, dict], measure: str, gate: str, names: list[str]) -> str:
    rows = {n: rows[n] for n in names if n in rows}
    ok = gates(rows, gate)
    return max(rows, key=lambda n: (ok[n], rows[n][measure], -names.index(n)))


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("studies", nargs="+")
    ap.add_argument("--universe", default="all", choices=("all", "plain", "nodsp-control"))
    ap.add_argument("--truth", nargs="*", default=None, help="take the full runs from these studies instead "
                    "(one per study, in order: a sample studied apart from its full runs, --no-full)")
    ap.add_argument("--gates", default="none,registered,registered_any")
    a = ap.parse_args(argv)
    table: dict[tuple[str, str], list] = {}
    for k, study in enumerate(a.studies):
        doc = json.loads((Path(study) / "study.json").read_text())
        truth = json.loads((Path(a.truth[k]) / "study.json").read_text()) if a.truth else doc
        full = truth["full"]["variants"]
        names = [c["name"] for c in doc["universe"]]
        if a.universe == "plain":
            names = [n for n in names if "+dsp" not in n]
        best = max((n for n in names if n in full), key=lambda n: (full[n]["registered"], full[n]["points3D"]))
        bp, br = full[best]["points3D"], full[best]["registered"]
        line = [f"{Path(study).name}: best {best} {br:.0f}/{bp:.0f}"]
        for measure in MEASURES:
            for gate in a.gates.split(","):
                picks = [pick(s["rows"], measure, gate, names) for s in doc["samples"].values()]
                ratios = [full[p]["points3D"] / bp if bp else 0 for p in picks]
                regs = [full[p]["registered"] >= br for p in picks]
                table.setdefault((measure, gate), []).append((min(ratios), all(regs), len(set(picks)) == 1))
                line.append(f"  {measure:12s} {gate:15s} {', '.join(sorted(set(picks)))}: worst {100 * min(ratios):.0f} %"
                            f"{'' if all(regs) else ' REG'}{'' if len(set(picks)) == 1 else ' (seeds differ)'}")
        print("\n".join(line))
    print("\nrule: sets with the worst seed >= 95 % and every image registered / same pick for 3 seeds")
    for (measure, gate), rs in sorted(table.items(), key=lambda kv: -sum(r[0] >= 0.95 and r[1] for r in kv[1])):
        print(f"  {measure:12s} {gate:15s} {sum(r[0] >= 0.95 and r[1] for r in rs)}/{len(rs)}  same {sum(r[2] for r in rs)}"
              f"  mean worst {100 * sum(r[0] for r in rs) / len(rs):.1f} %")


if __name__ == "__main__":
    main(sys.argv[1:])
