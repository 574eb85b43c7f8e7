"""What an experiment's numbers mean, in one place: the measure rows (key,
label, unit, decimals), how a number is printed, how variants rank, the
summary, and the markdown tables in the layout of the first paper's Table 4
(measures as rows, original against enhanced as columns) and the second
paper's Tables 2 and 3 (models and what each holds).  ``tables.md`` and the
HTML report both read these."""

from __future__ import annotations

import math
import numbers
from typing import Any, Iterable, NamedTuple


class Row(NamedTuple):
    """A measure: its key in ``results.json``, its label, its unit (empty
    for a count of what the label names), its decimals, and the short name
    the summary uses."""

    key: str
    label: str
    unit: str
    digits: int
    short: str

    def title(self, unit: str | None = None) -> str:
        """The label with its unit, ``unit`` where the table chose one."""
        u = self.unit if unit is None else unit
        return f"{self.label} ({u})" if u else self.label


ROWS = (
    Row("images", "Images", "", 0, "images"),
    Row("keypoints", "Keypoints per image", "", 0, "keypoints"),
    Row("matches", "Verified matches", "", 0, "matches"),
    Row("models", "Separate models", "", 0, "separate models"),
    Row("registered", "Registered images (largest model)", "", 0, "registered images"),
    Row("points3D", "3D points", "", 0, "3D points"),
    Row("observations", "Tie points (observations)", "", 0, "tie points"),
    Row("track_length", "Mean track length", "images per point", 2, "track length"),
    Row("reprojection_error", "Mean reprojection error", "px", 3, "reprojection error"),
)
POSE_ROWS = (
    Row("position_median_pct", "Camera position error, median", "% of camera spread", 2, "camera position error"),
    Row("rotation_median_deg", "Camera rotation error, median", "°", 3, "camera rotation error"),
)
#: Check and control errors, in the GCP file's units (metres); the unit
#: printed is chosen per table by :func:`length_unit`.
ACCURACY_ROWS = (
    Row("rmse_xy", "Check point RMSE XY", "m", 3, "check point RMSE XY"),
    Row("rmse_z", "Check point RMSE Z", "m", 3, "check point RMSE Z"),
    Row("control_rmse_xy", "Control residual RMSE XY", "m", 3, "control residual XY"),
    Row("control_rmse_z", "Control residual RMSE Z", "m", 3, "control residual Z"),
)
DSM_ROW = Row("dsm_resolution_cm", "DSM cell size", "cm", 1, "DSM cell")
DENSE_ROWS = (
    Row("dense_points", "Dense points", "", 0, "dense points"),
    Row("mesh_vertices", "Poisson mesh vertices", "", 0, "mesh vertices"),
    Row("mesh_faces", "Poisson mesh faces", "", 0, "mesh faces"),
    Row("dense_seconds", "Dense stage time", "s", 1, "dense time"),
)
RUN_ROWS = (
    Row("peak_threshold", "SIFT peak threshold", "", 5, "SIFT peak threshold"),
    Row("colmap_seconds", "COLMAP time", "s", 1, "COLMAP time"),
)
#: The image quality means (first paper's Tables 2 and 3), on 8-bit grey levels.
QUALITY_ROWS = (
    Row("entropy", "E", "bits", 3, "entropy"),
    Row("sd", "SD", "grey levels", 3, "standard deviation"),
    Row("psnr", "PSNR", "dB", 3, "PSNR"),
    Row("ambe", "AMBE", "grey levels", 3, "AMBE"),
    Row("fuzziness", "γ", "", 3, "fuzziness"),
    Row("colorfulness", "CM", "", 3, "colourfulness"),
    Row("cef", "CEF", "", 3, "CEF"),
    Row("edge_count", "Sobel edges", "pixels per image", 0, "Sobel edges"),
)
#: Said wherever Sobel edge counts are shown.
EDGE_NOTE = "amplified noise counts as edges too, so more is not always better"
#: The measures :func:`summarise` names a winner for, by the row that labels each.
WINNER_ROWS = {r.key: r for r in ROWS + DENSE_ROWS} | {"check_rmse_xy": ACCURACY_ROWS[0],
                                                       "position_error": POSE_ROWS[0]}


def finite(x: Any) -> bool:
    """A real number that is neither infinite nor NaN (a bool is no number here)."""
    if isinstance(x, bool) or not isinstance(x, numbers.Real):
        return False
    return isinstance(x, numbers.Integral) or math.isfinite(x)


