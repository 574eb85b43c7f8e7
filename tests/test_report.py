"""report.html from a small real experiment: its numbers are results.json's,
it is self-contained, and a real headless browser loads every image with
the network off."""

import json
import math
import re
import shutil
import subprocess

import pytest

from tiepoint.experiment import results
from tiepoint.report.html import build_report

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def report(experiment):
    ws, _, _ = experiment
    path = build_report(ws)
    return ws, path, path.read_text(encoding="utf-8"), json.loads((ws / "results.json").read_text())


def test_numbers_equal_results_json(report):
    _, _, text, doc = report
    cells = re.findall(r'data-variant="([^"]+)" data-key="([^"]+)" class="[^"]*" data-value="([^"]*)"', text)
    by = {v["name"]: v for v in doc["variants"]}
    assert len(cells) == len(by) * 9
    for name, key, value in cells:
        want = by[name][key]
        if value == "null":
            assert want is None or (isinstance(want, float) and math.isnan(want))
        else:
            assert float(value) == pytest.approx(want, rel=0, abs=0), (name, key)
    acc = re.findall(r'data-variant="([^"]+)" data-acc="([^"]+)" class="[^"]*" data-value="([^"]*)"', text)
    assert len(acc) == len(by) * 5
    for name, key, value in acc:
        assert float(value) == by[name]["accuracy"][key], (name, key)
    assert doc["summary"]["text"] in text.replace("&#x27;", "'")
    assert re.search(r"This report took [0-9.]+ s", text)  # said on the page: the report writes nothing else


def _shown(text):
    """The report's visible text: no exact values kept for checks, no images, no options dump."""
    text = re.sub(r'data-value="[^"]*"|src="data:[^"]+"|<pre>.*?</pre>|<style>.*?</style>|<script>.*?</script>', "",
                  text, flags=re.S)
    return re.sub(r"<meta[^>]+>", "", text)


def test_units_formats_and_ties(report, experiment):
    ws, _, text, doc = report
    shown = _shown(text)
    md = (ws / "tables.md").read_text()
    for out in (shown, md):
        # no number with four or more significant decimals (a SIFT threshold of 0.00667 has three)
        assert not re.search(r"\d\.0*[1-9]\d{3}", out), re.search(r".{40}\d\.0*[1-9]\d{3}.{20}", out)
        assert "(px)" in out and "(s)" in out and re.search(r"Check point RMSE XY \((cm|m)\)", out)
    for key, names in doc["summary"]["winners"].items():
        said = results.winner_text(names, doc["variants"])
        assert f"<li>Best {results.WINNER_ROWS[key].short}: {said}</li>" in text
        assert f"- best {results.WINNER_ROWS[key].short}: {said}" in md
    assert text.count('alt="DSM"') == len(doc["variants"]) and text.count(", cell ") == 2 * len(doc["variants"])
    assert results.EDGE_NOTE in text


def test_self_contained(report):
    _, _, text, _ = report
    assert not re.search(r'(src|href)\s*=\s*["\'](?!data:)', text)  # every src/href is a data URI
    assert "http://" not in text.split("<pre>")[0] and "https://" not in text
    assert text.count("<img ") >= 6
    for section in ("Summary", "Reconstruction", "Image quality", "Before and after",
                    "Check points, DSM and orthophoto", "Per image",
                    "Sparse clouds", "Reproduce"):
        assert f"<h2>{section}</h2>" in text


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    pytest.skip("no Chromium here (.ci/run installs Debian's chromium package)")


def test_headless_browser_loads_everything_offline(report, tmp_path):
    ws, path, _, _ = report
    chrome = _chromium()
    flags = [chrome, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
             "--disable-background-networking", "--disable-component-update", "--no-first-run",
             "--disable-features=NetworkTimeServiceQuerying,OptimizationHints,Translate,MediaRouter",
             "--host-resolver-rules=MAP * ~NOTFOUND", f"--log-net-log={tmp_path / 'net.json'}",
             "--virtual-time-budget=10000", "--window-size=1280,6000"]
    dom = subprocess.run(flags + ["--dump-dom", path.as_uri()], capture_output=True, text=True, timeout=120)
    m = re.search(r'data-images-loaded="(\d+)/(\d+)"', dom.stdout)
    assert m, dom.stderr[-2000:]
    assert m.group(1) == m.group(2) and int(m.group(2)) >= 6
    assert 'data-blocked="0"' in dom.stdout  # the page tried to fetch nothing
    net = (tmp_path / "net.json").read_text(errors="replace")
    outside = set(re.findall(r'"url":"((?:https?|wss?|ftp)://[^"]+)"', net))
    # the browser's own services (clock, updates) are not the page's requests
    outside = {u for u in outside if not re.match(r"https?://[^/]*(google\.com|gvt1\.com|googleapis\.com)/", u)}
    assert not outside, outside
    shot = ws / "report.png"
    subprocess.run(flags + [f"--screenshot={shot}", path.as_uri()], capture_output=True, timeout=120)
    assert shot.exists() and shot.stat().st_size > 10_000
