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
                                      full_candidates, gate_status, needs, rank, refine_needs, sample_image_size,
                                      second_round, spearman, to_map)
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


def test_rank_gates_on_registration_then_orders_by_keypoints():
    rows = [{"name": "a", "registered": 10, "keypoints": 1000, "observations": 900},
            {"name": "b", "registered": 12, "keypoints": 700, "observations": 2000},  # the most tie points
            {"name": "c", "registered": 12, "keypoints": 800, "observations": 400},
            {"name": "d", "registered": 0, "keypoints": 0, "observations": 0},
            {"name": "e", "registered": 5, "keypoints": 5000, "observations": 5000},  # 5 < 0.5 x 12: fails the gate
            {"name": "f", "registered": 6, "keypoints": 300, "observations": 100}]  # half: passes
    ranked = rank(rows)
    assert [r["name"] for r in ranked] == ["a", "c", "b", "f", "e", "d"]  # keypoints x observations: b, a, c
    assert [r["passes"] for r in ranked] == [True, True, True, True, False, False]
    scores = [r["score"] for r in ranked]
    assert scores == sorted(scores, reverse=True) and scores[-1] == 0 and scores[0] <= 1
    assert ranked[0]["score"] == pytest.approx((1 + 1000 / 5000) / 2)  # by hand: 0.6
    assert ranked[1]["score"] == pytest.approx((1 + 800 / 5000) / 2)
    assert ranked[4]["score"] == pytest.approx(0.5)  # the most keypoints, but below the gate
    tie = rank([{"name": n, "registered": 5, "keypoints": 10, "observations": 10} for n in "xy"])
    assert [r["name"] for r in tie] == ["x", "y"]  # ties keep the candidates' order
    tie = rank([{"name": n, "registered": 5, "keypoints": 10, "observations": o} for n, o in (("x", 10), ("y", 11))])
    assert [r["name"] for r in tie] == ["y", "x"]  # equal keypoints: the more tie points first


def _rows(*specs):
    """Rows of name, keypoints, registered (None: not mapped), pipeline."""
    return [{"name": n, "keypoints": k, "registered": g, "observations": None if g is None else 10 * g,
             "pipeline": p, "peak_threshold": 0.0067} for n, k, g, p in specs]


def test_gate_status_by_hand():
    # a sample of 10 images, a gate of half: 5 or more passes whatever the rest register, and so does 3 of 6 only
    # once every row is mapped
    rows = _rows(("a", 9, 5, ""), ("b", 8, 4, ""), ("c", 7, None, ""), ("d", 6, 1, ""))
    assert gate_status(rows, 10) == [True, None, None, False]  # d: 1 < 0.5 x 5, the best mapped so far
    rows[2]["registered"] = 9  # c maps: b (4 < 4.5) now fails; a still passes
    assert gate_status(rows, 10) == [True, False, True, False]
    small = _rows(("a", 9, 2, ""), ("b", 8, None, ""))
    assert gate_status(small, 4) == [None, None]  # 2 of a 4-image sample is half, but fewer than 3 is no answer
    small[1]["registered"] = 0
    assert gate_status(small, 4) == [True, False]  # all mapped: the gate is half of the best (2), 1


def test_to_map_asks_only_for_what_decides_the_places_by_hand():
    first = [(lambda r: True, 1)]
    rows = _rows(("a", 100, None, "x"), ("b", 90, None, ""), ("c", 80, None, "x"))
    assert to_map(rows, 10, first) == [0]  # the most keypoints: its gate first
    rows[0]["registered"] = 10
    assert to_map(rows, 10, first) == []  # it passes whatever the others register: the first place is a's
    rows[0]["registered"] = 4  # open: 4 of 10 passes only if nothing registers 9 or more
    assert to_map(rows, 10, first) == [1]  # so the next by keypoints is mapped
    rows[1]["registered"] = 10
    assert to_map(rows, 10, first) == []  # a fails (4 < 5) and b passes: b is first
    assert rank(rows)[0]["name"] == "b" and rank(rows)[-1]["name"] == "a"
    # two places among the enhancements: c must be mapped; the threshold row b does not count
    assert to_map(rows, 10, [(lambda r: bool(r["pipeline"]), 2)]) == [2]
    tie = _rows(("a", 100, 10, ""), ("b", 100, None, ""))
    assert to_map(tie, 10, first) == [1]  # equal keypoints go by tie points: both are mapped