def number(value: Any, digits: int = 0, spread: Any = None) -> str:
    """A measure as printed everywhere: thousands separated, ``digits``
    decimals (one where a count under 100 is a mean, not a whole number),
    "± spread" where there is a spread, "n/a" where there is no finite
    value, and "inf" as ∞."""
    if value in ("inf", "-inf"):
        return value.replace("inf", "∞")
    if not finite(value):
        return "n/a"
    d = 1 if digits == 0 and value != int(value) and abs(value) < 100 else digits
    s = f"{value:,.{d}f}"
    if finite(spread) and spread:
        s += f" ± {spread:,.{max(d, 1)}f}"
    return s


def spread_of(v: dict[str, Any], key: str) -> Any:
    """The standard deviation of a measure over the variant's repeats, None with one repeat."""
    return v.get("spread", {}).get(key) if len(v.get("repeats", [])) > 1 else None


def length_unit(values: Iterable[Any]) -> tuple[str, float, int]:
    """One unit for a table of lengths given in metres: (unit, factor from
    metres, decimals); cm when every finite value is under a metre, else m."""
    top = max((abs(v) for v in values if finite(v)), default=0.0)
    return ("cm", 100.0, 1) if top < 1.0 else ("m", 1.0, 2)


def accuracy_unit(variants: list[dict[str, Any]]) -> tuple[str, float, int]:
    """The length unit of an experiment's check point tables: every RMSE and
    every point's error decides it."""
    vals = []
    for v in variants:
        a = v.get("accuracy") or {}
        if "error" not in a:
            vals += [a.get(r.key) for r in ACCURACY_ROWS]
            vals += [p.get(k) for p in a.get("check", []) for k in ("e_xy", "e_z")]
    return length_unit(vals)


def rank_key(v: dict[str, Any]) -> tuple:
    """How variants rank where one must be best (the control of a sweep, the
    best enhancement, whether the control beats it): most registered images,
    then most 3D points, then fewest separate models."""
    return (v["registered"], v["points3D"], -v["models"])


def pick_control(results: list[dict[str, Any]]) -> str | None:
    """The best member of the threshold sweep by :func:`rank_key` becomes
    the control."""
    sweep = [r for r in results if r["kind"] == "sweep"]
    if not sweep:
        return None
    best = max(sweep, key=rank_key)
    best["kind"] = "control"
    return best["name"]


def control_holds(results: list[dict[str, Any]], control: str | None) -> bool | None:
    """Whether the threshold control ranks as high as the best enhancement
    or higher (None without a control or an enhancement)."""
    enh = [r for r in results if r["kind"] == "enhanced"]
    ctrl = next((r for r in results if r["name"] == control), None)
    if not enh or ctrl is None:
        return None
    return rank_key(ctrl) >= rank_key(max(enh, key=rank_key))


def _all_tie(names: list[str], variants: list[dict[str, Any]]) -> bool:
    """Whether every variant but the references shares the best value."""
    return len(names) > 1 and set(names) >= {v["name"] for v in variants if v["kind"] != "reference"}


def winner_text(names: list[str], variants: list[dict[str, Any]]) -> str:
    """The best of a measure as said: one name, or a tie."""
    if _all_tie(names, variants):
        return "tie: all variants"
    return ("tie: " if len(names) > 1 else "") + ", ".join(names)


def marked(names: list[str], variants: list[dict[str, Any]]) -> list[str]:
    """The variants to mark best of a measure: none when all of them tie."""
    return [] if _all_tie(names, variants) else names


