"""tiepoint tune: the sample, the ranking, compare --auto, and resume."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from tiepoint.experiment.tune import (Candidate, NoAnswer, Sample, answered, choose_sample, first_round,
                                      detector_round, full_candidates, rank, sample_image_size, second_round,
                                      spearman)
from tiepoint.sfm import pairs as P

pycolmap.logging.minloglevel = 2


def ring(names):
    """Weighted neighbours by name distance on a ring, for a retrieval-free test."""
    n = len(names)
    return {P._pair(names[i], names[j]): 100 - min(abs(i - j), n - abs(i - j))
            for i in range(n) for j in range(i + 1, n)}


def test_sample_of_frames_is_spread_windows_of_consecutive_frames():
    names = [f"frame_{i:06d}.jpg" for i in range(0, 3000, 10)]
    s = choose_sample(names, 24, 8, frames=True)
    assert s.how == "frames" and len(s.patches) == 3 and len(s.images) == 24
    order = P.frame_order(names)
    for p in s.patches:  # each patch is 8 consecutive frames
        idx = [order.index(n) for n in p]
        assert idx == list(range(idx[0], idx[0] + 8))
    assert s.patches[0][0] == order[0] and s.patches[-1][-1] == order[-1]  # spread to both ends
    assert len(s.pairs) == 3 * 28 and all(a < b for a, b in s.pairs)


def test_sample_with_gps_is_compact_patches_spread_over_the_block():
    rng = np.random.default_rng(0)
    names, pos = [], {}
    for r in range(10):
        for c in range(20):
            n = f"DJI_{r * 20 + c:04d}.JPG"
            names.append(n)
            pos[n] = np.array([c * 20.0 + rng.normal(0, 1), r * 30.0 + rng.normal(0, 1), 100.0])
    s = choose_sample(names, 24, 8, positions=pos)
    assert s.how == "gps" and len(s.images) == 24 and len(s.patches) >= 3  # the size asked for, not a patch more
    centre = np.mean([pos[n][:2] for n in names], axis=0)
    first = np.array([pos[n][:2] for n in s.patches[0]])
    assert np.linalg.norm(first.mean(0) - centre) < 40  # the first patch sits in the middle
    for p in s.patches:  # each patch is a seed and its 7 nearest: within two image spacings
        xy = np.array([pos[n][:2] for n in p])
        assert np.max(np.linalg.norm(xy - xy[0], axis=1)) < 2 * 30 + 5
    seeds = np.array([pos[p[0]][:2] for p in s.patches[1:]])
    assert np.min(np.linalg.norm(seeds - centre, axis=1)) > 150  # later seeds are far from the middle
    assert s.pairs == sorted({pr for p in s.patches for pr in P.exhaustive(p)})


def test_sample_of_an_unordered_set_follows_its_neighbours():
    names = sorted(f"img{i:03d}.jpg" for i in range(60))
    s = choose_sample(names, 16, 8, neighbours=ring(names))
    assert s.how == "appearance" and len(s.patches) == 2 and len(s.images) == 16
    assert s.patches[0][0] == names[15] and s.patches[1][0] == names[45]  # seeds evenly spaced by name
    assert set(s.patches[0]) == {names[i] for i in range(11, 19)}  # the seed and its 7 nearest on the ring


def test_the_last_patch_is_cut_to_the_sample_size_by_hand():
    from tiepoint.experiment.tune import _trim

    first, second = list("abcdefgh"), list("ijcdklmn")  # c and d are in both
    assert _trim([first, second], 12) == [first, list("ijcdkl")]  # 12 images; c, d kept: pairs, not images
    assert _trim([first, second], 9) == [first, list("icd")]  # one new image, with c and d: a patch of 3
    assert _trim([first, list("ijkl")], 9) == [first, list("ijk")]  # at least 3 in a patch: 11, not 9
    assert _trim([first, second, list("opqr")], 14) == [first, second]  # full (c, d twice): later patches go
    s = choose_sample([f"{i:02d}.jpg" for i in range(20)], 12, 8, positions={
        f"{i:02d}.jpg": np.array([i % 5 * 10.0, i // 5 * 10.0, 0.0]) for i in range(20)})
    assert len(s.images) == 12 and len(s.patches) == 2  # the demo survey's shape: 12 of 20 (it drew 15 of 20)
    assert len(set(s.patches[1]) - set(s.patches[0])) == 4  # four new, with those of the first it overlaps


def test_small_sets_are_sampled_whole():
    names = [f"{i}.jpg" for i in range(10)]
    s = choose_sample(names, 12, 8)
    assert s.how == "all" and s.images == sorted(names) and len(s.pairs) == 45


def test_rank_gates_on_the_joined_images_then_orders_by_tracks():
    rows = [{"name": "a", "connected": 10, "tracks": 50.0, "keypoints": 900},
            {"name": "b", "connected": 12, "tracks": 30.0, "keypoints": 2000},  # the most keypoints that pass
            {"name": "c", "connected": 12, "tracks": 40.0, "keypoints": 400},
            {"name": "d", "connected": 0, "tracks": 0.0, "keypoints": 0},
            {"name": "e", "connected": 5, "tracks": 99.0, "keypoints": 5000},  # 5 < 0.5 x 12: fails the gate
            {"name": "f", "connected": 6, "tracks": 10.0, "keypoints": 100}]  # half: passes
    ranked = rank(rows)
    assert [r["name"] for r in ranked] == ["a", "c", "b", "f", "e", "d"]  # by keypoints it would be b, a, c
    assert [r["passes"] for r in ranked] == [True, True, True, True, False, False]
    scores = [r["score"] for r in ranked]
    assert scores == sorted(scores, reverse=True) and scores[-1] == 0 and scores[0] <= 1
    assert ranked[0]["score"] == pytest.approx((1 + 50 / 99) / 2)  # by hand: 0.7525
    assert ranked[1]["score"] == pytest.approx((1 + 40 / 99) / 2)
    assert ranked[4]["score"] == pytest.approx(0.5)  # the most tracks, but its matches do not hold together
    tie = rank([{"name": n, "connected": 5, "tracks": 10.0, "keypoints": 10} for n in "xy"])
    assert [r["name"] for r in tie] == ["x", "y"]  # ties keep the candidates' order
    tie = rank([{"name": n, "connected": 5, "tracks": 10.0, "keypoints": k} for n, k in (("x", 10), ("y", 11))])
    assert [r["name"] for r in tie] == ["y", "x"]  # equal tracks: the more keypoints first
    few = rank([{"name": "x", "connected": 2, "tracks": 10.0, "keypoints": 1}])
    assert few[0]["passes"] is False  # two images joined are not a reconstruction: the gate wants 3


def test_noise_keypoints_lose_to_tracks():
    """The failure the rule replaces (issue 26): on a night scene the
    candidate that amplifies noise most detects the most keypoints and
    matches least.  Keypoints put it first; tracks put it last."""
    rows = [{"name": "noisy", "connected": 12, "tracks": 8.0, "keypoints": 9333},
            {"name": "clean", "connected": 12, "tracks": 24.0, "keypoints": 3100}]
    assert [r["name"] for r in rank(rows)] == ["clean", "noisy"]


def test_keypoints_count_over_every_sample_image():
    from tiepoint.experiment.tune import sample_keypoints

    assert sample_keypoints({"a": 100, "b": 300}, ["a", "b"]) == 200
    # an image the candidate lost counts as none found: 400 / 4, not the mean 200 of the two that worked
    assert sample_keypoints({"a": 100, "b": 300, "x": 9999}, ["a", "b", "c", "d"]) == 100  # x: not a sample image
    assert sample_keypoints({}, []) == 0


def test_a_ranking_near_the_extraction_limit_is_flagged():
    from tiepoint.experiment.tune import near_limit

    rows = [{"keypoints": 6000.0}, {"keypoints": 6143.9}]
    assert near_limit(rows, 8192) is None  # below 0.75 x 8192 = 6144
    rows.append({"keypoints": 6144.0})
    w = near_limit(rows, 8192)
    assert "6,144 keypoints per image" in w and "--max-features 8,192" in w and "compare --auto" in w
    assert near_limit([{"keypoints": 8815.0}], 8192)  # SIFT's second orientations pass the limit: brighton
    assert near_limit([], 8192) is None and near_limit(rows, 0) is None


def test_the_report_shows_a_tunes_warnings():
    from tiepoint.experiment.results import tune_markdown

    tuned = {"sample": {"how": "all", "patches": [["a", "b", "c"]], "images": ["a", "b", "c"], "of": 3, "pairs": 3},
             "seconds": 1.0, "ranking": [{"name": "original", "peak_threshold": 0.0067, "registered": 3,
                                         "keypoints": 8000, "observations": 10, "points3D": 5, "score": 1.0}],
             "warnings": ["the sample's features are near the extraction's limit"]}
    text = "\n".join(tune_markdown(tuned))
    assert "Warning: the sample's features are near the extraction's limit." in text
    assert "Warning" not in "\n".join(tune_markdown({**tuned, "warnings": []}))
    assert "Warning" not in "\n".join(tune_markdown({k: v for k, v in tuned.items() if k != "warnings"}))
    assert "Warning" not in "\n".join(tune_markdown({**tuned, "warnings": "abc"}))  # a hand-edited file: not a list

    from tiepoint.report.html import _tune_section

    page = _tune_section({**tuned, "warnings": ["near <script>alert(1)</script> the limit", 7]}, None)
    assert "<p class='warning'>Warning: near &lt;script&gt;alert(1)&lt;/script&gt; the limit.</p>" in page
    assert "<script>" not in page and page.count("Warning") == 1  # escaped; what is not text is left out


def test_candidates_and_the_refine_rounds():
    first = first_round()
    names = [c.name for c in first]
    assert names[:4] == ["original", "sift-0.004", "sift-0.002", "sift-0.001"]
    assert {"he", "clahe", "amce", "proposed"} <= set(names)
    wide = first_round("wide")
    assert len(wide) > len(first) + 5 and len({(c.pipeline, c.peak_threshold) for c in wide}) == len(wide)
    base = first[0].peak_threshold
    ranked = [{"name": "amce", "pipeline": "p-amce", "peak_threshold": base, "passes": True},
              {"name": "sift-0.001", "pipeline": "", "peak_threshold": 0.001, "passes": True},
              {"name": "clahe", "pipeline": "p-clahe", "peak_threshold": base, "passes": True},
              {"name": "original", "pipeline": "", "peak_threshold": base, "passes": False}]
    extra = [c.name for c in second_round(ranked, first, base)]
    assert extra[0] == "amce+sift-0.001" and "amce-clahe-first" in extra and "clahe+sift-0.001" in extra
    assert "clahe-clip2" in extra and not any("dsp" in n for n in extra)
    # where the original's own threshold beats the sweep: no lowered threshold
    flat = [ranked[3], ranked[0], ranked[2], ranked[1]]
    assert not any("+sift-" in c.name for c in second_round(flat, first, base))
    # the detector round: DSP-SIFT for the best two and the best without an enhancement, each at its threshold
    det = detector_round(ranked, first)
    assert [c.name for c in det] == ["amce+dsp", "sift-0.001+dsp"]  # the control is the second best here
    assert det[1] == Candidate("sift-0.001+dsp", "", 0.001, (("dsp", True),))
    three = detector_round([ranked[0], ranked[2], ranked[1]], first)
    assert [c.name for c in three] == ["amce+dsp", "clahe+dsp", "sift-0.001+dsp"]
    assert not detector_round([{**ranked[3]}], first)  # a candidate that fails the gate gets none
    assert not any("half" in c.name for c in det)  # small images: not read at half size (it lost there)
    large = {c.name: c for c in detector_round(ranked, first, size=1600)}
    assert large["amce+half"].detector == (("max_image_size", 800),)
    with pytest.raises(ValueError, match="unknown method"):
        first_round(methods=["sharpen"])


def test_full_candidates_are_the_original_the_top_and_the_control():
    doc = {"ranking": [{"name": n, "pipeline": p, "peak_threshold": t} for n, p, t in (
        ("amce+sift-0.001", "x", 0.001), ("amce", "x", 0.0067), ("sift-0.001", "", 0.001),
        ("original", "", 0.0067), ("sift-0.004", "", 0.004))]}
    assert [c["name"] for c in full_candidates(doc, 2)] == ["original", "amce+sift-0.001", "amce", "sift-0.001"]
    assert [c["name"] for c in full_candidates(doc, 3)] == ["original", "amce+sift-0.001", "amce", "sift-0.001"]


def test_the_sample_is_read_as_the_full_run_reads_the_images():
    assert sample_image_size(3200) == 3200  # images of unknown size: the full run's limit
    assert sample_image_size(3200, 6000) == 3200  # a 24 MP camera at the default run
    assert sample_image_size(800, 4272) == 800  # copr's validation: COLMAP reads them at 800 px
    assert sample_image_size(3200, 500) == 500  # lom: their own size (COLMAP never enlarges)


def test_long_side_reads_headers_and_passes_over_what_it_cannot_read(tmp_path):
    from PIL import Image

    from tiepoint.io.images import long_side

    Image.new("RGB", (320, 480)).save(tmp_path / "portrait.jpg")
    Image.new("RGB", (640, 100)).save(tmp_path / "wide.png")
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8 not much")
    assert long_side(tmp_path, ["portrait.jpg", "wide.png", "broken.jpg"]) == 640
    assert long_side(tmp_path, ["broken.jpg"]) is None


def test_a_ranking_where_nothing_joined_is_no_answer():
    sample = Sample("all", [list("abcd")], [])
    answered([{"connected": 0}, {"connected": 3}], sample)  # three images joined: an answer
    with pytest.raises(NoAnswer, match="at best 2 of its 4 images"):
        answered([{"connected": 2}, {"connected": 0}], sample)


def test_spearman_by_hand():
    assert spearman(list("abcd"), list("abcd")) == 1.0
    assert spearman(list("abcd"), list("dcba")) == -1.0
    assert spearman(list("abcd"), list("bacd")) == pytest.approx(1 - 6 * 2 / (4 * 15))


# ------------------------------------------------------------ real COLMAP runs


def _tune(survey_dark, ws, *extra):
    return [sys.executable, "-m", "tiepoint", "tune", str(survey_dark), str(ws), "--methods", "clahe",
            "--pipeline", "dim=gamma g=3", "--sample", "8", "--patch", "4", "--no-refine", "--jobs", "1", *extra]


@pytest.mark.slow
def test_tune_ranks_a_survey_where_the_answer_is_known(survey, tmp_path):
    """On the dark survey CLAHE beats the dark originals (as the full
    experiment shows) and darkening them further (gamma 3) loses every
    image; with one process or two, and resumed, the same ranking."""
    r = subprocess.run(_tune(survey.dark, tmp_path / "ws", "--json"), capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc == json.loads((tmp_path / "ws" / "tune.json").read_text())
    order = [x["name"] for x in doc["ranking"]]
    assert order[0] == "clahe" and order[-1] == "dim" and order.index("clahe") < order.index("original")
    assert doc["choice"]["name"] == "clahe" and doc["choice"]["pipeline"].startswith("clahe")
    assert doc["ranking"][-1]["connected"] < 3 and doc["ranking"][-1]["passes"] is False
    assert doc["ranking"][0]["connected"] >= 4 and doc["ranking"][0]["tracks"] > doc["ranking"][-1]["tracks"]
    assert len(doc["sample"]["images"]) == 8 and doc["sample"]["of"] == 12 and doc["seconds"] > 0
    assert doc["warnings"] == []  # a few hundred keypoints per image, far from --max-features
    assert "choice: clahe" in r.stderr and "SIFT peak threshold" in r.stderr
    assert not list((tmp_path / "ws" / "tune" / "variants").glob("*/sparse*"))  # nothing is mapped
    two = subprocess.run(_tune(survey.dark, tmp_path / "two", "--json", "--jobs", "2"), capture_output=True,
                         text=True, timeout=900)
    assert two.returncode == 0, two.stderr
    measures = lambda d: [{k: x[k] for k in ("name", "connected", "tracks", "keypoints", "score")}
                          for x in d["ranking"]]
    assert measures(json.loads(two.stdout)) == measures(doc)
    again = subprocess.run(_tune(survey.dark, tmp_path / "ws", "--json"), capture_output=True, text=True,
                           timeout=900)
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["ranking"] == doc["ranking"]


@pytest.mark.slow
def test_the_sample_reads_the_images_whole_and_takes_features_in_a_window(survey, tmp_path):
    """The survey's 640 x 480 images: the sample reads them as the full run
    does (640 px) and takes features in the centred window of half their
    width and height, with the cap scaled by its area; --sample-window 1
    takes the whole image."""
    cmd = [sys.executable, "-m", "tiepoint", "tune", str(survey.dark), str(tmp_path / "ws"), "--methods", "clahe",
           "--sample", "4", "--patch", "4", "--no-refine", "--jobs", "2", "--json"]
    small = subprocess.run(cmd, capture_output=True, text=True, timeout=900)  # the default
    assert small.returncode == 0, small.stderr
    doc = json.loads(small.stdout)
    assert doc["sample"]["image_size"] == 640 and doc["sample"]["window"] == 0.5
    assert "read at up to 640 px, features in a centred window of 50 % of their width and height" in small.stderr
    assert doc["options"]["sfm"]["max_image_size"] == 3200  # what the full run would use is kept
    assert len(doc["ranking"]) == 5
    db = pycolmap.Database.open(tmp_path / "ws" / "tune" / "variants" / "clahe" / "database.db")
    try:
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        for im in db.read_all_images():
            cam = cams[im.camera_id]
            assert (cam.width, cam.height) == (640, 480)  # the whole image's camera
            xy = np.asarray(db.read_keypoints(im.image_id))[:, :2]
            assert len(xy) and xy[:, 0].min() >= 160 and xy[:, 0].max() <= 480  # inside the window
            assert xy[:, 1].min() >= 120 and xy[:, 1].max() <= 360
    finally:
        db.close()
    whole = subprocess.run(cmd[:5] + [str(tmp_path / "whole")] + cmd[6:] + ["--sample-window", "1"],
                           capture_output=True, text=True, timeout=900)
    assert whole.returncode == 0, whole.stderr
    full = json.loads(whole.stdout)
    kp = lambda d: {r["name"]: r["keypoints"] for r in d["ranking"]}
    assert all(kp(doc)[n] < kp(full)[n] for n in kp(doc))  # a quarter of the frame, fewer features
    for flag, value, why in (("--sample-image-size", "-5", "sample-image-size"),
                             ("--sample-image-size", "3201", "from 64 px to the full run's --max-image-size (3200)"),
                             ("--sample-window", "0.05", "sample-window"), ("--sample-window", "1.5", "sample-window")):
        out = subprocess.run(cmd + [flag, value], capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and why in out.stderr, (flag, value, out.stderr)
    # 64 px: SIFT finds too little for any candidate's matches to hold together; a clear failure, not an
    # arbitrary choice, and the earlier run's tune.json in the same workspace goes, since it answers for other options
    assert (tmp_path / "ws" / "tune.json").exists()
    none = subprocess.run(cmd + ["--sample-image-size", "64"], capture_output=True, text=True, timeout=900)
    assert none.returncode == 1 and "no candidate's verified matches joined the sample" in none.stderr
    assert none.stdout == "" and not (tmp_path / "ws" / "tune.json").exists()
    # a --max-features the sample's features reach: the ranking is flagged, in the log and in tune.json
    capped = subprocess.run(cmd + ["--max-features", "256"], capture_output=True, text=True, timeout=900)
    assert capped.returncode == 0, capped.stderr
    flagged = json.loads(capped.stdout)
    assert flagged["warnings"] and "near the extraction's limit" in flagged["warnings"][0]
    assert "tune: warning: the sample's features are near the extraction's limit" in capped.stderr
    assert all(r["keypoints"] <= 2 * 64 for r in flagged["ranking"])  # the window's cap, 256 / 4, with orientations


def _pool_workers(pid):
    """The processes a run's process pool started (spawned children, not its resource tracker)."""
    out = []
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        try:
            if b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes():
                out.append(int(child))
        except OSError:
            pass
    return out


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads a process's children from /proc (Linux)")
def test_a_sample_process_killed_ends_the_tune_in_one_line_and_it_resumes(survey, tmp_path):
    """kill -9 of one of the pool's processes (as the kernel's out-of-memory
    killer would): exit 1 with a one-line reason, not a traceback; the rerun
    finishes with the ranking of a run never disturbed."""
    ws = tmp_path / "ws"
    cmd = _tune(survey.dark, ws, "--jobs", "2", "--json")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not list((ws / "tune" / "variants").glob("*/stages.json")):
        time.sleep(0.05)
    workers = _pool_workers(proc.pid)
    assert workers and proc.poll() is None
    os.kill(workers[0], signal.SIGKILL)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 1 and out == "", err
    assert "tiepoint: a process running the sample died (killed by a signal, or by the system for memory)" in err
    assert "Traceback" not in err and not (ws / "tune.json").exists()
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stderr
    clean = subprocess.run(_tune(survey.dark, tmp_path / "clean", "--json"), capture_output=True, text=True,
                           timeout=900)
    pick = lambda r: [(x["name"], x["connected"], x["tracks"]) for x in json.loads(r.stdout)["ranking"]]
    assert pick(again) == pick(clean)


