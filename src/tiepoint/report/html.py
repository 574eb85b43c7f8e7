"""``report.html``: what a photogrammetrist looks at, in one offline file.

Built from a workspace's ``results.json`` (the numbers are those, to the
digit: each table cell carries the exact value in ``data-value``) and the
files the experiment left (images, models).  Every figure is a PNG or JPEG
embedded as a data URI; no script, font or style is fetched at view time.
"""

from __future__ import annotations

import base64
import html
import json
import math
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap

from ..experiment.results import DENSE_ROWS
from ..io.colmap_arrays import load_points
from ..io.images import ImageError, read_image, write_atomic
from ..methods.colour import grey8
from ..metrics import sobel_edges
from ..sfm.workspace import Workspace, write_json
from . import plots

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

# The page may load nothing but its own data URIs: the browser enforces it.
CSP = ("default-src 'none'; img-src data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'")
# Records, for tests and the curious, how many images loaded and any blocked request.
CHECK_SCRIPT = """<script>var tpBlocked=0;document.addEventListener('securitypolicyviolation',function(){tpBlocked++;
document.body.setAttribute('data-blocked',tpBlocked);});
window.addEventListener('load',function(){var im=document.images,ok=0;
for(var i=0;i<im.length;i++){if(im[i].complete&&im[i].naturalWidth>0)ok++;}
document.body.setAttribute('data-images-loaded',ok+'/'+im.length);
document.body.setAttribute('data-blocked',tpBlocked);});</script>"""

MEASURES = (("images", "Images", 0), ("keypoints", "Keypoints per image", 0), ("matches", "Verified matches", 0),
            ("models", "Separate models", 0), ("registered", "Registered images", 0), ("points3D", "3D points", 0),
            ("observations", "Tie points", 0), ("track_length", "Mean track length", 2),
            ("reprojection_error", "Mean reprojection error (px)", 3))
QUALITY = (("entropy", "E"), ("sd", "SD"), ("psnr", "PSNR"), ("ambe", "AMBE"), ("fuzziness", "γ"),
           ("colorfulness", "CM"), ("cef", "CEF"), ("edge_count", "Sobel edges"))


def _esc(x: Any) -> str:
    return html.escape(str(x))


def _uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode()}"


def _img(data: bytes, mime: str, alt: str, width: int | None = None) -> str:
    w = f' width="{width}"' if width else ""
    return f'<img src="{_uri(data, mime)}" alt="{_esc(alt)}"{w}>'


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


def _cell(value: Any, digits: int, best: bool = False, spread: Any = None) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return '<td class="n" data-value="null">n/a</td>'
    if isinstance(value, str):
        return f'<td class="n" data-value="{_esc(value)}">{_esc(value)}</td>'
    text = f"{value:,.{digits}f}"
    if isinstance(spread, (int, float)) and spread and math.isfinite(spread):
        text += f" ± {spread:.{max(digits, 1)}f}"
    cls = "n best" if best else "n"
    return f'<td class="{cls}" data-value="{value!r}">{text}</td>'


def _reconstruction_table(vs: list[dict[str, Any]], winners: dict[str, list[str]]) -> str:
    rows = ["<table id='reconstruction'><tr><th>Measure</th>"
            + "".join(f"<th>{_esc(v['name'])}<br><small>{_esc(v['kind'])}</small></th>" for v in vs) + "</tr>"]
    for key, label, digits in MEASURES:
        cells = "".join(_cell(v.get(key), digits, v["name"] in winners.get(key, []),
                              v.get("spread", {}).get(key) if len(v.get("repeats", [])) > 1 else None)
                        .replace("<td ", f'<td data-variant="{_esc(v["name"])}" data-key="{key}" ', 1)
                        for v in vs)
        rows.append(f"<tr><th>{label}</th>{cells}</tr>")
    if any(v.get("pose") for v in vs):
        for key, label, digits in (("position_median_pct", "Camera position error, median (% of spread)", 2),
                                   ("rotation_median_deg", "Camera rotation error, median (°)", 3)):
            cells = "".join(_cell((v.get("pose") or {}).get(key), digits) for v in vs)
            rows.append(f"<tr><th>{label}</th>{cells}</tr>")
    if any("dense_points" in v for v in vs):
        for key, label, digits in DENSE_ROWS:
            cells = "".join(_cell(v.get(key), digits, key == "dense_points" and v["name"] in winners.get(key, []))
                            .replace("<td ", f'<td data-variant="{_esc(v["name"])}" data-key="{key}" ', 1)
                            for v in vs)
            rows.append(f"<tr><th>{label}</th>{cells}</tr>")
    rows.append("<tr><th>SIFT peak threshold</th>" + "".join(_cell(v["peak_threshold"], 5) for v in vs) + "</tr>")
    rows.append("<tr><th>COLMAP time (s)</th>" + "".join(_cell(v["colmap_seconds"], 1) for v in vs) + "</tr>")
    rows.append("</table>")
    return "\n".join(rows)


