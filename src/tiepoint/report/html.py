"""``report.html``: what a photogrammetrist looks at, in one offline file.

Built from a workspace's ``results.json`` (the numbers are those, to the
digit: each table cell carries the exact value in ``data-value``) and the
files the experiment left (images, models).  Every figure is a PNG or JPEG
embedded as a data URI; no script, font or style is fetched at view time.

``results.json`` is untrusted input: it is checked up front
(:func:`.schema.load_results`), every value from it is escaped, the page's
policy lets only its own script and style run (by hash), and the report
reads no file the document names outside the workspace, or outside the
images folder for the sample images.
"""

from __future__ import annotations

import base64
import hashlib
import html
import json
import time
from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np
import pycolmap

from ..experiment.results import (ACCURACY_ROWS, DENSE_ROWS, DSM_ROW, EDGE_NOTE, POSE_ROWS, QUALITY_ROWS, ROWS, RUN_ROWS,
                                  TUNE_COLUMNS, WINNER_ROWS, Row, accuracy_unit, control_holds, finite, marked, number,
                                  spread_of, summarise, tune_full_ranks, tune_sample, tune_verdict, tune_warnings,
                                  winner_text)
from ..io.colmap_arrays import load_points
from ..io.files import write_atomic
from ..io.images import IMAGE_SUFFIXES, ImageError, read_image
from ..methods.colour import grey8
from ..metrics import sobel_edges
from ..sfm.reconstruct import read_model
from ..experiment.workspace import Workspace
from . import plots
from .schema import inside, load_results

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,Helvetica,Arial,sans-serif;margin:24px auto;max-width:1200px;
color:#111827;padding:0 16px}
h1{font-size:1.6em;margin-bottom:0}h2{margin-top:2em;border-bottom:1px solid #e5e7eb;padding-bottom:4px}
.sub{color:#6b7280;margin-top:4px}.summary{background:#eff6ff;border-left:4px solid #2563eb;padding:12px 16px}
.warn{background:#fffbeb;border-left:4px solid #d97706;padding:12px 16px}
table{border-collapse:collapse;margin:8px 0;font-size:13px}th,td{border:1px solid #e5e7eb;padding:3px 7px}
th{background:#f9fafb;text-align:left}td.n{text-align:right;font-variant-numeric:tabular-nums}
td.ok{background:#dcfce7}td.no{background:#fee2e2}.figs{display:flex;flex-wrap:wrap;gap:12px}
figure{margin:0}figcaption{font-size:12px;color:#4b5563}img{max-width:100%}
code,pre{background:#f3f4f6;padding:2px 4px;font-size:12px}pre{padding:8px;overflow-x:auto;white-space:pre-wrap}
.best{font-weight:700}
"""
# Records, for tests and the curious, how many images loaded and any blocked request or script.
# In the head, so that it listens before anything in the body could be blocked.
CHECK_JS = """var tpBlocked=0;document.addEventListener('securitypolicyviolation',function(){tpBlocked++;
if(document.body)document.body.setAttribute('data-blocked',tpBlocked);});
window.addEventListener('load',function(){var im=document.images,ok=0;
for(var i=0;i<im.length;i++){if(im[i].complete&&im[i].naturalWidth>0)ok++;}
document.body.setAttribute('data-images-loaded',ok+'/'+im.length);
document.body.setAttribute('data-blocked',tpBlocked);});"""
CHECK_SCRIPT = f"<script>{CHECK_JS}</script>"


def _sha256(text: str) -> str:
    return "'sha256-" + base64.b64encode(hashlib.sha256(text.encode()).digest()).decode() + "'"


# The page may load nothing but its own data URIs, and run no script and apply no style sheet but its
# own, named by hash (so nothing injected runs, even where escaping were missed): the browser enforces it.
CSP = (f"default-src 'none'; img-src data:; style-src {_sha256(CSS)}; script-src {_sha256(CHECK_JS)}; "
       "base-uri 'none'; form-action 'none'")


def _esc(x: Any) -> str:
    return html.escape(str(x))


def _uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode()}"


def _img(data: bytes, mime: str, alt: str, width: int | None = None) -> str:
    w = f' width="{width}"' if width else ""
    return f'<img src="{_uri(data, mime)}" alt="{_esc(alt)}"{w}>'


def _note(text: str) -> str:
    return f"<p class='warn'>{_esc(text)}</p>"


def _thumb(pixels: np.ndarray, max_side: int = 420) -> bytes:
    a = pixels
    if a.dtype != np.uint8:
        a = (a.astype(np.float32) / (65535.0 if a.dtype == np.uint16 else 1.0 / 255.0)).clip(0, 255)
        a = (a * (255.0 if a.max() <= 1.0 else 1.0)).astype(np.uint8)
    if a.ndim == 3 and a.shape[2] == 4:
        a = a[..., :3]
    h, w = a.shape[:2]
    s = min(1.0, max_side / max(h, w))
    if s < 1:
        a = cv2.resize(a, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    return cv2.imencode(".jpg", a, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()


def _cell(value: Any, digits: int, best: bool = False, spread: Any = None, attrs: str = "",
          scale: float = 1.0) -> str:
    """A number cell: ``value`` printed (times ``scale``, a unit the table
    chose), the exact value as the file has it in ``data-value``."""
    exact = repr(value) if finite(value) else _esc(value) if value in ("inf", "-inf") else "null"
    cls = "n best" if best and finite(value) else "n"
    shown = number(value * scale if finite(value) else value, digits, spread)
    return f'<td {attrs}class="{cls}" data-value="{exact}">{_esc(shown)}</td>'


def _at(v: dict[str, Any], attr: str, key: str) -> str:
    return f'data-variant="{_esc(v["name"])}" data-{attr}="{_esc(key)}" '


def _reconstruction_table(vs: list[dict[str, Any]], winners: dict[str, list[str]]) -> str:
    rows = ["<table id='reconstruction'><tr><th>Measure</th>"
            + "".join(f"<th>{_esc(v['name'])}<br><small>{_esc(v['kind'])}</small></th>" for v in vs) + "</tr>"]

    def line(row: Row, values: list[Any], key: bool, best: Iterable[str] = (), spread: bool = False) -> str:
        cells = "".join(_cell(x, row.digits, v["name"] in best, spread_of(v, row.key) if spread else None,
                              _at(v, "key", row.key) if key else "") for v, x in zip(vs, values))
        return f"<tr><th>{_esc(row.title())}</th>{cells}</tr>"

    for row in ROWS:
        rows.append(line(row, [v.get(row.key) for v in vs], True, marked(winners.get(row.key, []), vs), True))
    if any(v.get("pose") for v in vs):
        rows += [line(row, [(v.get("pose") or {}).get(row.key) for v in vs], False) for row in POSE_ROWS]
    if any("dense_points" in v for v in vs):
        rows += [line(row, [v.get(row.key) for v in vs], True,
                      marked(winners.get(row.key, []), vs) if row.key == "dense_points" else [])
                 for row in DENSE_ROWS]
    rows += [line(row, [v[row.key] for v in vs], False) for row in RUN_ROWS]
    rows.append("</table>")
    return "\n".join(rows)


def _quality_table(vs: list[dict[str, Any]]) -> str:
    rows = ["<table id='quality'><tr><th>Variant</th>"
            + "".join(f"<th>{_esc(r.label)}" + (f"<br><small>{_esc(r.unit)}</small>" if r.unit else "") + "</th>"
                      for r in QUALITY_ROWS) + "</tr>"]
    for v in vs:
        q = v.get("quality") or {}
        side = q.get("enhanced") or q.get("original")
        if not side:
            continue
        cells = "".join(_cell(q.get(r.key) if r.key in ("psnr", "ambe", "cef") else side.get(r.key), r.digits)
                        for r in QUALITY_ROWS)
        rows.append(f"<tr><th>{_esc(v['name'])}</th>{cells}</tr>")
    rows.append("</table>")
    return "\n".join(rows)


def _sample_name(doc: dict[str, Any]) -> tuple[str | None, list[str]]:
    """The image shown before and after (one the originals lost and an
    enhancement registered, else the middle one), and the listed names never
    read: those that lead outside the images folder or name no image file."""
    orig = next(v for v in doc["variants"] if v["kind"] == "original")
    names, refused = [], []
    for n in sorted(orig.get("keypoints_per_image") or {}):
        p = inside(str(Path(doc["images"]) / n), doc["images"])
        (names if p is not None and p.suffix.lower() in IMAGE_SUFFIXES else refused).append(n)
    if not names:
        return None, refused
    rescued = [n for n in names if n in orig["unregistered"]
               and any(n not in v["unregistered"] for v in doc["variants"] if v["kind"] == "enhanced")]
    return (rescued or names)[len(rescued or names) // 2], refused


def _method_samples(doc: dict[str, Any], root: Path, sample: str) -> str:
    try:
        before = read_image(Path(doc["images"]) / sample).pixels
    except (ImageError, OSError) as e:
        return _note(f"Sample image unreadable: {e}")
    g_before = grey8(before)
    e_before = sobel_edges(before)
    out = []
    for v in doc["variants"]:
        if v["kind"] != "enhanced":
            continue
        folder = inside(v["paths"]["images"], root)
        if folder is None:
            out.append(_note(f"{v['name']}: its images folder {v['paths']['images']} is outside the workspace; "
                             "not shown."))
            continue
        path = inside(str(folder / sample), folder)
        if path is None:
            continue
        try:
            after = read_image(path).pixels
        except (ImageError, OSError):
            continue
        e_after = sobel_edges(after)
        out.append(f"<h3>{_esc(v['name'])}</h3><p><code>{_esc(v['pipeline'])}</code></p><div class='figs'>"
                   f"<figure>{_img(_thumb(before), 'image/jpeg', 'before')}<figcaption>before: {_esc(sample)}"
                   f"</figcaption></figure>"
                   f"<figure>{_img(_thumb(after), 'image/jpeg', 'after')}<figcaption>after</figcaption></figure>"
                   f"<figure>{_img(plots.histograms(g_before, grey8(after)), 'image/png', 'histograms')}"
                   f"<figcaption>luminance histograms</figcaption></figure></div><div class='figs'>"
                   f"<figure>{_img(_thumb((e_before * 255).astype(np.uint8)), 'image/jpeg', 'edges before')}"
                   f"<figcaption>Sobel edges before: {number(int(e_before.sum()))} pixels</figcaption></figure>"
                   f"<figure>{_img(_thumb((e_after * 255).astype(np.uint8)), 'image/jpeg', 'edges after')}"
                   f"<figcaption>Sobel edges after: {number(int(e_after.sum()))} pixels ({EDGE_NOTE})"
                   f"</figcaption></figure></div>")
    return "\n".join(out)


def _per_image_table(vs: list[dict[str, Any]]) -> str:
    names = sorted(next(v for v in vs if v["kind"] == "original").get("keypoints_per_image") or {})
    rows = ["<table id='per-image'><tr><th>Image</th>"
            + "".join(f"<th>{_esc(v['name'])}</th>" for v in vs) + "</tr>"]
    for n in names:
        cells = []
        for v in vs:
            k = (v.get("keypoints_per_image") or {}).get(n)
            if k is None:
                cells.append("<td></td>")
                continue
            reg = n not in v["unregistered"] and v["registered"]
            cells.append(f"<td class='n {'ok' if reg else 'no'}' title='{'registered' if reg else 'not registered'}'>"
                         f"{number(k)}</td>")
        rows.append(f"<tr><th>{_esc(n)}</th>{''.join(cells)}</tr>")
    rows.append("</table>")
    return "\n".join(rows)


def _camera_centres(rec: pycolmap.Reconstruction) -> np.ndarray:
    """Registered camera centres (N x 3) by image name, the same order in every variant."""
    ids = sorted(rec.reg_image_ids(), key=lambda i: rec.image(i).name)
    return np.array([rec.image(i).projection_center() for i in ids]).reshape(-1, 3)


def _model(v: dict[str, Any], root: Path | None) -> pycolmap.Reconstruction | str:
    """The variant's largest model of its first repeat, or why there is none
    to show (its folder outside the workspace ``root``, missing, unreadable)."""
    models = v["paths"]["models"]
    if not models:
        return "no model"
    folder = inside(models[0], root) if root is not None else Path(models[0])
    if folder is None:
        return f"model folder {models[0]} is outside the workspace; not shown"
    d = folder / "0"
    if not any((d / f"points3D.{ext}").is_file() for ext in ("bin", "txt")):
        return "no model"
    try:
        return read_model(d)
    except Exception as e:  # whatever the C++ reader throws: the rest of the report stands
        return f"model unreadable ({e})"


def _clouds(vs: list[dict[str, Any]], root: Path) -> str:
    out = ["<div class='figs'>"]
    for v in vs:
        if v["kind"] == "sweep" or not v["paths"]["models"]:
            continue
        rec = _model(v, root)
        if isinstance(rec, str):
            out.append(f"<figure><p>{_esc(v['name'])}: {_esc(rec)}</p></figure>")
            continue
        pts = list(rec.points3D.values())
        xyz = np.array([p.xyz for p in pts]) if pts else np.zeros((0, 3))
        rgb = np.array([p.color for p in pts], float) if pts else np.zeros((0, 3))
        cams = _camera_centres(rec)
        out.append(f"<figure>{_img(plots.cloud_views(xyz, rgb, cams, v['name']), 'image/png', v['name'])}"
                   f"<figcaption>{_esc(v['name'])}: {number(len(pts))} points, {number(len(cams))} cameras"
                   "</figcaption></figure>")
    out.append("</div>")
    return "\n".join(out)


def dense_figure(doc: dict[str, Any], workspace: str | Path | None = None) -> bytes | None:
    """Top views of every variant's dense cloud (colours as fused), or None
    when no variant has one.  With a ``workspace``, a cloud or model outside
    it is not read (the report passes its own; without one the document is
    trusted, as one this process has just made)."""
    root = Path(workspace) if workspace is not None else None
    clouds = []
    for v in doc["variants"]:
        if "dense_points" not in v:
            continue
        ply = v["paths"].get("dense_cloud")
        path = (inside(ply, root) if root is not None else Path(ply)) if ply else None
        if path is None or not path.is_file():
            why = ("no model" if not v.get("registered") else "cloud outside the workspace" if ply and path is None
                   else "no cloud")
            clouds.append((f"{v['name']}: {why}", np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))))
            continue
        xyz, rgb = load_points(path, colours=True)
        rec = _model(v, root)
        cams = _camera_centres(rec) if not isinstance(rec, str) else np.zeros((0, 3))
        clouds.append((f"{v['name']}: {number(len(xyz))} points", xyz, rgb, cams))
    return plots.cloud_tops(clouds) if any(len(c[1]) for c in clouds) else None


def _truth(g: dict[str, Any]) -> dict[str, Any]:
    """Surveyed target positions by name from the GCP file, or {} when it
    is gone, unreadable or no regular file."""
    from ..geo.gcp import GcpError, parse_gcp

    try:
        if not Path(g["file"]).is_file():  # a device or a pipe could be read forever
            return {}
        return {n: t.xyz for n, t in parse_gcp(g["file"]).targets.items()}
    except (GcpError, OSError, ValueError):
        return {}


def _raster(path: Path, label: str) -> tuple[bytes, str]:
    """A DSM (with its colour scale) or orthophoto thumbnail, and its cell size."""
    import rasterio

    with rasterio.open(path) as src:
        cell = abs(float(src.res[0]))
        thumb = (plots.raster_thumb(src.read(1), src.nodata, cell) if label == "DSM"
                 else plots.raster_thumb(np.moveaxis(src.read(), 0, 2)))
    return thumb, f"cell {number(cell * 100, 1)} cm"


def _accuracy(doc: dict[str, Any], root: Path) -> str:
    g = doc["gcp"]
    vs = [v for v in doc["variants"] if v.get("accuracy")]
    truth = _truth(g)
    length = accuracy_unit(vs)
    unit, scale, digits = length
    out = [f"<p>Ground control <code>{_esc(g['file'])}</code>, {_esc(number(g['targets']))} targets; control: "
           f"{_esc(', '.join(g['control']))}; check: {_esc(', '.join(g['check']) or 'none')} ({_esc(g['split'])}). "
           "Control residuals are fit residuals; only the check points measure accuracy. "
           f"Errors in {unit}.</p>"]
    if not g["z_meaningful"]:
        out.append("<p class='warn'>Every target Z in the file is the same: only XY accuracy means anything "
                   "here, and the Z figures are shown for completeness.</p>")
    rows = ["<table id='accuracy'><tr><th>Variant</th>"
            + "".join(f"<th>{_esc(r.title(unit))}</th>" for r in ACCURACY_ROWS)
            + f"<th>{_esc(DSM_ROW.title())}</th><th>Not triangulated</th></tr>"]
    for v in vs:
        a = v["accuracy"]
        if "error" in a:
            rows.append(f"<tr><th>{_esc(v['name'])}</th><td colspan='6'>{_esc(a['error'])}</td></tr>")
            continue
        cells = "".join(_cell(a.get(r.key), digits, attrs=_at(v, "acc", r.key), scale=scale) for r in ACCURACY_ROWS)
        cells += _cell(a.get(DSM_ROW.key), DSM_ROW.digits, attrs=_at(v, "acc", DSM_ROW.key))
        miss = "; ".join(f"{u['name']}: {u['reason']}" for u in a.get("untriangulated", []))
        rows.append(f"<tr><th>{_esc(v['name'])}</th>{cells}<td>{_esc(miss)}</td></tr>")
    rows.append("</table>")
    out.append("\n".join(rows))
    out += [f"<p class='warn'>{_esc(v['name'])}: {_esc(v['accuracy']['warning'])}.</p>"
            for v in vs if v["accuracy"].get("warning")]
    figs = []
    for v in vs:
        a = v["accuracy"]
        if "error" in a:
            continue
        figs.append("<div class='figs'>")
        named = [p["name"] for p in a.get("check", []) + a.get("control", [])]
        if truth and all(n in truth for n in named):
            chart = plots.error_vectors(a.get("check", []), truth, v["name"], a.get("control"), length)
            figs.append(f"<figure>{_img(chart, 'image/png', 'errors')}"
                        f"<figcaption>{_esc(v['name'])}: check point errors ({_esc(unit)})</figcaption></figure>")
        elif truth:
            figs.append(_note(f"{v['name']}: targets missing from {g['file']}; no error chart."))
        figs += _raster_figures(v, a, root)
        figs.append("</div>")
    out.append("\n".join(figs))
    return "\n".join(out)


def _raster_figures(v: dict[str, Any], rec: dict[str, Any], root: Path) -> list[str]:
    """Thumbnails of a variant's DSM and orthophoto (paths in ``rec``),
    only from inside the workspace."""
    figs = []
    for key, label in (("dsm", "DSM"), ("orthophoto", "orthophoto")):
        if not rec.get(key):
            continue
        path = inside(rec[key], root)
        if path is None:
            figs.append(_note(f"{v['name']}: {label} {rec[key]} is outside the workspace; not shown."))
            continue
        if not path.is_file():
            continue
        try:
            thumb, cell = _raster(path, label)
        except Exception as e:  # rasterio's errors, a broken file: the rest of the report stands
            figs.append(_note(f"{v['name']}: {label} {rec[key]} unreadable ({e})."))
            continue
        figs.append(f"<figure>{_img(thumb, 'image/png', label)}<figcaption>{_esc(v['name'])}: {label}, "
                    f"{cell}</figcaption></figure>")
    return figs


def _gps(doc: dict[str, Any], root: Path) -> str:
    """Variants georeferenced to the EXIF GPS of their images: the fit, each
    camera's residual against its fix, DSM and orthophoto."""
    vs = [v for v in doc["variants"] if (v.get("georeference") or {}).get("method") == "gps"]
    out = ["<p>Without ground control, each model's camera centres were fitted to the GPS positions in their "
           "images' EXIF by a robust similarity, in the CRS named below. The GPS RMSE is how far the fitted "
           "cameras lie from their fixes: a fit residual, not accuracy (a GPS bias moves the whole block "
           "unseen). Metres.</p>",
           "<table id='gps'><tr><th>Variant</th><th>CRS</th><th>GPS RMSE (m)</th><th>Cameras with GPS</th>"
           "<th>Fixes within the fit</th><th>DEM (cm/px)</th></tr>"]
    for v in vs:
        g = v["georeference"]
        if "error" in g:
            out.append(f"<tr><th>{_esc(v['name'])}</th><td colspan='5'>{_esc(g['error'])}</td></tr>")
            continue
        out.append(f"<tr><th>{_esc(v['name'])}</th><td>{_esc(g.get('crs', ''))}</td>{_cell(g.get('gps_rmse'), 2)}"
                   f"{_cell(g.get('gps_images'), 0)}{_cell(g.get('gps_inliers'), 0)}"
                   f"{_cell(g.get('dsm_resolution_cm'), 1)}</tr>")
    out.append("</table>")
    figs = []
    for v in vs:
        g = v["georeference"]
        res = [r for r in g.get("gps_residuals", []) if isinstance(r, dict) and "gps" in r]
        if "error" in g or not res:
            continue
        truth = {r["name"]: r["gps"] for r in res}
        chart = plots.error_vectors(res, truth, v["name"], None, ("m", 1.0, 2), what="camera")
        figs += ["<div class='figs'>", f"<figure>{_img(chart, 'image/png', 'camera residuals')}<figcaption>"
                 f"{_esc(v['name'])}: camera centres against their GPS fixes (m)</figcaption></figure>",
                 *_raster_figures(v, g, root), "</div>"]
    out.append("\n".join(figs))
    return "\n".join(out)


def _tune_section(tuned: dict[str, Any], check: dict[str, Any] | None) -> str:
    """The tune's ranking on its sample beside the full runs' ranks (the
    columns of :data:`results.TUNE_COLUMNS`)."""
    full = tune_full_ranks(check)
    out = [f"<p>tiepoint tune ranked {len(tuned['ranking'])} candidates. {_esc(tune_sample(tuned))} The score "
           "predicts the sparse reconstruction of the full run, not dense points. The full runs are the original, "
           "the best candidates and the threshold control.</p>",
           "<table id='tune'><tr><th>Tune rank</th><th>Candidate</th>"
           + "".join(f"<th>{_esc(c.title)}</th>" for c in TUNE_COLUMNS) + "<th>Full run: rank</th></tr>"]
    for i, r in enumerate(tuned["ranking"], 1):
        cells = "".join(f"<td class='n' data-value=\"{repr(r.get(c.key)) if finite(r.get(c.key)) else 'null'}\">"
                        f"{_esc(c.text(r))}</td>" for c in TUNE_COLUMNS)
        out.append(f"<tr><td class='n'>{i}</td><th>{_esc(r['name'])}</th>{cells}"
                   f"<td class='n'>{full.get(r['name'], '')}</td></tr>")
    out.append("</table>")
    out += [f"<p class='warning'>Warning: {_esc(w)}.</p>" for w in tune_warnings(tuned)]
    if check:
        out.append(f"<p>{_esc(tune_verdict(check))}</p>")
    return "\n".join(out)


def build_report(workspace: str | Path) -> Path:
    """Write ``report.html`` into the workspace and return its path; a
    malformed ``results.json`` raises :class:`.schema.ReportError`."""
    t0 = time.perf_counter()
    ws = Workspace(workspace)
    doc = load_results(ws.results)
    vs = doc["variants"]
    summary = summarise(vs, doc.get("control"))  # said afresh from the variants (an old file's text may be stale)
    winners = summary["winners"]
    enhanced = [v for v in vs if v["kind"] == "enhanced"]
    parts = [f"<!doctype html><html lang='en'><head><meta charset='utf-8'>"
             f"<meta http-equiv='Content-Security-Policy' content=\"{CSP}\"><title>Tiepoint report</title>{CHECK_SCRIPT}"
             f"<style>{CSS}</style></head><body>",
             "<h1>Tiepoint: does the enhancement help Structure-from-Motion?</h1>",
             f"<p class='sub'>Images: <code>{_esc(doc['images'])}</code> · {len(vs)} variants · "
             f"Tiepoint {_esc(doc['tiepoint'])}, pycolmap {_esc(doc['versions']['pycolmap'])}</p>",
             "<h2>Summary</h2>", f"<div class='summary' id='summary'><p>{_esc(summary['text'])}</p><ul>"]
    for k, names in winners.items():
        if k in WINNER_ROWS:  # a hand-edited measure the report does not know is not shown
            parts.append(f"<li>Best {_esc(WINNER_ROWS[k].short)}: {_esc(winner_text(names, vs))}</li>")
    parts.append("</ul></div>")
    if control_holds(vs, doc.get("control")):
        parts.append(f"<p class='warn'>The threshold control <b>{_esc(doc['control'])}</b> (the original images "
                     "with a lower SIFT peak threshold) did as well as or better than every enhancement.</p>")
    if doc.get("tune"):
        parts += ["<h2>Tune: the automatic choice</h2>", _tune_section(doc["tune"], doc.get("tune_check"))]
    parts += ["<h2>Reconstruction</h2>",
              "<p>First paper's Table 4 and second paper's Tables 2 and 3: the largest model of each variant; "
              "± is the standard deviation over repeats. Bold: best of the non-reference variants (none where "
              "they all tie).</p>",
              _reconstruction_table(vs, winners),
              _img(plots.bar_charts(vs), "image/png", "bar charts")]
    parts += ["<h2>Image quality</h2>",
              "<p>Means over the images (first paper's Tables 2 and 3), on 8-bit grey levels: entropy E, SD, "
              "PSNR and AMBE against the original, linear index of fuzziness γ, colourfulness CM, colour "
              f"enhancement factor CEF, and Sobel edge pixels (second paper; {EDGE_NOTE}).</p>", _quality_table(vs)]
    sample, refused = _sample_name(doc)
    if refused:
        parts.append(_note(f"{len(refused)} listed image name(s) lead outside the images folder or name no image "
                           "file, and are not read: "
                           + ", ".join(ascii(n) for n in refused[:5]) + (" ..." if len(refused) > 5 else "")))
    if sample and enhanced:
        parts += ["<h2>Before and after</h2>", _method_samples(doc, ws.root, sample)]
    if doc.get("gcp"):
        parts += ["<h2>Check points, DSM and orthophoto</h2>", _accuracy(doc, ws.root)]
    elif any((v.get("georeference") or {}).get("method") == "gps" for v in vs):
        parts += ["<h2>Georeferenced to GPS: cameras, DSM and orthophoto</h2>", _gps(doc, ws.root)]
    parts += ["<h2>Per image</h2>", "<p>Keypoints per image; green: registered in the largest model, red: not. "
              "An image red under <i>original</i> and green under a method was rescued by it.</p>",
              _per_image_table(vs)]
    parts += ["<h2>Sparse clouds</h2>", "<p>Top and side views (principal axes of each model), colours from the "
              "original images, cameras as red triangles.</p>", _clouds(vs, ws.root)]
    dense = dense_figure(doc, ws.root)
    if dense is not None:
        parts += ["<h2>Dense clouds</h2>", "<p>Top views of each variant's fused cloud (principal axes of each "
                  "model), colours from the original images.</p>",
                  f"<figure>{_img(dense, 'image/png', 'dense clouds')}</figure>"]
    t = doc["timing"]
    elapsed = time.perf_counter() - t0
    parts += ["<h2>Where the time went</h2>",
              f"<p>Experiment wall time {number(t['wall_seconds'], 1)} s; COLMAP {number(t['colmap_seconds'], 1)} s "
              f"of {number(t['busy_seconds'], 1)} s of work; enhancement {number(t['enhance_seconds'], 1)} s; "
              f"everything else {number(t['other_seconds'], 1)} s. This report took {number(elapsed, 1)} s "
              f"({number(100 * elapsed / max(t['wall_seconds'], 1e-9), 1)} % of the experiment).</p>",
              "<h2>Reproduce</h2>", f"<pre>{_esc(doc.get('command') or '')}</pre>",
              f"<pre>{_esc(json.dumps(doc['options'], indent=1))}</pre>",
              f"<pre>{_esc(json.dumps(doc['versions'], indent=1))}</pre>",
              "</body></html>"]
    out = ws.report
    write_atomic(out, "\n".join(parts).encode("utf-8"))
    return out