@pytest.mark.slow
def test_killed_tune_resumes_to_the_same_ranking(survey, tmp_path):
    ws = tmp_path / "ws"
    proc = subprocess.Popen(_tune(survey.dark, ws), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 600
    done = lambda: [p for p in (ws / "tune" / "variants").glob("*/stages.json") if '"match"' in p.read_text()]
    while time.time() < deadline and len(done()) < 2 and proc.poll() is None:
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = {p.parent.name: json.loads(p.read_text())["match"] for p in done()}
    assert finished and not (ws / "tune.json").exists()
    r = subprocess.run(_tune(survey.dark, ws, "--json"), capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    for name, rec in finished.items():  # finished candidates were not redone
        assert json.loads((ws / "tune" / "variants" / name / "stages.json").read_text())["match"] == rec
    clean = subprocess.run(_tune(survey.dark, tmp_path / "clean", "--json"), capture_output=True, text=True,
                           timeout=900)
    assert [(x["name"], x["connected"], x["tracks"]) for x in doc["ranking"]] == \
        [(x["name"], x["connected"], x["tracks"]) for x in json.loads(clean.stdout)["ranking"]]


@pytest.mark.slow
def test_compare_auto_runs_the_top_the_original_and_the_control(survey, tmp_path, capsys):
    from tiepoint.cli import main

    ws = tmp_path / "ws"
    rc = main(["compare", str(survey.dark), str(ws), "--auto", "--top", "1", "--methods", "clahe",
               "--pipeline", "dim=gamma g=3", "--sample", "8", "--patch", "4", "--no-refine", "--jobs", "2",
               "--no-report"])
    assert rc == 0
    doc = json.loads((ws / "results.json").read_text())
    tuned = json.loads((ws / "tune.json").read_text())
    assert doc["tune"] == tuned
    names = [v["name"] for v in doc["variants"]]
    control = next(r["name"] for r in tuned["ranking"] if not r["pipeline"] and r["name"] != "original")
    assert names == ["original", tuned["ranking"][0]["name"], control] or \
        names == ["original", tuned["ranking"][0]["name"]]  # the top candidate may be the control itself
    assert doc["control"] == control
    check = doc["tune_check"]
    assert check["choice"] == tuned["choice"]["name"] and set(check["full_order"]) == set(names)
    assert -1 <= check["spearman"] <= 1 and check["choice_full_rank"] >= 1
    assert "Tune" in (ws / "tables.md").read_text()
    err = capsys.readouterr().err
    assert "compare --auto: tune took" in err and "to enhance, extract and match at the sample's pace" in err
    assert "left at this pace" in err  # said as each full variant but the last finishes


@pytest.mark.slow
def test_a_resumed_tune_keeps_the_time_of_the_run_that_computed_it(survey, tmp_path):
    """Issue 26, item 5: a resumed tune overwrote 47 s with 2.5 s, and the
    report printed 2 s."""
    first = subprocess.run(_tune(survey.dark, tmp_path / "ws", "--json"), capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stderr
    a = json.loads(first.stdout)
    again = subprocess.run(_tune(survey.dark, tmp_path / "ws", "--json"), capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stderr
    b = json.loads(again.stdout)
    assert b["resumed"] is True and b["seconds"] == a["seconds"] and b["stage_seconds"] == a["stage_seconds"]
    assert b["resume_seconds"] < a["seconds"] and b["ranking"] == a["ranking"]


def test_the_full_runs_are_estimated_from_the_samples_pace_by_hand(tmp_path):
    """compare --auto says how long its full runs will take: per candidate
    the enhancement per image as on the sample, the extraction per image
    over the window's share of the pixels, the matching per pair over the
    share of the features."""
    from tiepoint.experiment.options import ExperimentOptions
    from tiepoint.experiment.tune import full_estimate
    from tiepoint.experiment.workspace import Workspace
    from tiepoint.sfm.reconstruct import SfmOptions

    ws = Workspace(tmp_path / "ws")
    folder = ws.tune / "variants" / "clahe"
    folder.mkdir(parents=True)
    (folder / "stages.json").write_text(json.dumps({"enhance": {"seconds": 2.0}, "extract": {"seconds": 4.0},
                                                    "match": {"seconds": 1.0}}))
    tuned = {"sample": {"images": list("abcd"), "pairs": 6, "window": 0.5, "of": 10}}
    opts = ExperimentOptions(jobs=1, sfm=SfmOptions())
    # 10 images, exhaustive: 45 pairs. 2 / 4 x 10 = 5; 4 / 4 / 0.25 x 10 = 40; 1 / 6 / 0.25 x 45 = 30
    assert full_estimate(ws, tuned, 10, [{"name": "clahe"}], opts) == pytest.approx(75)
    big = full_estimate(ws, tuned, 200, [{"name": "clahe"}], ExperimentOptions(jobs=1, sfm=SfmOptions(neighbours=12)))
    assert big == pytest.approx(2 / 4 * 200 + 4 / 4 / 0.25 * 200 + 1 / 6 / 0.25 * 200 * 12)  # spatial: 12 each
    every = full_estimate(ws, tuned, 200, [{"name": "clahe"}],
                          ExperimentOptions(jobs=1, sfm=SfmOptions(matcher="exhaustive")))
    assert every == pytest.approx(2 / 4 * 200 + 4 / 4 / 0.25 * 200 + 1 / 6 / 0.25 * 200 * 199 / 2)
    assert full_estimate(ws, tuned, 10, [{"name": "clahe"}, {"name": "he"}], opts) is None  # he has no record
    for bad in ("soon", None, float("nan"), -1):
        (folder / "stages.json").write_text(json.dumps({"extract": {"seconds": bad}, "match": {"seconds": 1.0}}))
        assert full_estimate(ws, tuned, 10, [{"name": "clahe"}], opts) is None  # edited by hand: no estimate


def test_the_estimate_counts_the_reads_and_enhancements_the_sample_shared_by_hand(tmp_path):
    """A candidate that read the images an earlier one made has no
    enhancement of its own: the full run will enhance, so the maker's
    seconds count; the reads (whole images, whatever the window) count
    once per image, not over the window's share, and the kept reads it
    took at what they cost when made; a read record that is not a number
    counts nothing."""
    from tiepoint.experiment.options import ExperimentOptions
    from tiepoint.experiment.tune import full_estimate
    from tiepoint.experiment.workspace import Workspace
    from tiepoint.sfm.reconstruct import SfmOptions

    ws = Workspace(tmp_path / "ws")
    for name, st in (("he", {"enhance": {"seconds": 2.0}, "extract": {"seconds": 4.0, "reads": 2.0, "kept_reads": 0.0},
                             "match": {"seconds": 1.0}}),
                     ("he+dsp", {"extract": {"seconds": 6.0, "reads": 0.0, "kept_reads": 2.0},
                                 "match": {"seconds": 1.0}})):
        (ws.tune / "variants" / name).mkdir(parents=True)
        (ws.tune / "variants" / name / "stages.json").write_text(json.dumps(st))
    tuned = {"sample": {"images": list("abcd"), "pairs": 6, "window": 0.5, "of": 10},
             "ranking": [{"name": "he+dsp", "pipeline": "he"}, {"name": "he", "pipeline": "he"}]}
    opts = ExperimentOptions(jobs=1, sfm=SfmOptions())
    # he: 2 / 4 x 10 = 5; (4 - 2) / 4 / 0.25 x 10 = 20; 2 / 4 x 10 = 5; 1 / 6 / 0.25 x 45 = 30
    assert full_estimate(ws, tuned, 10, [{"name": "he", "pipeline": "he"}], opts) == pytest.approx(60)
    # he+dsp: he's enhancement 5; 6 / 4 / 0.25 x 10 = 60; the kept reads 2 / 4 x 10 = 5; 30
    assert full_estimate(ws, tuned, 10, [{"name": "he+dsp", "pipeline": "he"}], opts) == pytest.approx(100)
    st = json.loads((ws.tune / "variants" / "he+dsp" / "stages.json").read_text())
    st["extract"].update(reads="soon", kept_reads=float("nan"))
    (ws.tune / "variants" / "he+dsp" / "stages.json").write_text(json.dumps(st))
    assert full_estimate(ws, tuned, 10, [{"name": "he+dsp", "pipeline": "he"}], opts) == pytest.approx(95)


def test_a_tune_resumed_with_other_jobs_keeps_the_time_of_the_run_that_computed_it():
    """Found by the eighth stop's attack: ``tune --jobs 1`` (42 s), then
    ``compare --auto`` (two jobs) printed "tune took 3 s" and wrote 2.9 s
    into tune.json, because the options compared held ``jobs`` and COLMAP's
    threads, which change the speed and not the measures.  Any option that
    changes the result still makes it a different tune."""
    from tiepoint.experiment.tune import _kept_time

    opts = {"window": 0.5, "jobs": 1, "sfm": {"threads": 1, "peak_threshold": 0.0067}}
    before = {"version": 7, "options": opts, "rounds": [["a"]], "sample": {"images": ["x"]},
              "seconds": 42.3, "stage_seconds": {"sample": 30.5}}

    def resumed(**changed):
        o = {**opts, "jobs": 2, "sfm": {**opts["sfm"], "threads": 2}, **changed}
        doc = {"version": 7, "options": o, "rounds": [["a"]], "sample": {"images": ["x"]},
               "seconds": 2.9, "stage_seconds": {"sample": 0.1}}
        _kept_time(doc, before, 0.0)
        return doc

    doc = resumed()
    assert doc["seconds"] == 42.3 and doc["resume_seconds"] == 2.9 and doc["stage_seconds"] == {"sample": 30.5}
    assert resumed(window=1.0)["seconds"] == 2.9  # another window: another tune, its own time
    other = resumed(sfm={"threads": 2, "peak_threshold": 0.004})
    assert other["seconds"] == 2.9 and "resumed" not in other