def test_rank_places_rows_not_mapped_by_keypoints_as_if_they_passed():
    rows = _rows(("a", 100, 10, ""), ("b", 120, None, ""), ("c", 110, 2, ""), ("d", 90, None, ""))
    ranked = rank(rows)
    assert [r["name"] for r in ranked] == ["b", "a", "d", "c"]  # c fails the gate (2 < 5)
    assert ranked[0]["passes"] is None and ranked[0]["score"] is None
    assert ranked[1]["score"] == pytest.approx((1 + 100 / 120) / 2)  # strength against every row's keypoints


def test_a_mapped_row_whose_pass_is_still_open_claims_neither():
    # 8 images, the original not mapped: c1's 3 passes the best mapped (6) but not the 7 the original may register
    rows = _rows(("c3", 400, 4, ""), ("c4", 400, 2, ""), ("c1", 300, 3, ""), ("c2", 200, 6, "p"),
                 ("original", 100, None, ""))
    got = {r["name"]: (r["passes"], r["score"] is None) for r in rank([dict(r) for r in rows], 8)}
    assert got == {"c3": (True, False), "c2": (True, False), "c1": (None, True), "c4": (False, False),
                   "original": (None, True)}
    assert rank([dict(r) for r in rows])[1]["passes"] is True  # without the sample's size: judged on the mapped


def test_mapping_what_to_map_asks_gives_the_places_of_mapping_everything():
    """Against the rule itself (every row mapped, :func:`rank`), on 3,000
    seeded random rankings with ties in keypoints and in registration:
    mapping only what :func:`to_map` asks for, in its order, gives the same
    candidates in the places each need names, and maps fewer on about half."""
    rng = np.random.default_rng(5)
    fewer = 0
    for trial in range(3000):
        m, images, top = int(rng.integers(2, 13)), int(rng.integers(3, 17)), int(rng.integers(1, 4))
        full = [{"name": "original" if i == 0 else f"c{i}", "keypoints": float(rng.integers(0, 8)) * 100,
                 "registered": int(rng.integers(0, images + 1)), "observations": int(rng.integers(0, 50)),
                 "pipeline": "" if i == 0 or rng.random() < 0.4 else "p", "peak_threshold": 0.0067
                 if rng.random() < 0.6 else 0.001} for i in range(m)]
        wanted = needs(top) + refine_needs(0.0067)
        lazy = [{**r, "registered": None, "observations": None} for r in full]
        while (ask := to_map(lazy, images, wanted)):
            lazy[ask[0]] = dict(full[ask[0]])
        done = rank([dict(r) for r in full])
        got = rank([dict(r) for r in lazy])
        for accepts, k in wanted:
            assert [r["name"] for r in got if accepts(r)][:k] == [r["name"] for r in done if accepts(r)][:k], trial
        fewer += sum(r["registered"] is None for r in lazy) > 0
    assert fewer > 1000  # not a test that mapping everything would pass alone (1,455 of the 3,000 here)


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


def test_candidates_and_the_refine_round():
    first = first_round()
    names = [c.name for c in first]
    assert names[:4] == ["original", "sift-0.004", "sift-0.002", "sift-0.001"]
    assert {"he", "clahe", "amce", "proposed"} <= set(names)
    wide = first_round("wide")
    assert len(wide) > len(first) + 5 and len({(c.pipeline, c.peak_threshold) for c in wide}) == len(wide)
    ranked = [{"name": "amce", "pipeline": "p-amce", "peak_threshold": first[0].peak_threshold},
              {"name": "sift-0.001", "pipeline": "", "peak_threshold": 0.001},
              {"name": "clahe", "pipeline": "p-clahe", "peak_threshold": first[0].peak_threshold},
              {"name": "original", "pipeline": "", "peak_threshold": first[0].peak_threshold}]
    extra = [c.name for c in second_round(ranked, first, first[0].peak_threshold)]
    assert extra[0] == "amce+sift-0.001" and "amce-clahe-first" in extra and "clahe+sift-0.001" in extra
    assert "clahe-clip2" in extra
    with pytest.raises(ValueError, match="unknown method"):
        first_round(methods=["sharpen"])


def test_full_candidates_are_the_original_the_top_and_the_control():
    doc = {"ranking": [{"name": n, "pipeline": p, "peak_threshold": t} for n, p, t in (
        ("amce+sift-0.001", "x", 0.001), ("amce", "x", 0.0067), ("sift-0.001", "", 0.001),
        ("original", "", 0.0067), ("sift-0.004", "", 0.004))]}
    assert [c["name"] for c in full_candidates(doc, 2)] == ["original", "amce+sift-0.001", "amce", "sift-0.001"]
    assert [c["name"] for c in full_candidates(doc, 3)] == ["original", "amce+sift-0.001", "amce", "sift-0.001"]


