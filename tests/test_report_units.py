"""The report and tables.md from small hand-made results.json documents (no
COLMAP run): a hostile file gets one line, escaping, the page's policy, path
confinement, plain text in figures, units, number formats, ties, and one
ranking for the summary and the warning box."""

import base64
import hashlib
import html
import json
import math
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from tiepoint.cli import main
from tiepoint.experiment import compare, results
from tiepoint.report import html as report_html
from tiepoint.report import plots
from tiepoint.report.html import CHECK_JS, build_report
from tiepoint.report.schema import ReportError, load_results


def _variant(name, kind, folder, **kw):
    v = {"name": name, "kind": kind, "pipeline": "clahe" if kind == "enhanced" else "", "peak_threshold": 0.00667,
         "colmap_seconds": 1.25, "images": 3, "keypoints": 100.0, "matches": 50, "models": 1, "registered": 3,
         "points3D": 100, "observations": 300, "track_length": 3.0, "reprojection_error": 0.5, "unregistered": [],
         "per_model": [{"registered": 3, "points3D": 100, "observations": 300, "reprojection_error": 0.5}],
         "repeats": [{}], "spread": {}, "keypoints_per_image": {}, "paths": {"images": str(folder), "models": []}}
    v.update(kw)
    return v


def _doc(root: Path, variants=None, **kw):
    """A minimal valid results.json for a workspace ``root/ws`` on the images ``root/images``."""
    images = root / "images"
    doc = {"tiepoint": "0.1.0", "versions": {"pycolmap": "4.2.1"}, "images": str(images), "command": "test",
           "options": {}, "control": None,
           "variants": variants or [_variant("original", "original", images),
                                    _variant("clahe", "enhanced", root / "ws" / "variants" / "clahe" / "images")],
           "summary": {"winners": {}, "text": ""},
           "timing": {"wall_seconds": 10.0, "jobs": 1, "busy_seconds": 10.0, "colmap_seconds": 5.0,
                      "enhance_seconds": 1.0, "other_seconds": 4.0, "other_fraction": 0.4}}
    doc.update(kw)
    return doc


def _write(root: Path, doc) -> Path:
    ws = root / "ws"
    ws.mkdir(parents=True, exist_ok=True)
    (ws / "results.json").write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return ws


def _jpeg(path: Path, value: int):
    path.parent.mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[0:48, 0:64]
    img = np.stack([(xx * 3 + value) % 256, (yy * 4 + value) % 256, np.full_like(xx, value)], -1).astype(np.uint8)
    assert cv2.imwrite(str(path), img)


def _text(ws: Path) -> str:
    return (ws / "report.html").read_text(encoding="utf-8")


# ------------------------------------------------------------ hostile input

BAD = [
    ("not json {", "not valid JSON"),
    ("[1, 2]", "the document: expected an object, got a list"),
    (b"\xff\xfe\x00garbage", "not valid JSON"),
    ('{"variants": NaN}', "NaN is not a JSON number"),
    ("[" * 100_000, "nested too deeply"),
]


def _changed(root, path, value):
    doc = _doc(root)
    at = doc
    for k in path[:-1]:
        at = at[k]
    if value is KeyError:
        del at[path[-1]]
    else:
        at[path[-1]] = value
    return doc


CHANGES = [
    (("variants",), {}, "variants: expected a list, got an object"),
    (("timing",), KeyError, ": missing key 'timing'"),
    (("variants", 0, "registered"), "inf", "variants[0].registered: expected a finite number, got 'inf'"),
    (("variants", 0, "registered"), 1e300, "variants[0].registered: number out of range"),
    (("variants", 0, "points3D"), 10 ** 400, "variants[0].points3D: number out of range"),
    (("variants", 0, "registered"), True, "variants[0].registered: expected a finite number, got True"),
    (("variants", 1, "kind"), "evil", "variants[1].kind: expected one of original"),
    (("variants", 1, "name"), "original", "variants: two variants share a name"),
    (("variants", 0, "keypoints_per_image"), {"a\x1b[31m.jpg": "x"}, r"keypoints_per_image.'a\x1b[31m.jpg'"),
    (("control",), "nobody", "control: names no variant: 'nobody'"),
    (("gcp",), {"file": "g.txt", "targets": "<script>alert(1)</script>", "control": [], "check": [],
                "split": "auto", "z_meaningful": True}, "gcp.targets: expected a finite number"),
]


