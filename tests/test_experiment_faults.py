"""A workspace that cannot silently give zero (issue 12, items 1, 6, 7):
one run at a time, stages recorded only when their outputs check out,
workers that die with the run, and no workspace inside the images."""

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pycolmap
import pytest

from tiepoint.cli import main
from tiepoint.experiment.compare import Experiment
from tiepoint.experiment.options import ExperimentError, ExperimentOptions

pycolmap.logging.minloglevel = 2


def _compare(images, ws, *extra):
    return [sys.executable, "-m", "tiepoint", "compare", str(images), str(ws), "--methods", "", "--no-control",
            "--no-report", *extra]


def _alive(pids):
    out = []
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] != "Z":
                    out.append(pid)
        except FileNotFoundError:
            pass
    return out


def _cmdline(pid):
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _group(pgid):
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[2]) == pgid and fields[0] != "Z":
                pids.append(int(d.name))
    return pids


def test_workspace_inside_the_images_is_refused(tmp_path, natural, capsys):
    from PIL import Image

    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for i in range(3):
        Image.fromarray(natural).save(imgs / f"{i}.jpg")
    with pytest.raises(ExperimentError, match="inside the images folder"):
        Experiment(imgs, imgs / "ws", ExperimentOptions(methods=[], thresholds=[]))
    with pytest.raises(ExperimentError, match="inside the workspace"):
        Experiment(imgs, tmp_path, ExperimentOptions(methods=[], thresholds=[]))
    assert main(["compare", str(imgs), str(imgs / "ws"), "--no-control"]) == 2
    assert "inside the images folder" in capsys.readouterr().err
    assert not (imgs / "ws").exists()


@pytest.mark.slow
def test_second_run_on_a_busy_workspace_is_refused_and_the_first_finishes(survey, tmp_path):
    ws = tmp_path / "ws"
    first = subprocess.Popen(_compare(survey.dark, ws), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             text=True)
    deadline = time.time() + 60
    while time.time() < deadline and not (ws / ".lock").is_file() or not (ws / ".lock").read_text():
        time.sleep(0.05)
    second = subprocess.run(_compare(survey.dark, ws), capture_output=True, text=True, timeout=120)
    assert second.returncode == 2
    lines = second.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tiepoint: ") and f"in use by process {first.pid}" in lines[0]
    assert first.wait(timeout=300) == 0, first.stderr.read()
    doc = json.loads((ws / "results.json").read_text())
    assert doc["variants"][0]["registered"] >= 10


@pytest.mark.slow
def test_stage_recorded_done_with_broken_outputs_is_redone(survey, tmp_path, experiment):
    _, _, v = experiment
    ws = tmp_path / "ws"
    opts = ExperimentOptions(methods=[], thresholds=[], jobs=1)
    first = Experiment(survey.dark, ws, opts).run()["variants"][0]
    assert first["points3D"] == v["original"]["points3D"]
    var = ws / "variants" / "original"
    # a database with no images where stages.json says extraction is done (two runs racing did that)
    (var / "database.db").unlink()
    db = pycolmap.Database.open(var / "database.db")
    db.close()
    again = Experiment(survey.dark, ws, opts).run()["variants"][0]
    assert again["images"] == 12 and again["points3D"] == first["points3D"] and again["run_colmap_seconds"] > 0
    # a model folder cut short
    (var / "sparse" / "0" / "0" / "points3D.bin").write_bytes(b"")
    third = Experiment(survey.dark, ws, opts).run()["variants"][0]
    assert third["points3D"] == first["points3D"] and third["run_colmap_seconds"] > 0
    # and an untouched workspace is skipped
    fourth = Experiment(survey.dark, ws, opts).run()["variants"][0]
    assert fourth["run_colmap_seconds"] == 0.0 and fourth["points3D"] == first["points3D"]