def _quality_table(vs: list[dict[str, Any]]) -> str:
    rows = ["<table id='quality'><tr><th>Variant</th>" + "".join(f"<th>{c}</th>" for _, c in QUALITY) + "</tr>"]
    for v in vs:
        q = v.get("quality") or {}
        side = q.get("enhanced") or q.get("original")
        if not side:
            continue
        cells = []
        for k, _ in QUALITY:
            val = q.get(k) if k in ("psnr", "ambe", "cef") else side.get(k)
            cells.append(_cell(val, 0 if k == "edge_count" else 3))
        rows.append(f"<tr><th>{_esc(v['name'])}</th>{''.join(cells)}</tr>")
    rows.append("</table>")
    return "\n".join(rows)


def _sample_name(doc: dict[str, Any]) -> str | None:
    orig = next((v for v in doc["variants"] if v["kind"] == "original"), None)
    if orig is None or not orig.get("keypoints_per_image"):
        return None
    names = sorted(orig["keypoints_per_image"])
    rescued = [n for n in names if n in orig["unregistered"]
               and any(n not in v["unregistered"] for v in doc["variants"] if v["kind"] == "enhanced")]
    return (rescued or names)[len(rescued or names) // 2]


def _method_samples(doc: dict[str, Any], sample: str) -> str:
    images = Path(doc["images"])
    try:
        before = read_image(images / sample).pixels
    except (ImageError, OSError) as e:
        return f"<p class='warn'>Sample image unreadable: {_esc(e)}</p>"
    g_before = grey8(before)
    e_before = sobel_edges(before)
    out = []
    for v in doc["variants"]:
        if v["kind"] != "enhanced":
            continue
        try:
            after = read_image(Path(v["paths"]["images"]) / sample).pixels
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
                   f"<figcaption>Sobel edges before: {int(e_before.sum()):,}</figcaption></figure>"
                   f"<figure>{_img(_thumb((e_after * 255).astype(np.uint8)), 'image/jpeg', 'edges after')}"
                   f"<figcaption>Sobel edges after: {int(e_after.sum()):,}</figcaption></figure></div>")
    return "\n".join(out)


def _per_image_table(vs: list[dict[str, Any]]) -> str:
    names = sorted(next(v for v in vs if v["kind"] == "original")["keypoints_per_image"])
    rows = ["<table id='per-image'><tr><th>Image</th>"
            + "".join(f"<th>{_esc(v['name'])}</th>" for v in vs) + "</tr>"]
    for n in names:
        cells = []
        for v in vs:
            k = v.get("keypoints_per_image", {}).get(n)
            if k is None:
                cells.append("<td></td>")
                continue
            reg = n not in v["unregistered"] and v["registered"]
            cells.append(f"<td class='n {'ok' if reg else 'no'}' title='{'registered' if reg else 'not registered'}'>"
                         f"{k:,}</td>")
        rows.append(f"<tr><th>{_esc(n)}</th>{''.join(cells)}</tr>")
    rows.append("</table>")
    return "\n".join(rows)


def _camera_centres(rec: pycolmap.Reconstruction) -> np.ndarray:
    """Registered camera centres (N x 3) by image name, the same order in every variant."""
    ids = sorted(rec.reg_image_ids(), key=lambda i: rec.image(i).name)
    return np.array([rec.image(i).projection_center() for i in ids]).reshape(-1, 3)


def _clouds(vs: list[dict[str, Any]]) -> str:
    out = ["<div class='figs'>"]
    for v in vs:
        if v["kind"] == "sweep" or not v["paths"]["models"]:
            continue
        model_dir = Path(v["paths"]["models"][0]) / "0"
        if not (model_dir / "points3D.bin").exists() and not (model_dir / "points3D.txt").exists():
            out.append(f"<figure><p>{_esc(v['name'])}: no model</p></figure>")
            continue
        rec = pycolmap.Reconstruction(model_dir)
        pts = list(rec.points3D.values())
        xyz = np.array([p.xyz for p in pts]) if pts else np.zeros((0, 3))
        rgb = np.array([p.color for p in pts], float) if pts else np.zeros((0, 3))
        cams = _camera_centres(rec)
        out.append(f"<figure>{_img(plots.cloud_views(xyz, rgb, cams, v['name']), 'image/png', v['name'])}"
                   f"<figcaption>{_esc(v['name'])}: {len(pts):,} points, {len(cams)} cameras</figcaption></figure>")
    out.append("</div>")
    return "\n".join(out)