@pytest.mark.parametrize("text,why", BAD)
def test_malformed_results_get_one_line_naming_the_file(tmp_path, capsys, text, why):
    ws = tmp_path / "ws"
    ws.mkdir()
    (ws / "results.json").write_bytes(text if isinstance(text, bytes) else text.encode())
    assert main(["report", str(ws)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"tiepoint: {ws / 'results.json'}: ") and why in err, err
    assert err.count("\n") == 1 and not (ws / "report.html").exists()


@pytest.mark.parametrize("path,value,why", CHANGES, ids=[".".join(map(str, c[0])) for c in CHANGES])
def test_wrong_types_get_one_line_naming_the_key(tmp_path, capsys, path, value, why):
    ws = _write(tmp_path, json.dumps(_changed(tmp_path, path, value)))
    with pytest.raises(ReportError) as e:
        build_report(ws)
    assert str(e.value).startswith(f"{ws / 'results.json'}: ") and why in str(e.value), str(e.value)
    assert isinstance(e.value, ValueError) and "\n" not in str(e.value) and "\x1b" not in str(e.value)
    assert main(["report", str(ws)]) == 2
    assert capsys.readouterr().err == f"tiepoint: {e.value}\n"


def test_a_huge_float_literal_is_refused(tmp_path):
    ws = _write(tmp_path, json.dumps(_doc(tmp_path)).replace('"registered": 3', '"registered": 1e400', 1))
    with pytest.raises(ReportError, match=r"variants\[0\]\.registered: expected a finite number, got inf"):
        load_results(ws / "results.json")


def test_what_the_writer_puts_is_taken(tmp_path):
    """NaN as null and an infinite PSNR as "inf" (strict JSON, as write_json writes them) are valid."""
    doc = _doc(tmp_path)
    doc["variants"][0]["reprojection_error"] = None
    doc["variants"][1]["quality"] = {"original": {"entropy": 5.0}, "enhanced": {"entropy": 6.0}, "psnr": "inf"}
    ws = _write(tmp_path, doc)
    text = _text(Path(build_report(ws)).parent)
    assert 'data-value="inf">∞</td>' in text and 'data-value="null">n/a</td>' in text


PAYLOAD = "<script>document.body.setAttribute('data-injected','1')</script><img src=x onerror=alert(1)>"


def _hostile(root: Path) -> Path:
    """A workspace whose results.json carries a script in every string the report shows."""
    p = PAYLOAD
    images = root / "images"
    _jpeg(images / "a.jpg", 40)
    _jpeg(root / "ws" / "variants" / "e" / "images" / "a.jpg", 120)
    acc = {"rmse_xy": 0.01, "rmse_z": 0.02, "control_rmse_xy": 0.01, "control_rmse_z": 0.02,
           "dsm_resolution_cm": 5.0, "check": [], "control": [],
           "untriangulated": [{"name": p, "reason": p}], "dsm": p, "orthophoto": p}
    vs = [_variant("original", "original", images, keypoints_per_image={"a.jpg": 10}, unregistered=[p],
                   accuracy={"error": p}),
          _variant(f"e{p}", "enhanced", root / "ws" / "variants" / "e" / "images", pipeline=p, accuracy=acc,
                   keypoints_per_image={"a.jpg": 12}, paths={"images": str(root / "ws" / "variants" / "e" / "images"),
                                                             "models": [p], "dense_cloud": p},
                   dense_points=10, mesh_vertices=0, mesh_faces=0, dense_seconds=0.0),
          _variant(f"s{p}", "control", images, registered=3, points3D=200)]
    doc = _doc(root, vs, images=str(images), command=p, tiepoint=p, versions={"pycolmap": p, p: p},
               options={p: p}, control=f"s{p}",
               gcp={"file": p, "targets": 9, "control": [p], "check": [p], "split": p, "z_meaningful": False})
    return _write(root, doc)


def test_every_string_from_the_file_is_escaped(tmp_path):
    ws = _hostile(tmp_path)
    text = _text(Path(build_report(ws)).parent)
    assert text.count("<script>") == 1 and text.count("</script>") == 1
    assert "<img src=x" not in text and "onerror=alert" not in text.replace("onerror=alert(1)&gt;", "")
    assert "&lt;script&gt;document.body" in text


def test_the_policy_runs_only_the_reports_own_script_by_hash(tmp_path):
    ws = _write(tmp_path, _doc(tmp_path))
    text = _text(Path(build_report(ws)).parent)
    csp = re.search(r"Content-Security-Policy' content=\"([^\"]+)\"", text)
    policy = dict(p.strip().split(" ", 1) for p in csp.group(1).split(";"))
    script = re.search(r"<script>(.*?)</script>", text, re.S).group(1)
    style = re.search(r"<style>(.*?)</style>", text, re.S).group(1)

    def h(s):
        return "'sha256-" + base64.b64encode(hashlib.sha256(s.encode()).digest()).decode() + "'"

    assert script == CHECK_JS
    assert policy["script-src"] == h(script) and policy["style-src"] == h(style)
    assert "unsafe-inline" not in csp.group(1) and policy["default-src"] == "'none'"


def _chromium_dom(page: Path) -> str:
    chrome = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)),
                  None)
    if chrome is None:
        pytest.skip("no Chromium here (.ci/run installs Debian's chromium package)")
    flags = [chrome, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
             "--disable-background-networking", "--host-resolver-rules=MAP * ~NOTFOUND",
             "--virtual-time-budget=5000"]
    return subprocess.run(flags + ["--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120).stdout


@pytest.mark.slow
def test_headless_browser_runs_no_injected_script(tmp_path):
    """The hostile report in a real browser: the page's own script runs and
    nothing injected does; and a script that slipped past escaping (added
    here by hand) is blocked by the policy, its violation counted."""
    ws = _hostile(tmp_path)
    page = Path(build_report(ws))
    dom = _chromium_dom(page)
    assert re.search(r'data-images-loaded="(\d+)/\1"', dom), dom[-2000:]
    assert "data-injected" not in dom.split("<body", 1)[1].split(">", 1)[0]
    slipped = page.with_name("slipped.html")
    slipped.write_text(page.read_text().replace("<h2>Summary</h2>", "<h2>Summary</h2>" + PAYLOAD.split("<img")[0]))
    dom = _chromium_dom(slipped)
    body = dom.split("<body", 1)[1].split(">", 1)[0]
    assert "data-images-loaded" in body and "data-injected" not in body and 'data-blocked="0"' not in body


# ---------------------------------------------------------- confinement

def _reads(monkeypatch):
    """Every image path the report reads, through the real reader."""
    seen = []
    real = report_html.read_image

    def spy(path, *a, **k):
        seen.append(Path(path).resolve())
        return real(path, *a, **k)

    monkeypatch.setattr(report_html, "read_image", spy)
    return seen


def test_crafted_image_names_are_never_read(tmp_path, monkeypatch):
    secret = tmp_path / "secret.jpg"
    _jpeg(secret, 200)
    images = tmp_path / "images"
    images.mkdir()
    names = {"../secret.jpg": 10, str(secret): 11, "../../../../../../" + str(secret)[1:]: 12}
    vs = [_variant("original", "original", images, keypoints_per_image=names),
          _variant("clahe", "enhanced", tmp_path / "ws" / "variants" / "clahe" / "images", keypoints_per_image=names)]
    ws = _write(tmp_path, _doc(tmp_path, vs))
    seen = _reads(monkeypatch)
    text = _text(Path(build_report(ws)).parent)
    assert seen == [] and "<h2>Before and after</h2>" not in text
    assert "3 listed image name(s) lead outside the images folder or name no image file, and are not read" in text


def test_paths_outside_the_workspace_are_not_read(tmp_path, monkeypatch):
    """An enhanced variant's images, a model, a DSM and an orthophoto named
    outside the workspace: each skipped with a note, none read."""
    import rasterio

    images, outside = tmp_path / "images", tmp_path / "outside"
    _jpeg(images / "a.jpg", 40)
    _jpeg(outside / "a.jpg", 90)
    (outside / "sparse" / "0").mkdir(parents=True)
    pycolmap.Reconstruction().write(outside / "sparse" / "0")
    with rasterio.open(outside / "dsm.tif", "w", driver="GTiff", width=4, height=3, count=1, dtype="float32",
                       transform=rasterio.Affine(1, 0, 0, 0, -1, 3)) as f:
        f.write(np.ones((1, 3, 4), np.float32))
    acc = {"rmse_xy": 0.01, "rmse_z": 0.02, "control_rmse_xy": 0.01, "control_rmse_z": 0.02,
           "dsm_resolution_cm": 100.0, "dsm": str(outside / "dsm.tif"),
           "orthophoto": str(tmp_path / "ws" / ".." / "outside" / "dsm.tif")}
    vs = [_variant("original", "original", images, keypoints_per_image={"a.jpg": 10},
                   paths={"images": str(images), "models": [str(outside / "sparse")]}, accuracy=acc),
          _variant("clahe", "enhanced", outside, keypoints_per_image={"a.jpg": 12})]
    gcp = {"file": str(tmp_path / "none.txt"), "targets": 4, "control": [], "check": [], "split": "auto",
           "z_meaningful": True}
    ws = _write(tmp_path, _doc(tmp_path, vs, gcp=gcp))
    seen = _reads(monkeypatch)
    text = _text(Path(build_report(ws)).parent)
    assert seen == [(images / "a.jpg").resolve()]  # the original sample only
    assert f"clahe: its images folder {outside} is outside the workspace; not shown." in text
    assert f"original: model folder {outside / 'sparse'} is outside the workspace; not shown" in text
    assert f"original: DSM {outside / 'dsm.tif'} is outside the workspace; not shown." in text
    assert "original: orthophoto " in text and text.count("is outside the workspace; not shown") == 4
    assert "alt=\"DSM\"" not in text and "0 cameras" not in text


def test_a_dense_cloud_outside_the_workspace_is_not_read(tmp_path):
    ply = tmp_path / "cloud.ply"
    ply.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                    b"property float z\nend_header\n" + np.arange(9, dtype="<f4").tobytes())
    vs = [_variant("original", "original", tmp_path / "images", dense_points=3,
                   paths={"images": str(tmp_path / "images"), "models": [], "dense_cloud": str(ply)})]
    doc = _doc(tmp_path, vs)
    assert report_html.dense_figure(doc) is not None  # a document this process made: trusted
    assert report_html.dense_figure(doc, tmp_path / "ws") is None


# ------------------------------------------------------------- plain text

def test_mathtext_in_names_is_drawn_as_text(tmp_path):
    """Variant and target names with $...$ (bad mathtext) do not crash the figures."""
    bad = r"$\frac{a$"
    gcp = tmp_path / "gcp_list.txt"
    gcp.write_text("+proj=utm +zone=32 +datum=WGS84 +units=m +no_defs\n"
                   f"0 0 0 10 10 a.jpg {bad}\n10 0 0 20 10 a.jpg c2\n0 10 0 10 20 a.jpg c3\n10 10 1 20 20 a.jpg c4\n")
    pt = {"name": bad, "x": 0.01, "y": 0.02, "e_xy": 0.022, "e_z": 0.1}
    acc = {"rmse_xy": 0.022, "rmse_z": 0.1, "control_rmse_xy": 0.01, "control_rmse_z": 0.02, "check": [pt],
           "control": [dict(pt, name="c2", x=10.0, y=0.0)]}
    vs = [_variant("original", "original", tmp_path / "images", accuracy=acc),
          _variant(bad, "enhanced", tmp_path / "ws" / "e", accuracy=acc)]
    g = {"file": str(gcp), "targets": 4, "control": ["c2", "c3", "c4"], "check": [bad], "split": "explicit",
         "z_meaningful": True}
    ws = _write(tmp_path, _doc(tmp_path, vs, gcp=g))
    text = _text(Path(build_report(ws)).parent)
    assert text.count('alt="errors"') == 2
    for png in (plots.cloud_views(np.random.default_rng(0).random((50, 3)), np.zeros((50, 3)), np.zeros((0, 3)), bad),
                plots.cloud_tops([(bad, np.random.default_rng(0).random((50, 3)), np.zeros((50, 3)),
                                   np.zeros((0, 3)))])):
        assert png[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------- units and numbers

def _repeated(root):
    """Three repeats: means that are not whole numbers."""
    images = root / "images"
    kw = {"repeats": [{}, {}, {}], "images": 33}
    vs = [_variant("original", "original", images, registered=30.0, points3D=900.0, **kw),
          _variant("clahe", "enhanced", images, registered=32.666666666666664, points3D=1084.3333333333333,
                   spread={"registered": 0.4714045207910317, "points3D": 12.283683848458853}, **kw)]
    doc = _doc(root, vs, summary={"winners": {}, "text": "clahe registers 32.666666666666664 of 33.0 images with "
                                                          "1084.3333333333333 points"})
    return doc


def test_means_over_repeats_print_with_sensible_digits(tmp_path):
    doc = _repeated(tmp_path)
    s = compare.summarise(doc["variants"], None)
    assert s["text"].startswith("Best enhancement: clahe registers 32.7 of 33 images with 1,084 points, against "
                                "30 with 900 for the original images.")
    doc["summary"] = s
    md = results.tables_markdown(doc)
    assert "| Registered images (largest model) | 30 | 32.7 ± 0.5 |" in md
    assert "| 3D points | 900 | 1,084 ± 12.3 |" in md
    doc["summary"] = _repeated(tmp_path)["summary"]  # an old file's stale text: the report says it afresh
    page = _text(Path(build_report(_write(tmp_path, doc))).parent)
    text = re.sub(r'data-value="[^"]*"', "", page)  # what is shown, not the exact values kept for checks
    for raw in ("1084.333", "32.666", "33.0 of", "1,084.3"):
        assert raw not in text and raw not in md, raw
    assert ">32.7 ± 0.5</td>" in text and "registers 32.7 of 33 images with 1,084 points" in text


def test_number():
    assert results.number(1084.3333333333333) == "1,084"
    assert results.number(32.666666666666664) == "32.7"
    assert results.number(33.0) == "33" and results.number(7) == "7"
    assert results.number(0.5454814962008625, 3) == "0.545"
    assert results.number(None) == results.number(math.nan) == "n/a"
    assert results.number("inf") == "∞"
    assert results.number(12.0, 0, 0.4714) == "12 ± 0.5"


def test_check_errors_in_one_unit_per_table_chosen_by_size(tmp_path):
    assert results.length_unit([0.0072, 0.038, None, math.nan]) == ("cm", 100.0, 1)
    assert results.length_unit([0.4, 1.2]) == ("m", 1.0, 2)
    for rmse, unit, shown in ((0.0072, "cm", "0.7"), (1.234, "m", "1.23")):
        acc = {"rmse_xy": rmse, "rmse_z": 0.5, "control_rmse_xy": 0.01, "control_rmse_z": 0.02,
               "dsm_resolution_cm": 4.82, "check": [{"name": "g1", "x": 0, "y": 0, "e_xy": rmse, "e_z": 0.5}]}
        g = {"file": str(tmp_path / "none.txt"), "targets": 4, "control": [], "check": ["g1"], "split": "auto",
             "z_meaningful": True}
        doc = _doc(tmp_path, [_variant("original", "original", tmp_path / "images", accuracy=acc)], gcp=g)
        text = _text(Path(build_report(_write(tmp_path, doc))).parent)
        assert f"<th>Check point RMSE XY ({unit})</th>" in text and f"<th>Check point RMSE Z ({unit})</th>" in text
        assert f'data-acc="rmse_xy" class="n" data-value="{rmse!r}">{shown}</td>' in text
        assert "<th>DSM cell size (cm)</th>" in text and ">4.8</td>" in text
        md = results.tables_markdown(doc)
        assert f"| Check point RMSE XY ({unit}) | {shown} |" in md and f"Errors in {unit}." in md
        assert f"g1 E_XY {shown} E_Z {'50.0' if unit == 'cm' else '0.50'}" in md


def test_control_that_disagrees_with_its_prior_is_warned_of_in_both_outputs(tmp_path):
    warning = "after the adjustment the control points lie 2.09 in XY, 209 times --gcp-std-xy 0.01 <b>"
    acc = {"rmse_xy": 1.67, "rmse_z": 3.7, "control_rmse_xy": 2.09, "control_rmse_z": 2.9, "warning": warning,
           "check": [{"name": "g1", "x": 0, "y": 0, "e_xy": 1.67, "e_z": 3.7}]}
    g = {"file": str(tmp_path / "none.txt"), "targets": 4, "control": [], "check": ["g1"], "split": "auto",
         "z_meaningful": True}
    doc = _doc(tmp_path, [_variant("original", "original", tmp_path / "images", accuracy=acc)], gcp=g)
    text = _text(Path(build_report(_write(tmp_path, doc))).parent)
    assert f"<p class='warn'>original: {warning.replace('<b>', '&lt;b&gt;')}.</p>" in text
    assert f"- original: g1 E_XY 1.67 E_Z 3.70; warning: {warning}" in results.tables_markdown(doc)


def test_the_tune_ranking_is_one_table_in_the_report_tables_md_and_the_command_line(tmp_path):
    tuned = {"choice": {"name": "clahe", "pipeline": "clahe", "peak_threshold": 0.0066666667},
             "ranking": [{"name": "clahe", "pipeline": "clahe", "peak_threshold": 0.0066666667, "connected": 12,
                          "tracks": 187.46, "tracks3": 40.5, "score": 0.875, "keypoints": 20500, "passes": True},
                         {"name": "original", "pipeline": "", "peak_threshold": 0.0066666667, "connected": 5,
                          "tracks": 40.0, "tracks3": 5.0, "score": 0.25, "keypoints": 9000, "passes": False}],
             "sample": {"how": "gps", "images": [f"IMG_{i:04d}.jpg" for i in range(12)],
                        "patches": [["IMG_0000.jpg"]] * 2, "pairs": 34, "of": 41}, "seconds": 118.6, "version": 7}
    check = {"choice": "clahe", "best": "clahe", "full_order": ["clahe", "original"], "spearman": 1.0,
             "choice_full_rank": 1}
    doc = _doc(tmp_path, tune=tuned, tune_check=check)
    text = _text(Path(build_report(_write(tmp_path, doc))).parent)
    md = results.tables_markdown(doc)
    heads = ["Tune rank", "Candidate", "SIFT threshold", "Sample: joined", "Sample: keypoints",
             "Sample: tracks", "Score", "Full run: rank"]
    assert "<tr>" + "".join(f"<th>{h}</th>" for h in heads) + "</tr>" in text
    assert "| " + " | ".join(heads) + " |" in md
    assert "| 1 | clahe | 0.0066667 | 12 | 20,500 | 187.5 | 0.875 | 1 |" in md
    assert '<th>clahe</th><td class=\'n\' data-value="0.0066666667">0.0066667</td>' in text
    said = ("Sample: 12 of 41 images (gps: 2 patches of overlapping images, 34 pairs), 119 s. Ranked: those whose "
            "verified matches join at least 50 % of the sample images the best one's join (per patch), by the tracks")
    assert said in md and html.escape(said) in text
    verdict = ("Choice: clahe; best of the full runs: clahe; the choice came 1 of 2 in full; rank correlation "
               "(Spearman) of the full runs with the tune's order: 1.00.")
    assert verdict in md and html.escape(verdict) in text
    cli = results.tune_table(tuned)  # tiepoint tune prints this, without the full runs' column
    assert cli[0] == "| " + " | ".join(heads[:-1]) + " |" and cli[3].startswith("| 2 | original | 0.0066667 | 5 |")
    tuned["sample"].update(image_size=640, window=0.5)
    assert ("34 pairs, read at up to 640 px, features in a centred window of 50 % of their width and height), "
            "119 s.") in results.tune_sample(tuned)
    for key, bad in (("image_size", "400"), ("window", "half")):
        broken = json.loads(json.dumps(tuned))
        broken["sample"][key] = bad
        with pytest.raises(ReportError, match=rf"tune\.sample\.{key}: "):
            build_report(_write(tmp_path, _doc(tmp_path, tune=broken, tune_check=check)))
    for key, bad in (("connected", -1), ("tracks", "many"), ("passes", "no")):
        broken = json.loads(json.dumps(tuned))
        broken["ranking"][1][key] = bad
        with pytest.raises(ReportError, match=rf"tune\.ranking\[1\]\.{key}"):
            build_report(_write(tmp_path, _doc(tmp_path, tune=broken)))
    broken = dict(tuned, options=["top"])
    with pytest.raises(ReportError, match=r"tune\.options: expected an object"):
        build_report(_write(tmp_path, _doc(tmp_path, tune=broken)))


def test_a_tune_of_an_earlier_version_still_reads(tmp_path):
    """A workspace from before TUNE_VERSION 7 holds rankings by keypoints
    behind registration, some candidates not mapped: the report still
    reads, with a dash where a measure of today is missing."""
    row = lambda n, g, k: {"name": n, "pipeline": "" if n == "original" else n, "peak_threshold": 0.0066666667,
                           "registered": g, "points3D": None if g is None else 10 * g,
                           "score": None if g is None else 0.9, "keypoints": k,
                           "observations": None if g is None else 40 * g, "passes": None if g is None else True,
                           "mapped": g is not None}
    tuned = {"choice": {"name": "clahe", "pipeline": "clahe", "peak_threshold": 0.0066666667},
             "ranking": [row("clahe", 12, 900), row("he", None, 800), row("original", None, 500)],
             "sample": {"how": "all", "images": ["a.jpg", "b.jpg", "c.jpg"], "patches": [["a.jpg"]], "pairs": 3,
                        "of": 3}, "seconds": 5.0, "options": {"top": 1}, "version": 6}
    doc = _doc(tmp_path, tune=tuned)
    md = results.tables_markdown(doc)
    text = _text(Path(build_report(_write(tmp_path, doc))).parent)
    assert "| 2 | he | 0.0066667 | – | 800 | – | – |" in md
    said = ("Ranked: those that register at least 50 % of the images the best one registers in the sample, by the "
            "keypoints they detect per sample image, then the rest.")
    assert said in md and said in text
    broken = json.loads(json.dumps(tuned))
    broken["ranking"][1]["registered"] = -1
    with pytest.raises(ReportError, match=r"tune\.ranking\[1\]\.registered"):
        build_report(_write(tmp_path, _doc(tmp_path, tune=broken)))


def test_every_measure_row_has_its_unit_in_both_outputs(tmp_path):
    doc = _doc(tmp_path)
    doc["variants"][0]["pose"] = {"position_median": 0.1, "position_median_pct": 0.3, "rotation_median_deg": 0.17}
    doc["variants"][1]["quality"] = {"original": {"edge_count": 5.0}, "enhanced": {"edge_count": 9.0}}
    doc["summary"] = compare.summarise(doc["variants"], None)
    md = results.tables_markdown(doc)
    text = _text(Path(build_report(_write(tmp_path, doc))).parent)
    for row in results.ROWS + results.POSE_ROWS + results.RUN_ROWS:
        assert f"| {row.title()} |" in md and f"<th>{row.title()}</th>" in text.replace("&#x27;", "'")
    for label in ("Mean reprojection error (px)", "Camera rotation error, median (°)", "COLMAP time (s)",
                  "Camera position error, median (% of camera spread)"):
        assert label in md and label in text
    assert "E<br><small>bits</small>" in text and "PSNR<br><small>dB</small>" in text
    assert "Sobel edges<br><small>pixels per image</small>" in text and results.EDGE_NOTE in text


def test_dsm_thumbnail_has_a_colour_bar():
    """A DSM of two heights draws two map colours; its colour bar adds the whole scale."""
    dsm = np.full((30, 40), 5.0, np.float32)
    dsm[:, 20:] = 9.0
    dsm[0, 0] = -9999.0
    png = plots.raster_thumb(dsm, -9999.0, 0.05)
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).reshape(-1, 3).astype(int)
    coloured = {tuple(c) for c in img if c.max() - c.min() > 30}
    assert len(coloured) > 100, len(coloured)
    ortho = np.zeros((30, 40, 4), np.uint8)
    assert cv2.imdecode(np.frombuffer(plots.raster_thumb(ortho), np.uint8), cv2.IMREAD_COLOR).shape == (30, 40, 3)


# ------------------------------------------------------------ ties, ranking

def test_a_tie_is_listed_as_a_tie(tmp_path):
    images = tmp_path / "images"
    vs = [_variant("original", "original", images), _variant("clahe", "enhanced", images, points3D=120),
          _variant("gamma", "enhanced", images, points3D=120), _variant("reference", "reference", images,
                                                                         points3D=900, registered=4)]
    doc = _doc(tmp_path, vs)
    doc["summary"] = compare.summarise(vs, None)
    assert doc["summary"]["winners"]["registered"] == ["original", "clahe", "gamma"]
    md = results.tables_markdown(doc)
    assert "- best registered images: tie: all variants" in md and "- best 3D points: tie: clahe, gamma" in md
    text = _text(Path(build_report(_write(tmp_path, doc))).parent)
    assert "<li>Best registered images: tie: all variants</li>" in text
    assert "<li>Best 3D points: tie: clahe, gamma</li>" in text
    assert not re.search(r'data-key="registered" class="n best"', text)  # nobody is bold where all tie
    assert len(re.findall(r'data-key="points3D" class="n best"', text)) == 2


def test_summary_and_warning_box_rank_alike(tmp_path):
    """Control and best enhancement alike on images and points, the control
    in more pieces: by the one ranking the enhancement wins, so no warning."""
    images = tmp_path / "images"
    vs = [_variant("original", "original", images, points3D=50),
          _variant("clahe", "enhanced", images, points3D=120, models=1),
          _variant("sift-0.002", "control", images, points3D=120, models=2)]
    ws = _write(tmp_path, _doc(tmp_path, vs, control="sift-0.002", summary=compare.summarise(vs, "sift-0.002")))
    text = _text(Path(build_report(ws)).parent)
    assert "the enhancement beats it" in text
    assert "did as well as or better than every enhancement" not in text
    assert results.control_holds(vs, "sift-0.002") is False
    assert results.control_holds([dict(v, models=1) for v in vs], "sift-0.002") is True


def test_one_source_for_rows_and_ranking():
    assert compare.summarise is results.summarise and compare.pick_control is results.pick_control
    assert not hasattr(compare, "MEASURES") and not hasattr(report_html, "MEASURES")
    sweep = [{"name": "a", "kind": "sweep", "registered": 5, "points3D": 10, "models": 2},
             {"name": "b", "kind": "sweep", "registered": 5, "points3D": 10, "models": 1}]
    assert results.pick_control(sweep) == "b" and sweep[1]["kind"] == "control"


def test_gps_georeferenced_variants_show_the_cameras_against_their_fixes(tmp_path):
    res = [{"name": f"DJI_{i:04d}.JPG", "x": 500000.0 + 10 * i, "y": 5300000.0 + 5 * i, "z": 700.0, "e_xy": 0.5 + i,
            "e_z": 0.2, "inlier": True, "gps": [500000.3 + 10 * i, 5300000.4 + 5 * i, 700.2]} for i in range(5)]
    geo = {"method": "gps", "crs": "EPSG:32632", "gps_rmse": 1.234, "gps_images": 5, "gps_inliers": 5,
           "gps_residuals": res, "dsm_resolution_cm": 12.5}
    images = tmp_path / "images"
    doc = _doc(tmp_path, variants=[_variant("original", "original", images, georeference=geo),
                                   _variant("clahe", "enhanced", tmp_path / "ws" / "variants" / "clahe" / "images",
                                            georeference={"method": "gps", "error": "only 2 registered image(s) "
                                                          "have a GPS position"})])
    page = _text(_write_and_build(tmp_path, doc))
    assert "Georeferenced to GPS" in page and "EPSG:32632" in page and "1.23" in page
    assert "only 2 registered image(s) have a GPS position" in page
    assert "camera centres against their GPS fixes" in page
    bad = dict(geo, gps_residuals=[{"name": "x", "x": "east"}])
    doc["variants"][0]["georeference"] = bad
    with pytest.raises(ReportError, match="georeference"):
        load_results(_write(tmp_path, doc) / "results.json")


def _write_and_build(root, doc):
    ws = _write(root, doc)
    build_report(ws)
    return ws


def _seeded(name, kind, folder, points, registered=(25, 25, 25)):
    """A variant with one run per mapping seed (the mean and the repeats as compare writes them)."""
    reps = [{"registered": r, "points3D": p} for r, p in zip(registered, points)]
    return _variant(name, kind, folder, registered=sum(registered) / len(registered),
                    points3D=sum(points) / len(points), repeats=reps, images=25)


def test_the_verdict_states_the_margin_against_the_seed_to_seed_spread(tmp_path):
    """Issue 26, item 4: lom buu's +2.6 % on one seed was called a win.
    Margin and spread worked by hand: the enhancement's mean 1,499 against
    the control's 1,461 is +2.6 %; the control's seeds range over 1,420 to
    1,500, 80 points, 5.5 % of its mean: within, so a tie."""
    images = tmp_path / "images"
    orig = _seeded("original", "original", images, [295, 295, 295])
    tie = [orig, _seeded("he", "enhanced", images, [1490, 1499, 1508]),
           _seeded("sift-0.001", "control", images, [1420, 1463, 1500])]
    v = results.verdict(tie, "sift-0.001")
    assert v["winner"] == "he" and v["against"] == "sift-0.001" and v["measure"] == "points3D" and v["seeds"] == 3
    assert v["margin_pct"] == pytest.approx(100 * (1499 - 1461) / 1461) and v["margin_pct"] == pytest.approx(2.6, abs=0.05)
    assert v["spread_pct"] == pytest.approx(100 * 80 / 1461) and v["decided"] is False
    text = results.summarise(tie, "sift-0.001")["text"]
    assert "the enhancement ties with it (he leads by +2.6 % on 3D points (spread 5.5 %, 3 seeds), within" in text
    win = [orig, _seeded("he", "enhanced", images, [1700, 1710, 1690]), tie[2]]
    v = results.verdict(win, "sift-0.001")
    assert v["decided"] is True and v["margin_pct"] == pytest.approx(100 * (1700 - 1461) / 1461)
    assert "the enhancement beats it by +16.4 % on 3D points (spread 5.5 %, 3 seeds)" in results.summarise(win, "sift-0.001")["text"]
    loss = [orig, _seeded("he", "enhanced", images, [1200, 1210, 1190], registered=(24, 24, 24)), tie[2]]
    v = results.verdict(loss, "sift-0.001")  # registered images decide where they differ: 25 against 24
    assert v["winner"] == "sift-0.001" and v["measure"] == "registered" and v["spread_pct"] == 0.0 and v["decided"]
    assert "does not earn its keep" in results.summarise(loss, "sift-0.001")["text"]
    one = [_variant("original", "original", images), _variant("he", "enhanced", images, points3D=150),
           _variant("sift-0.001", "control", images, points3D=146)]
    v = results.verdict(one, "sift-0.001")
    assert v["seeds"] == 1 and v["spread_pct"] is None and v["decided"] is None
    assert "from one seed (run with --repeats 3" in results.summarise(one, "sift-0.001")["text"]
    assert all(v["decided"] == (abs(v["margin_pct"]) > v["spread_pct"]) for v in
               (results.verdict(x, "sift-0.001") for x in (tie, win, loss)))
