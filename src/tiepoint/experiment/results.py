"""Markdown tables of an experiment, in the layout of the first paper's
Table 4 (measures as rows, original against enhanced as columns) and the
second paper's Tables 2 and 3 (models and what each holds)."""

from __future__ import annotations

import math
from typing import Any

ROWS = (
    ("images", "Images", "{:.0f}"),
    ("keypoints", "Keypoints per image", "{:.0f}"),
    ("matches", "Verified matches", "{:.0f}"),
    ("models", "Separate models", "{:.0f}"),
    ("registered", "Registered images (largest model)", "{:.0f}"),
    ("points3D", "3D points", "{:.0f}"),
    ("observations", "Tie points (observations)", "{:.0f}"),
    ("track_length", "Mean track length", "{:.2f}"),
    ("reprojection_error", "Mean reprojection error (px)", "{:.3f}"),
)

#: The dense rows of tables.md and of the HTML report: key, label, decimals.
DENSE_ROWS = (
    ("dense_points", "Dense points", 0),
    ("mesh_vertices", "Poisson mesh vertices", 0),
    ("mesh_faces", "Poisson mesh faces", 0),
    ("dense_seconds", "Dense stage time (s)", 1),
)


def _fmt(value: Any, fmt: str, spread: float | None = None) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    if isinstance(value, str):
        return value
    s = fmt.format(value)
    if spread:
        s += " ± " + fmt.format(spread)
    return s


def _label(r: dict[str, Any], control: str | None) -> str:
    tag = {"original": "original", "enhanced": "enhanced", "control": "control", "sweep": "sweep",
           "reference": "reference"}[r["kind"]]
    return f"{r['name']} ({tag})"


def tables_markdown(doc: dict[str, Any]) -> str:
    vs = doc["variants"]
    control = doc.get("control")
    head = "| Measure | " + " | ".join(_label(r, control) for r in vs) + " |"
    sep = "|---|" + "---:|" * len(vs)
    lines = ["# Reconstruction results", "", f"Images: `{doc['images']}`", "",
             "## Table 4 layout (first paper)", "", head, sep]
    for key, label, fmt in ROWS:
        cells = [_fmt(r.get(key), fmt, r.get("spread", {}).get(key) if len(r.get("repeats", [])) > 1 else None)
                 for r in vs]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    if any(r.get("pose") for r in vs):
        unit = "% of camera spread"
        lines.append(f"| Camera position error, median ({unit}) | "
                     + " | ".join(_fmt(r["pose"]["position_median_pct"], "{:.2f}") if r.get("pose") else "n/a"
                                  for r in vs) + " |")
        lines.append("| Camera rotation error, median (deg) | "
                     + " | ".join(_fmt(r["pose"]["rotation_median_deg"], "{:.3f}") if r.get("pose") else "n/a"
                                  for r in vs) + " |")
    if any(r.get("accuracy") for r in vs):
        def acc(r, k, fmt):
            a = r.get("accuracy") or {}
            return _fmt(a.get(k), fmt) if "error" not in a else "failed"
        for k, label in (("rmse_xy", "Check point RMSE XY"), ("rmse_z", "Check point RMSE Z"),
                         ("control_rmse_xy", "Control residual RMSE XY"), ("control_rmse_z", "Control residual RMSE Z")):
            lines.append(f"| {label} | " + " | ".join(acc(r, k, "{:.3f}") for r in vs) + " |")
        lines.append("| DEM resolution (cm/px) | " + " | ".join(acc(r, "dsm_resolution_cm", "{:.1f}") for r in vs) + " |")
    if any("dense_points" in r for r in vs):
        for key, label, digits in DENSE_ROWS:
            lines.append(f"| {label} | " + " | ".join(_fmt(r.get(key), f"{{:.{digits}f}}") for r in vs) + " |")
    lines.append("| SIFT peak threshold | " + " | ".join(f"{r['peak_threshold']:.5g}" for r in vs) + " |")
    lines.append("| COLMAP time (s) | " + " | ".join(f"{r['colmap_seconds']:.1f}" for r in vs) + " |")
    lines += ["", "## Models (second paper, Tables 2 and 3)", "",
              "| Variant | Model | Registered images | 3D points | Tie points | Reprojection error (px) |",
              "|---|---:|---:|---:|---:|---:|"]
    for r in vs:
        if not r["per_model"]:
            lines.append(f"| {r['name']} | none | 0 | 0 | 0 | n/a |")
        for i, m in enumerate(r["per_model"]):
            lines.append(f"| {r['name']} | {i} | {m['registered']} | {m['points3D']} | {m['observations']} | "
                         f"{_fmt(m['reprojection_error'], '{:.3f}')} |")
    lines += ["", "## Summary", "", doc["summary"]["text"] or "No enhancement was run.", ""]
    for k, names in doc["summary"]["winners"].items():
        lines.append(f"- best {k.replace('_', ' ')}: {', '.join(names)}")
    g = doc.get("gcp")
    if g:
        lines += ["", "## Check points", "",
                  f"Ground control `{g['file']}` ({g['targets']} targets): control {', '.join(g['control'])}; "
                  f"check {', '.join(g['check']) or 'none'} ({g['split']})."
                  + ("" if g["z_meaningful"] else " Every target Z in the file is the same, so only XY accuracy "
                     "means anything here."), ""]
        for r in vs:
            a = r.get("accuracy") or {}
            if "error" in a:
                lines.append(f"- {r['name']}: georeferencing failed: {a['error']}")
                continue
            pts = ", ".join(f"{c['name']} E_XY {c['e_xy']:.3f} E_Z {c['e_z']:.3f}" for c in a.get("check", []))
            bad = "; ".join(f"{u['name']}: {u['reason']}" for u in a.get("untriangulated", []))
            rej = ", ".join(a.get("rejected_control", []))
            lines.append(f"- {r['name']}: {pts or 'no check point triangulated'}"
                         + (f"; rejected control: {rej}" if rej else "") + (f"; not triangulated: {bad}" if bad else ""))
    unreg = [(r["name"], r["unregistered"]) for r in vs if r["unregistered"]]
    if unreg:
        lines += ["", "## Images the largest model did not register", ""]
        for name, files in unreg:
            lines.append(f"- {name}: {', '.join(files)}")
    t = doc["timing"]
    lines += ["", "## Where the time went", "",
              f"Wall time {t['wall_seconds']:.1f} s with {t['jobs']} variant(s) at a time; of "
              f"{t['busy_seconds']:.1f} s of work, COLMAP took {t['colmap_seconds']:.1f} s, the enhancement "
              f"{t['enhance_seconds']:.1f} s, georeferencing with DSM and orthophoto "
              f"{t.get('georeference_seconds', 0.0):.1f} s, "
              + (f"the dense stage {t['dense_seconds']:.1f} s, " if t.get("dense_seconds") else "")
              + f"and everything else (I/O, statistics, PLY, JSON) "
              f"{t['other_seconds']:.1f} s ({100 * t['other_fraction']:.1f} %).", ""]
    return "\n".join(lines)