def dense_figure(doc: dict[str, Any]) -> bytes | None:
    """Top views of every variant's dense cloud (colours as fused), or None
    when no variant has one."""
    clouds = []
    for v in doc["variants"]:
        if "dense_points" not in v:
            continue
        ply = (v.get("paths") or {}).get("dense_cloud")
        if not ply or not Path(ply).exists():
            clouds.append((f"{v['name']}: no model" if not v.get("registered") else f"{v['name']}: no cloud",
                           np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))))
            continue
        xyz, rgb = load_points(Path(ply), colours=True)
        cams = np.zeros((0, 3))
        models = v["paths"].get("models") or []
        if models and (Path(models[0]) / "0" / "images.bin").exists():
            cams = _camera_centres(pycolmap.Reconstruction(Path(models[0]) / "0"))
        clouds.append((f"{v['name']}: {len(xyz):,} points", xyz, rgb, cams))
    return plots.cloud_tops(clouds) if any(len(c[1]) for c in clouds) else None


def _accuracy(doc: dict[str, Any]) -> str:
    import rasterio

    g = doc["gcp"]
    vs = [v for v in doc["variants"] if v.get("accuracy")]
    truth: dict[str, Any] = {}
    try:
        from ..geo.gcp import parse_gcp

        truth = {n: t.xyz for n, t in parse_gcp(g["file"]).targets.items()}
    except Exception:  # the file moved: the table still stands
        truth = {}
    out = [f"<p>Ground control <code>{_esc(g['file'])}</code>, {g['targets']} targets; control: "
           f"{_esc(', '.join(g['control']))}; check: {_esc(', '.join(g['check']) or 'none')} ({_esc(g['split'])}). "
           "Control residuals are fit residuals; only the check points measure accuracy.</p>"]
    if not g["z_meaningful"]:
        out.append("<p class='warn'>Every target Z in the file is the same: only XY accuracy means anything "
                   "here, and the Z figures are shown for completeness.</p>")
    rows = ["<table id='accuracy'><tr><th>Variant</th><th>Check RMSE XY</th><th>Check RMSE Z</th>"
            "<th>Control RMSE XY</th><th>Control RMSE Z</th><th>DEM (cm/px)</th><th>Not triangulated</th></tr>"]
    for v in vs:
        a = v["accuracy"]
        if "error" in a:
            rows.append(f"<tr><th>{_esc(v['name'])}</th><td colspan='6'>{_esc(a['error'])}</td></tr>")
            continue
        cells = "".join(_cell(a.get(k), d).replace("<td ", f'<td data-variant="{_esc(v["name"])}" data-acc="{k}" ', 1)
                        for k, d in (("rmse_xy", 3), ("rmse_z", 3), ("control_rmse_xy", 3), ("control_rmse_z", 3),
                                     ("dsm_resolution_cm", 1)))
        miss = "; ".join(f"{u['name']}: {u['reason']}" for u in a.get("untriangulated", []))
        rows.append(f"<tr><th>{_esc(v['name'])}</th>{cells}<td>{_esc(miss)}</td></tr>")
    rows.append("</table>")
    out.append("\n".join(rows))
    figs = []
    for v in vs:
        a = v["accuracy"]
        if "error" in a:
            continue
        figs.append("<div class='figs'>")
        if truth:
            figs.append(f"<figure>{_img(plots.error_vectors(a['check'], truth, v['name'], a.get('control')), 'image/png', 'errors')}"
                        f"<figcaption>{_esc(v['name'])}: check point errors</figcaption></figure>")
        for key, label in (("dsm", "DSM"), ("orthophoto", "orthophoto")):
            path = a.get(key)
            if path and Path(path).exists():
                with rasterio.open(path) as src:
                    data = src.read(1) if src.count == 1 else np.moveaxis(src.read(), 0, 2)
                    thumb = plots.raster_thumb(data, src.nodata)
                figs.append(f"<figure>{_img(thumb, 'image/png', label)}<figcaption>{_esc(v['name'])}: {label}"
                            + (f" ({a['dsm_resolution_cm']:.1f} cm/px)" if key == "dsm" else "") + "</figcaption></figure>")
        figs.append("</div>")
    out.append("\n".join(figs))
    return "\n".join(out)