def test_sample_image_size_is_half_the_full_runs_within_bounds():
    assert sample_image_size(3200) == 1600  # the default run, images of unknown size: 1600 px
    assert sample_image_size(3200, 6000) == 1600  # a 24 MP camera at the default run
    assert sample_image_size(800, 4272) == 400  # copr's validation: COLMAP reads them at 800 px
    assert sample_image_size(3200, 500) == 256  # lom: 250 px would be below the floor
    assert sample_image_size(3200, 640) == 320  # the demo survey
    assert sample_image_size(1000) == 500
    assert sample_image_size(400) == 256  # not below the floor
    assert sample_image_size(3200, 200) == 200  # nor above the size the full run reads them at
    assert sample_image_size(180) == 180


def test_long_side_reads_headers_and_passes_over_what_it_cannot_read(tmp_path):
    from PIL import Image

    from tiepoint.io.images import long_side

    Image.new("RGB", (320, 480)).save(tmp_path / "portrait.jpg")
    Image.new("RGB", (640, 100)).save(tmp_path / "wide.png")
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8 not much")
    assert long_side(tmp_path, ["portrait.jpg", "wide.png", "broken.jpg"]) == 640
    assert long_side(tmp_path, ["broken.jpg"]) is None


def test_a_ranking_where_nothing_reconstructed_is_no_answer():
    sample = Sample("all", [list("abcd")], [])
    answered([{"registered": 0}, {"registered": 3}], sample)  # one model of three images: an answer
    with pytest.raises(NoAnswer, match="at best 2 of its 4 images"):
        answered([{"registered": 2}, {"registered": 0}], sample)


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
    image."""
    # --top 9: every candidate's sample is mapped but the original's, which is not among the first places
    r = subprocess.run(_tune(survey.dark, tmp_path / "ws", "--json", "--top", "9"), capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc == json.loads((tmp_path / "ws" / "tune.json").read_text())
    order = [x["name"] for x in doc["ranking"]]
    assert order[0] == "clahe" and order[-1] == "dim" and order.index("clahe") < order.index("original")
    assert doc["choice"]["name"] == "clahe" and doc["choice"]["pipeline"].startswith("clahe")
    assert all(x["mapped"] for x in doc["ranking"] if x["name"] != "original") and doc["ranking"][-1]["registered"] < 3
    assert len(doc["sample"]["images"]) == 8 and doc["sample"]["of"] == 12 and doc["seconds"] > 0
    assert doc["warnings"] == []  # a few hundred keypoints per image, far from --max-features
    assert "choice: clahe" in r.stderr and "SIFT peak threshold" in r.stderr
    # the default maps only what can change the choice, the next two and the control: the same places
    lazy = subprocess.run(_tune(survey.dark, tmp_path / "lazy", "--json", "--jobs", "2"), capture_output=True,
                          text=True, timeout=900)
    assert lazy.returncode == 0, lazy.stderr
    fewer = json.loads(lazy.stdout)
    places = lambda d: ([x["name"] for x in d["ranking"] if x["name"] != "original"][:2],
                        next(x["name"] for x in d["ranking"] if not x["pipeline"] and x["name"] != "original"))
    assert fewer["choice"] == doc["choice"] and places(fewer) == places(doc)
    assert not all(x["mapped"] for x in fewer["ranking"]) and "candidates mapped on the sample; not" in lazy.stderr
    mapped = lambda d: sum(bool(x["mapped"]) for x in d["ranking"])
    assert mapped(fewer) < mapped(doc) and {"features", "mapping"} <= set(fewer["stage_seconds"])
    # the same answer where every mapping is already on disk (from --top 9): the ranking takes only what it asks for
    again = subprocess.run(_tune(survey.dark, tmp_path / "ws", "--json"), capture_output=True, text=True,
                           timeout=900)
    assert again.returncode == 0, again.stderr
    strip = lambda d: [{k: v for k, v in x.items()} for x in d["ranking"]]
    assert strip(json.loads(again.stdout)) == strip(fewer)


@pytest.mark.slow
def test_sample_features_are_taken_at_the_sample_image_size(survey, tmp_path):
    """The survey's 640 x 480 images: at the default the sample is read at
    half their size, 320 px; --sample-image-size 640 reads it whole, and
    every candidate finds more features (COLMAP keeps the cameras and
    keypoints in the images' own pixels)."""
    cmd = [sys.executable, "-m", "tiepoint", "tune", str(survey.dark), str(tmp_path / "ws"), "--methods", "clahe",
           "--sample", "4", "--patch", "4", "--no-refine", "--jobs", "2", "--json"]
    small = subprocess.run(cmd, capture_output=True, text=True, timeout=900)  # the default
    assert small.returncode == 0, small.stderr
    doc = json.loads(small.stdout)
    assert doc["sample"]["image_size"] == 320 and "features at up to 320 px" in small.stderr
    assert doc["options"]["sfm"]["max_image_size"] == 3200  # what the full run would use is kept
    assert len(doc["ranking"]) == 5
    whole = subprocess.run(cmd[:5] + [str(tmp_path / "whole")] + cmd[6:] + ["--sample-image-size", "640"],
                           capture_output=True, text=True, timeout=900)
    assert whole.returncode == 0, whole.stderr
    full = json.loads(whole.stdout)
    assert full["sample"]["image_size"] == 640
    kp = lambda d: {r["name"]: r["keypoints"] for r in d["ranking"]}
    assert all(kp(doc)[n] < kp(full)[n] for n in kp(doc))  # a quarter of the pixels, fewer features
    bad = subprocess.run(cmd + ["--sample-image-size", "-5"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "sample-image-size" in bad.stderr
    for px in ("63", "3201"):  # below SIFT's use, or above the full run's own size
        out = subprocess.run(cmd + ["--sample-image-size", px], capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and f"from 64 px to the full run's --max-image-size (3200), not {px}" in out.stderr
    # 64 px: SIFT finds too little for any candidate to reconstruct; a clear failure, not an arbitrary choice,
    # and the 320 px run's tune.json in the same workspace goes, since it answers for other options
    assert (tmp_path / "ws" / "tune.json").exists()
    none = subprocess.run(cmd + ["--sample-image-size", "64"], capture_output=True, text=True, timeout=900)
    assert none.returncode == 1 and "no candidate reconstructed the sample" in none.stderr
    assert none.stdout == "" and not (tmp_path / "ws" / "tune.json").exists()
    # a --max-features the sample's features reach: the ranking is flagged, in the log and in tune.json
    capped = subprocess.run(cmd + ["--max-features", "64"], capture_output=True, text=True, timeout=900)
    assert capped.returncode == 0, capped.stderr
    flagged = json.loads(capped.stdout)
    assert flagged["warnings"] and "near the extraction's limit" in flagged["warnings"][0]
    assert "tune: warning: the sample's features are near the extraction's limit" in capped.stderr
    assert all(r["keypoints"] <= 2 * 64 for r in flagged["ranking"])  # the limit, with second orientations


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
    cmd = _tune(survey.dark, ws, "--top", "9", "--jobs", "2", "--json")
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
    clean = subprocess.run(_tune(survey.dark, tmp_path / "clean", "--top", "9", "--json"), capture_output=True,
                           text=True, timeout=900)
    pick = lambda r: [(x["name"], x["registered"], x["keypoints"]) for x in json.loads(r.stdout)["ranking"]]
    assert pick(again) == pick(clean)


@pytest.mark.slow
def test_killed_tune_resumes_to_the_same_ranking(survey, tmp_path):
    ws = tmp_path / "ws"
    proc = subprocess.Popen(_tune(survey.dark, ws, "--top", "9"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 600
    done = lambda: [p for p in (ws / "tune" / "variants").glob("*/stages.json") if "map-0" in p.read_text()]
    while time.time() < deadline and len(done()) < 2 and proc.poll() is None:
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = {p.parent.name: json.loads(p.read_text())["map-0"] for p in done()}
    assert finished and not (ws / "tune.json").exists()
    r = subprocess.run(_tune(survey.dark, ws, "--json", "--top", "9"), capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    for name, rec in finished.items():  # finished candidates were not redone
        assert json.loads((ws / "tune" / "variants" / name / "stages.json").read_text())["map-0"] == rec
    clean = subprocess.run(_tune(survey.dark, tmp_path / "clean", "--json", "--top", "9"), capture_output=True,
                           text=True,
                           timeout=900)
    assert [(x["name"], x["registered"], x["points3D"]) for x in doc["ranking"]] == \
        [(x["name"], x["registered"], x["points3D"]) for x in json.loads(clean.stdout)["ranking"]]


@pytest.mark.slow
def test_compare_auto_runs_the_top_the_original_and_the_control(survey, tmp_path):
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