def summarise(results: list[dict[str, Any]], control: str | None) -> dict[str, Any]:
    """Which variant won each measure (references excluded), and a plain
    sentence on whether the enhancements beat the threshold control."""
    cands = [r for r in results if r["kind"] != "reference"]
    wins = {}
    for k, better in (("registered", max), ("points3D", max), ("observations", max),
                      ("track_length", max), ("reprojection_error", min)):
        vals = [r for r in cands if finite(r[k]) and r["registered"] > 0]
        if vals:
            top = better(r[k] for r in vals)
            wins[k] = [r["name"] for r in vals if r[k] == top]
    dense = [r for r in cands if r.get("dense_points")]
    if dense:
        top = max(r["dense_points"] for r in dense)
        wins["dense_points"] = [r["name"] for r in dense if r["dense_points"] == top]
    geo = [r for r in cands if finite((r.get("accuracy") or {}).get("rmse_xy"))]
    if geo:
        top = min(r["accuracy"]["rmse_xy"] for r in geo)
        wins["check_rmse_xy"] = [r["name"] for r in geo if r["accuracy"]["rmse_xy"] == top]
    posed = [r for r in cands if finite((r.get("pose") or {}).get("position_median"))]
    if posed:
        top = min(r["pose"]["position_median"] for r in posed)
        wins["position_error"] = [r["name"] for r in posed if r["pose"]["position_median"] == top]
    lines = []
    orig = next(r for r in results if r["kind"] == "original")
    enh = [r for r in results if r["kind"] == "enhanced"]
    ctrl = next((r for r in results if r["name"] == control), None)
    n = number
    v = verdict(results, control)
    if enh:
        best = max(enh, key=rank_key)
        lines.append(f"Best enhancement: {best['name']} registers {n(best['registered'])} of {n(best['images'])} "
                     f"images with {n(best['points3D'])} points, against {n(orig['registered'])} with "
                     f"{n(orig['points3D'])} for the original images.")
        if ctrl is not None and v is not None:
            lines.append(verdict_text(v, ctrl))
        if "dense_points" in best:
            top = max(enh, key=lambda r: r.get("dense_points", 0))
            text = f"Dense cloud: {top['name']} {n(top['dense_points'])} points, the original images " \
                   f"{n(orig.get('dense_points', 0))}"
            if ctrl is not None and "dense_points" in ctrl:
                text += f", the control {n(ctrl['dense_points'])}"
            lines.append(text + ".")
    return {"winners": wins, "text": " ".join(lines), "verdict": v}


def _per_seed(r: dict[str, Any], key: str) -> list[float]:
    """A variant's measure for each of its mapping seeds (its mean where the
    repeats are not recorded)."""
    vals = [x.get(key) for x in r.get("repeats") or [] if isinstance(x, dict)]
    vals = [float(x) for x in vals if finite(x)]
    return vals or ([float(r[key])] if finite(r.get(key)) else [])


def verdict(results: list[dict[str, Any]], control: str | None) -> dict[str, Any] | None:
    """Whether the best enhancement beats the threshold control, and how
    sure that is: on the deciding measure (registered images where the two
    register a different number, else 3D points), ``margin_pct``, the lead
    of the ``winner`` over the other (``against``) in % of the other's, and
    ``spread_pct``, the most either moved between its mapping seeds (the
    range of its ``seeds`` runs, in % of the same), and ``decided``: the
    lead is larger than that spread.  With one seed there is no spread:
    ``spread_pct`` and ``decided`` are None, and the verdict is from one
    seed.  None without an enhancement or a control."""
    enh = [r for r in results if r["kind"] == "enhanced"]
    ctrl = next((r for r in results if r["name"] == control), None)
    if not enh or ctrl is None:
        return None
    best = max(enh, key=rank_key)
    measure = "registered" if best["registered"] != ctrl["registered"] else "points3D"
    ahead, behind = (best, ctrl) if rank_key(best) > rank_key(ctrl) else (ctrl, best)
    seeds = min(len(_per_seed(best, measure)), len(_per_seed(ctrl, measure)))
    base = float(behind[measure])
    margin = 100.0 * (float(ahead[measure]) - base) / base if base > 0 else (math.inf if ahead[measure] else 0.0)
    spread = None
    if seeds > 1 and base > 0:
        spread = 100.0 * max(max(v) - min(v) for v in (_per_seed(best, measure), _per_seed(ctrl, measure))) / base
    return {"winner": ahead["name"], "against": behind["name"], "measure": measure, "margin_pct": margin,
            "spread_pct": spread, "seeds": seeds, "decided": None if spread is None else bool(margin > spread),
            "enhancement": best["name"], "control": ctrl["name"]}