@pytest.mark.slow
def test_kill_9_of_the_main_process_leaves_no_workers_and_a_rerun_is_right(survey, tmp_path, experiment):
    _, _, v = experiment
    ws = tmp_path / "ws"
    cmd = [sys.executable, "-m", "tiepoint", "compare", str(survey.dark), str(ws), "--methods", "clahe",
           "--threshold", "0.002", "--no-report", "--jobs", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    # wait until both variant workers are inside COLMAP's extraction
    deadline = time.time() + 120
    while time.time() < deadline and not list(ws.glob("variants/*/database*.db")):
        time.sleep(0.05)
    workers = [p for p in _group(proc.pid) if p != proc.pid]
    assert workers, "no worker processes were seen"
    os.kill(proc.pid, signal.SIGKILL)  # the main process alone
    proc.wait()
    deadline = time.time() + 15
    while time.time() < deadline and _alive(workers):
        time.sleep(0.1)
    left = _group(proc.pid)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"processes outlived the run: {left}"
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    doc = {x["name"]: x for x in json.loads((ws / "results.json").read_text())["variants"]}
    for name in ("original", "clahe", "sift-0.002"):
        assert doc[name]["points3D"] == v[name]["points3D"], name


@pytest.mark.slow
def test_ctrl_c_is_one_line_exit_130_leaves_no_workers_and_a_rerun_is_right(survey, tmp_path, experiment):
    """Ctrl-C at a terminal (SIGINT to the whole process group) while the
    pool's workers are in COLMAP: exit 130 with one line, not a traceback
    (it was a KeyboardInterrupt traceback, exit -2), no process left, and
    the rerun resumes to the right results."""
    _, _, v = experiment
    ws = tmp_path / "ws"
    cmd = [sys.executable, "-m", "tiepoint", "compare", str(survey.dark), str(ws), "--methods", "clahe",
           "--threshold", "0.002", "--no-report", "--jobs", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while time.time() < deadline and not list(ws.glob("variants/*/database*.db")):
        time.sleep(0.05)
    workers = [p for p in _group(proc.pid) if p != proc.pid]
    assert workers, "no worker processes were seen"
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == ("tiepoint: interrupted; what was finished is kept: run the same "
                                            "command again to resume")
    assert "Traceback" not in err
    deadline = time.time() + 15
    while time.time() < deadline and _alive(workers):
        time.sleep(0.1)
    assert not _alive(workers), "workers outlived the interrupted run"
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    doc = {x["name"]: x for x in json.loads((ws / "results.json").read_text())["variants"]}
    for name in ("original", "clahe", "sift-0.002"):
        assert doc[name]["points3D"] == v[name]["points3D"], name


@pytest.mark.slow
def test_kill_9_of_one_worker_is_one_line_and_a_rerun_is_right(survey, tmp_path, experiment):
    """A worker killed (as the kernel's out-of-memory killer would): exit 1
    with one line, not a traceback, and the rerun resumes to the right
    results."""
    _, _, v = experiment
    ws = tmp_path / "ws"
    cmd = [sys.executable, "-m", "tiepoint", "compare", str(survey.dark), str(ws), "--methods", "clahe",
           "--threshold", "0.002", "--no-report", "--jobs", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and not list(ws.glob("variants/*/database*.db")):
        time.sleep(0.05)
    workers = [p for p in _group(proc.pid) if p != proc.pid and b"spawn_main" in _cmdline(p)]
    assert workers, "no worker processes were seen"
    os.kill(workers[0], signal.SIGKILL)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 1, err
    assert err.strip().splitlines()[-1] == ("tiepoint: a process running the variants died (killed by a signal, or "
                                            "by the system for memory); the stages it finished are kept: run the "
                                            "same command again to resume")
    assert "Traceback" not in err and not (ws / "results.json").exists()
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    doc = {x["name"]: x for x in json.loads((ws / "results.json").read_text())["variants"]}
    for name in ("original", "clahe", "sift-0.002"):
        assert doc[name]["points3D"] == v[name]["points3D"], name


@pytest.mark.parametrize("content", [b"{not json", b"[]", b'{"images": 3}', b'{"images": "x", "options": {"sfm": 1}}',
                                     b"\xff\xfe"])
def test_tampered_experiment_json_is_one_line(tmp_path, content):
    ws = tmp_path / "ws"
    ws.mkdir()
    (ws / "experiment.json").write_bytes(content)
    r = subprocess.run([sys.executable, "-m", "tiepoint", "dense", str(ws)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tiepoint: ") and "experiment.json" in lines[0], r.stderr


def test_work_that_fails_exits_1_and_bad_input_2(tmp_path, natural, capsys):
    """A stage that fails is a failure of work (exit 1), not of the command
    line (exit 2): here a JPEG cut short, which neither COLMAP nor the
    enhancement can read."""
    from PIL import Image

    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for i in range(3):
        Image.fromarray(natural).save(imgs / f"{i}.jpg")
    data = (imgs / "2.jpg").read_bytes()
    (imgs / "2.jpg").write_bytes(data[:len(data) // 2])
    assert main(["compare", str(imgs), str(tmp_path / "ws"), "--no-control", "--methods", "clahe", "--jobs", "1",
                 "--no-report"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("tiepoint: ") and "2.jpg" in err[-1] or "2 of the 3 images" in err[-1], err[-1]
    assert main(["compare", str(imgs), str(tmp_path / "ws"), "--methods", "sharpen"]) == 2


def test_a_killed_writers_log_is_not_replayed_onto_the_next_database(survey, tmp_path):
    """A run killed while it matched leaves ``database.db-wal``. SQLite
    replays such a log onto whatever file is called ``database.db`` next,
    and so onto the database a new extraction renames into place: a copr
    variant's database lost all 41 images that way. The extraction removes
    the old database's log."""
    from tiepoint.sfm import reconstruct as R

    names = sorted(p.name for p in survey.dark.iterdir() if p.suffix == ".jpg")[:3]
    db = tmp_path / "database.db"
    opts = R.SfmOptions(max_image_size=320)
    R.extract(db, survey.dark, names, opts)
    # a writer that committed, then was killed before SQLite folded its log back into the file
    code = ("import os, signal, sqlite3, sys\n"
            "c = sqlite3.connect(sys.argv[1]); c.execute('PRAGMA journal_mode=WAL')\n"
            "c.execute('DELETE FROM images'); c.commit(); os.kill(os.getpid(), signal.SIGKILL)")
    subprocess.run([sys.executable, "-c", code, str(db)], timeout=60)
    assert db.with_name("database.db-wal").stat().st_size > 0
    R.extract(db, survey.dark, names, opts)
    assert R.database_images(db) == names


def test_listing_is_by_content_not_by_modification_time(tmp_path):
    """Stage fingerprints read the images by content: the same bytes under
    a new time are the same input, other bytes under the same size and time
    are not (the listing used the time before, and so had both wrong)."""
    from tiepoint.sfm.ledger import listing

    a = tmp_path / "a.jpg"
    a.write_bytes(b"\xff\xd8" + bytes(range(256)) * 40)
    first = listing(tmp_path, ["a.jpg"])
    assert first == [("a.jpg", 10242, hashlib.sha256(a.read_bytes()).hexdigest())]
    os.utime(a, ns=(10**18, 10**18))  # copied again: a new time, the same bytes
    assert listing(tmp_path, ["a.jpg"]) == first
    st = a.stat()
    data = bytearray(a.read_bytes())
    data[100] ^= 0xFF
    a.write_bytes(bytes(data))  # replaced by other bytes of the same size, its time set back
    os.utime(a, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert a.stat().st_size == st.st_size and a.stat().st_mtime_ns == st.st_mtime_ns
    assert listing(tmp_path, ["a.jpg"]) != first


def test_the_digests_are_kept_in_the_workspace_and_a_damaged_cache_costs_only_time(tmp_path):
    """Each worker process of a resumed run would read every image again to
    know it unchanged; the workspace keeps the digests by inode and times."""
    from tiepoint.io.files import HashCache
    from tiepoint.sfm import ledger as S

    (tmp_path / "a.jpg").write_bytes(b"\xff\xd8 first")
    cache = tmp_path / "ws" / "digests.json"
    true = S.listing(tmp_path, ["a.jpg"], cache)
    doc = json.loads(cache.read_text())
    (entry,) = doc["files"].values()
    assert entry[-1] == true[0][2] and entry[2] == 8  # dev, inode, size, times, digest
    HashCache._MEMO.clear()  # another process: only the file's record
    entry[-1] = "0" * 64  # a record that says otherwise is believed while the file is the same
    cache.write_text(json.dumps(doc))
    assert S.listing(tmp_path, ["a.jpg"], cache)[0][2] == "0" * 64
    HashCache._MEMO.clear()
    cache.write_text("{not json")
    assert S.listing(tmp_path, ["a.jpg"], cache) == true  # damaged: read again
    assert json.loads(cache.read_text())["files"]


def test_a_survey_copied_again_or_moved_is_up_to_date(survey, tmp_path):
    """The survey copied in again from the card or the share (new
    modification times, new inodes, the same bytes), then the photos and
    the workspace moved: each rerun finds every stage up to date, the
    enhanced variant's too (colours from the originals, metrics against
    them), instead of redoing the whole compare."""
    images = tmp_path / "photos"
    shutil.copytree(survey.dark, images)
    opts = ExperimentOptions(methods=["clahe"], thresholds=[], jobs=2)
    first = Experiment(images, tmp_path / "ws", opts).run()
    assert all(v["run_colmap_seconds"] > 0 for v in first["variants"])
    records = _records(tmp_path / "ws")
    assert set(records["clahe"]) == {"enhance", "quality", "extract", "match", "tracks", "map-0"}
    shutil.rmtree(images)
    time.sleep(0.01)
    shutil.copytree(survey.dark, images, copy_function=shutil.copyfile)  # times not kept
    again = Experiment(images, tmp_path / "ws", opts).run()
    (tmp_path / "ws").rename(tmp_path / "moved-ws")
    images.rename(tmp_path / "moved-photos")
    moved = Experiment(tmp_path / "moved-photos", tmp_path / "moved-ws", opts).run()
    for doc in (again, moved):
        assert [v["name"] for v in doc["variants"]] == ["original", "clahe"]
        for v, w in zip(doc["variants"], first["variants"]):
            assert v["run_colmap_seconds"] == 0.0 and v["points3D"] == w["points3D"], v["name"]
            assert v["quality"] == w["quality"]
    # no stage was done again, enhance and quality included: each record is the first run's
    assert _records(tmp_path / "moved-ws") == records


def _records(ws):
    return {p.parent.name: json.loads(p.read_text()) for p in sorted((ws / "variants").glob("*/stages.json"))}