def build_report(workspace: str | Path) -> Path:
    """Write ``report.html`` into the workspace and return its path."""
    t0 = time.perf_counter()
    ws = Workspace(workspace)
    doc = json.loads(ws.results.read_text())
    vs = doc["variants"]
    winners = doc["summary"]["winners"]
    control = next((v for v in vs if v["kind"] == "control"), None)
    enhanced = [v for v in vs if v["kind"] == "enhanced"]
    parts = [f"<!doctype html><html lang='en'><head><meta charset='utf-8'>"
             f"<meta http-equiv='Content-Security-Policy' content=\"{CSP}\"><title>Tiepoint report</title>"
             f"<style>{CSS}</style></head><body>",
             "<h1>Tiepoint: does the enhancement help Structure-from-Motion?</h1>",
             f"<p class='sub'>Images: <code>{_esc(doc['images'])}</code> · {len(vs)} variants · "
             f"Tiepoint {_esc(doc['tiepoint'])}, pycolmap {_esc(doc['versions']['pycolmap'])}</p>",
             "<h2>Summary</h2>", f"<div class='summary' id='summary'><p>{_esc(doc['summary']['text'])}</p><ul>"]
    for k, names in winners.items():
        parts.append(f"<li>Best {_esc(k.replace('_', ' '))}: {_esc(', '.join(names))}</li>")
    parts.append("</ul></div>")
    if control and enhanced:
        best = max(enhanced, key=lambda v: (v["registered"], v["points3D"]))
        if (control["registered"], control["points3D"]) >= (best["registered"], best["points3D"]):
            parts.append(f"<p class='warn'>The threshold control <b>{_esc(control['name'])}</b> (the original images "
                         "with a lower SIFT peak threshold) did as well as or better than every enhancement.</p>")
    parts += ["<h2>Reconstruction</h2>",
              "<p>First paper's Table 4 and second paper's Tables 2 and 3: the largest model of each variant; "
              "± is the standard deviation over repeats. Bold: best of the non-reference variants.</p>",
              _reconstruction_table(vs, winners),
              _img(plots.bar_charts(vs), "image/png", "bar charts")]
    parts += ["<h2>Image quality</h2>",
              "<p>Means over the images (first paper's Tables 2 and 3): entropy E (bits), SD, PSNR (dB) and AMBE "
              "against the original, linear index of fuzziness γ, colourfulness CM, colour enhancement factor "
              "CEF, and Sobel edge pixels (second paper).</p>", _quality_table(vs)]
    sample = _sample_name(doc)
    if sample and enhanced:
        parts += ["<h2>Before and after</h2>", _method_samples(doc, sample)]
    if doc.get("gcp"):
        parts += ["<h2>Check points, DSM and orthophoto</h2>", _accuracy(doc)]
    parts += ["<h2>Per image</h2>", "<p>Keypoints per image; green: registered in the largest model, red: not. "
              "An image red under <i>original</i> and green under a method was rescued by it.</p>",
              _per_image_table(vs)]
    parts += ["<h2>Sparse clouds</h2>", "<p>Top and side views (principal axes of each model), colours from the "
              "original images, cameras as red triangles.</p>", _clouds(vs)]
    dense = dense_figure(doc)
    if dense is not None:
        parts += ["<h2>Dense clouds</h2>", "<p>Top views of each variant's fused cloud (principal axes of each "
                  "model), colours from the original images.</p>",
                  f"<figure>{_img(dense, 'image/png', 'dense clouds')}</figure>"]
    t = doc["timing"]
    elapsed = time.perf_counter() - t0
    parts += ["<h2>Where the time went</h2>",
              f"<p>Experiment wall time {t['wall_seconds']:.1f} s; COLMAP {t['colmap_seconds']:.1f} s of "
              f"{t['busy_seconds']:.1f} s of work; enhancement {t['enhance_seconds']:.1f} s; everything else "
              f"{t['other_seconds']:.1f} s. This report took {elapsed:.1f} s "
              f"({100 * elapsed / max(t['wall_seconds'], 1e-9):.1f} % of the experiment).</p>",
              "<h2>Reproduce</h2>", f"<pre>{_esc(doc.get('command') or '')}</pre>",
              f"<pre>{_esc(json.dumps(doc['options'], indent=1))}</pre>",
              f"<pre>{_esc(json.dumps(doc['versions'], indent=1))}</pre>",
              CHECK_SCRIPT, "</body></html>"]
    out = ws.root / "report.html"
    write_atomic(out, "\n".join(parts).encode("utf-8"))
    doc["report"] = {"path": str(out), "seconds": time.perf_counter() - t0}
    write_json(ws.results, doc)
    return out