def verdict_text(v: dict[str, Any], ctrl: dict[str, Any]) -> str:
    """The verdict in words: who beats whom by how much, against the
    seed-to-seed spread, or a tie where the lead is within it."""
    n = number
    what = "registered images" if v["measure"] == "registered" else "3D points"
    margin = "∞" if not finite(v["margin_pct"]) else f"{v['margin_pct']:+.1f} %"
    if v["spread_pct"] is None:
        how = f"by {margin} on {what}, from one seed (run with --repeats 3 to see whether it holds)"
    else:
        how = f"by {margin} on {what} (spread {v['spread_pct']:.1f} %, {v['seeds']} seeds)"
    said = f"The threshold control ({ctrl['name']}: the original images with a lower SIFT threshold)"
    if v["decided"] is False:
        return (f"{said} registers {n(ctrl['registered'])} images with {n(ctrl['points3D'])} points: the enhancement "
                f"ties with it ({v['winner']} leads {how}, within the spread of the mapping seeds).")
    if v["winner"] == v["enhancement"]:
        return (f"{said} registers {n(ctrl['registered'])} images with {n(ctrl['points3D'])} points: the enhancement "
                f"beats it {how}.")
    return (f"{said} did as well or better: {n(ctrl['registered'])} images, {n(ctrl['points3D'])} points, ahead "
            f"{how}. On this set the enhancement does not earn its keep.")


def _label(r: dict[str, Any]) -> str:
    return f"{r['name']} ({r['kind']})"


def _row(label: str, cells: Iterable[str]) -> str:
    return f"| {label} | " + " | ".join(cells) + " |"


def tables_markdown(doc: dict[str, Any]) -> str:
    vs = doc["variants"]
    head = "| Measure | " + " | ".join(_label(r) for r in vs) + " |"
    sep = "|---|" + "---:|" * len(vs)
    lines = ["# Reconstruction results", "", f"Images: `{doc['images']}`", "",
             "## Table 4 layout (first paper)", "", head, sep]
    for row in ROWS:
        lines.append(_row(row.title(), (number(r.get(row.key), row.digits, spread_of(r, row.key)) for r in vs)))
    if any(r.get("pose") for r in vs):
        for row in POSE_ROWS:
            lines.append(_row(row.title(), (number((r.get("pose") or {}).get(row.key), row.digits) for r in vs)))
    unit, scale, digits = accuracy_unit(vs)
    if any(r.get("accuracy") for r in vs):
        def acc(r: dict[str, Any], key: str, factor: float, decimals: int) -> str:
            a = r.get("accuracy") or {}
            v = a.get(key)
            return "failed" if "error" in a else number(v * factor if finite(v) else v, decimals)
        for row in ACCURACY_ROWS:
            lines.append(_row(row.title(unit), (acc(r, row.key, scale, digits) for r in vs)))
        lines.append(_row(DSM_ROW.title(), (acc(r, DSM_ROW.key, 1.0, DSM_ROW.digits) for r in vs)))
    if any("dense_points" in r for r in vs):
        for row in DENSE_ROWS:
            lines.append(_row(row.title(), (number(r.get(row.key), row.digits) for r in vs)))
    for row in RUN_ROWS:
        lines.append(_row(row.title(), (number(r[row.key], row.digits) for r in vs)))
    lines += ["", "## Models (second paper, Tables 2 and 3)", "",
              "| Variant | Model | Registered images | 3D points | Tie points | Reprojection error (px) |",
              "|---|---:|---:|---:|---:|---:|"]
    for r in vs:
        if not r["per_model"]:
            lines.append(f"| {r['name']} | none | 0 | 0 | 0 | n/a |")
        for i, m in enumerate(r["per_model"]):
            lines.append(f"| {r['name']} | {i} | {number(m['registered'])} | {number(m['points3D'])} | "
                         f"{number(m['observations'])} | {number(m['reprojection_error'], 3)} |")
    lines += ["", "## Summary", "", doc["summary"]["text"] or "No enhancement was run.", ""]
    for k, names in doc["summary"]["winners"].items():
        lines.append(f"- best {WINNER_ROWS[k].short}: {winner_text(names, vs)}")
    g = doc.get("gcp")
    if g:
        lines += ["", "## Check points", "",
                  f"Ground control `{g['file']}` ({number(g['targets'])} targets): control {', '.join(g['control'])}; "
                  f"check {', '.join(g['check']) or 'none'} ({g['split']}). Errors in {unit}."
                  + ("" if g["z_meaningful"] else " Every target Z in the file is the same, so only XY accuracy "
                     "means anything here."), ""]
        for r in vs:
            a = r.get("accuracy") or {}
            if "error" in a:
                lines.append(f"- {r['name']}: georeferencing failed: {a['error']}")
                continue
            pts = ", ".join(f"{c['name']} E_XY {number(c['e_xy'] * scale, digits)} "
                            f"E_Z {number(c['e_z'] * scale, digits)}" for c in a.get("check", []))
            bad = "; ".join(f"{u['name']}: {u['reason']}" for u in a.get("untriangulated", []))
            rej = ", ".join(a.get("rejected_control", []))
            lines.append(f"- {r['name']}: {pts or 'no check point triangulated'}"
                         + (f"; rejected control: {rej}" if rej else "") + (f"; not triangulated: {bad}" if bad else "")
                         + (f"; warning: {a['warning']}" if a.get("warning") else ""))
    unreg = [(r["name"], r["unregistered"]) for r in vs if r["unregistered"]]
    if unreg:
        lines += ["", "## Images the largest model did not register", ""]
        for name, files in unreg:
            lines.append(f"- {name}: {', '.join(files)}")
    t = doc["timing"]
    sec = {k: number(t.get(k, 0.0), 1) for k in ("wall_seconds", "busy_seconds", "colmap_seconds", "enhance_seconds",
                                                 "georeference_seconds", "dense_seconds", "other_seconds")}
    lines += ["", "## Where the time went", "",
              f"Wall time {sec['wall_seconds']} s on {t['jobs']} process(es) at once; of "
              f"{sec['busy_seconds']} s of work, COLMAP took {sec['colmap_seconds']} s, the enhancement "
              f"{sec['enhance_seconds']} s, georeferencing with DSM and orthophoto {sec['georeference_seconds']} s, "
              + (f"the dense stage {sec['dense_seconds']} s, " if t.get("dense_seconds") else "")
              + f"and everything else (I/O, statistics, PLY, JSON) "
              f"{sec['other_seconds']} s ({number(100 * t['other_fraction'], 1)} %).", ""]
    gps = [r for r in vs if (r.get("georeference") or {}).get("method") == "gps"]
    if gps:
        lines += ["## Georeferenced to GPS", "",
                  "No ground control: each model's cameras were fitted to the GPS in their EXIF. The GPS RMSE is "
                  "a fit residual (metres), not accuracy.", ""]
        for r in gps:
            g = r["georeference"]
            lines.append(f"- {r['name']}: " + (f"failed: {g['error']}" if "error" in g else
                         f"{g.get('crs')}, GPS RMSE {number(g.get('gps_rmse'), 2)} m over {g.get('gps_inliers')} of "
                         f"{g.get('gps_images')} cameras, DEM {number(g.get('dsm_resolution_cm'), 1)} cm/px"))
        lines.append("")
    if doc.get("tune"):
        lines += tune_markdown(doc["tune"], doc.get("tune_check"))
    return "\n".join(lines)


#: ``tiepoint tune``'s gate: a candidate's verified matches must join this share of the sample images
#: that the best one's join (:func:`tiepoint.experiment.tune.rank`)
TUNE_GATE = 0.5
#: how ``tune`` ranks, in words, for every table and page that shows a ranking
TUNE_RANKED_BY = (f"those whose verified matches join at least {100 * TUNE_GATE:.0f} % of the sample images the best "
                  "one's join (per patch), by the tracks their verified matches chain per sample image (features "
                  "matched across images: the candidates for 3D points), then the rest")
#: how tunes before TUNE_VERSION 7 ranked (a workspace made then still reads)
TUNE_RANKED_BY_6 = (f"those that register at least {100 * TUNE_GATE:.0f} % of the images the best one registers in "
                    "the sample, by the keypoints they detect per sample image, then the rest")


class TuneColumn(NamedTuple):
    """A column of a tune ranking: its title, its key in a ranking row, its
    decimals (None: a SIFT threshold, five significant digits)."""

    title: str
    key: str
    digits: int | None = 0

    def text(self, row: dict[str, Any]) -> str:
        v = row.get(self.key)
        if v is None:  # a ranking of an earlier version, without the measure
            return "–"
        return f"{v:.5g}" if self.digits is None and finite(v) else number(v, self.digits or 0)


#: the columns of a tune ranking after its rank and candidate, for the command line, tables.md and the report
TUNE_COLUMNS = (TuneColumn("SIFT threshold", "peak_threshold", None), TuneColumn("Sample: joined", "connected"),
                TuneColumn("Sample: keypoints", "keypoints"), TuneColumn("Sample: tracks", "tracks", 1),
                TuneColumn("Score", "score", 3))


def tune_sample(tuned: dict[str, Any]) -> str:
    """The tune's sample and time, in one sentence."""
    s = tuned["sample"]
    n = len(s["patches"])
    how = ("the whole set" if s["how"] == "all" else
           f"{s['how']}: {n} {'patch' if n == 1 else 'patches'} of overlapping images")
    px = f", read at up to {s['image_size']} px" if s.get("image_size") else ""
    win = s.get("window")
    px += (f", features in a centred window of {100 * win:.0f} % of their width and height"
           if isinstance(win, (int, float)) and win < 1 else "")
    ranked_by = tuned.get("ranked_by")
    if not isinstance(ranked_by, str):
        v = tuned.get("version")
        ranked_by = TUNE_RANKED_BY if isinstance(v, int) and v >= 7 else TUNE_RANKED_BY_6
    return (f"Sample: {len(s['images'])} of {s['of']} images ({how}, {s['pairs']} pairs{px}), "
            f"{tuned['seconds']:.0f} s. Ranked: {ranked_by}.")


def tune_warnings(tuned: dict[str, Any]) -> list[str]:
    """The tune's warnings (:func:`tiepoint.experiment.tune.near_limit`):
    only text, whatever a hand-edited file holds."""
    ws = tuned.get("warnings")
    return [w for w in ws if isinstance(w, str)] if isinstance(ws, list) else []


def tune_full_ranks(check: dict[str, Any] | None) -> dict[str, int]:
    """Each fully run candidate's rank among the full runs."""
    return {n: i + 1 for i, n in enumerate((check or {}).get("full_order", []))}


def tune_table(tuned: dict[str, Any], check: dict[str, Any] | None = None) -> list[str]:
    """The tune's ranking as a Markdown table; with ``check`` (from ``compare
    --auto``) each full run's rank beside it."""
    full = tune_full_ranks(check)
    heads = ["Tune rank", "Candidate"] + [c.title for c in TUNE_COLUMNS] + (["Full run: rank"] if check else [])
    lines = ["| " + " | ".join(heads) + " |", "|" + "|".join("---:" if h != "Candidate" else "---" for h in heads) + "|"]
    for i, r in enumerate(tuned["ranking"], 1):
        cells = ([str(i), r["name"].replace("|", "\\|")] + [c.text(r) for c in TUNE_COLUMNS]
                 + ([str(full.get(r["name"], ""))] if check else []))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def tune_verdict(check: dict[str, Any]) -> str:
    """How the full runs bore the tune's ranking out, in one sentence."""
    rho = check.get("spearman")
    return (f"Choice: {check['choice']}; best of the full runs: {check['best']}"
            + (f"; the choice came {check['choice_full_rank']} of {len(tune_full_ranks(check))} in full"
               if check.get("choice_full_rank") else "")
            + (f"; rank correlation (Spearman) of the full runs with the tune's order: {rho:.2f}"
               if isinstance(rho, (int, float)) and math.isfinite(rho) else "") + ".")


def tune_markdown(tuned: dict[str, Any], check: dict[str, Any] | None = None) -> list[str]:
    """The tune's ranking on its sample, and how the full runs bore it out."""
    lines = ["## Tune: the automatic choice", "", tune_sample(tuned) + " The score predicts registered images and "
             "sparse 3D points of the full run, not dense points.", ""] + tune_table(tuned, check)
    for w in tune_warnings(tuned):
        lines += ["", f"Warning: {w}."]
    if check:
        lines += ["", tune_verdict(check), ""]
    return lines


#: how each detector option of a candidate is said, with COLMAP's own name for it
DETECTOR_WORDS = {"first_octave": "first octave {} (COLMAP's sift first_octave)",
                  "dsp": "DSP-SIFT (COLMAP's sift domain_size_pooling)",
                  "max_image_size": "images read at up to {} px (COLMAP's max_image_size)"}


def detector_text(detector: dict[str, Any]) -> str:
    """A candidate's detector options in words ("" for the run's own)."""
    said = []
    for k, v in sorted((detector or {}).items()):
        if k == "dsp" and not v:
            continue
        said.append(DETECTOR_WORDS.get(k, k + " {}").format(v))
    return ", ".join(said)


def tune_choice(choice: dict[str, Any]) -> str:
    """The tune's choice in one line: what to run, with COLMAP's names for the detector's options."""
    det = detector_text(choice.get("detector") or {})
    return (f"choice: {choice['name']}" + (f" ({choice['pipeline']})" if choice["pipeline"] else
                                           " (the images as they are)")
            + f"; SIFT peak threshold {choice['peak_threshold']:.5g} (COLMAP's sift peak_threshold; its default is "
              "0.00667)" + (f"; {det}" if det else ""))
