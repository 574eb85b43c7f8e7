"""Hardening, second round (issue 27): other people's files are never
replaced, folders around a run are guarded, options are refused when they
are parsed.  Each case failed before its fix."""

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tiepoint.cli import main
from tiepoint.runtime import FolderInUse, FolderLock
from tiepoint.experiment.workspace import Workspace


def _photos(folder: Path, n: int = 3, size=(96, 64)) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        Image.fromarray(rng.integers(0, 120, (size[1], size[0], 3), dtype=np.uint8)).save(folder / f"{i}.JPG",
                                                                                           quality=90)
    return folder


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _err_lines(capsys):
    return [x for x in capsys.readouterr().err.splitlines() if x.startswith("tiepoint: ")]


# ------------------------------------------------ 1. someone else's files


def test_enhance_never_replaces_a_file_it_did_not_write(tmp_path, capsys):
    src = _photos(tmp_path / "in")
    out = tmp_path / "out"
    out.mkdir()
    (out / "1.JPG").write_text("my notes, not a photo")  # a text file under an output's name
    _photos(tmp_path / "mine", n=1)
    os.replace(tmp_path / "mine" / "0.JPG", out / "0.JPG")  # an unrelated photo under another
    before = {p.name: _sha(p) for p in out.iterdir()}
    assert main(["enhance", str(src), str(out), "--method", "clahe", "--jobs", "1"]) == 2
    (line,) = _err_lines(capsys)
    assert "0.JPG" in line and "did not write" in line and "(and 1 more)" in line and "--overwrite" in line
    assert {p.name: _sha(p) for p in out.iterdir() if p.is_file()} == before  # nothing replaced, nothing added
    assert not (out / "2.JPG").exists()
    # its own outputs are replaced freely (another method over the first one's files)
    other = tmp_path / "other"
    assert main(["enhance", str(src), str(other), "--method", "clahe", "--jobs", "1"]) == 0
    first = _sha(other / "0.JPG")
    assert main(["enhance", str(src), str(other), "--method", "he", "--jobs", "1"]) == 0
    assert _sha(other / "0.JPG") != first
    # an output of its own that someone replaced by another file is no longer its own
    (other / "2.JPG").write_bytes(b"replaced by hand")
    assert main(["enhance", str(src), str(other), "--method", "clahe", "--jobs", "1"]) == 2
    assert "2.JPG" in _err_lines(capsys)[0] and (other / "2.JPG").read_bytes() == b"replaced by hand"
    # --overwrite is the user's explicit word
    assert main(["enhance", str(src), str(out), "--method", "clahe", "--jobs", "1", "--overwrite"]) == 0
    assert (out / "1.JPG").read_bytes()[:2] == b"\xff\xd8"


def test_a_link_in_the_way_is_not_written_through(tmp_path, capsys):
    src = _photos(tmp_path / "in")
    victim = tmp_path / "victim.jpg"
    victim.write_bytes(b"someone's file")
    out = tmp_path / "out"
    out.mkdir()
    os.symlink(victim, out / "0.JPG")
    assert main(["enhance", str(src), str(out), "--method", "clahe", "--jobs", "1"]) == 2
    assert "0.JPG" in _err_lines(capsys)[0] and victim.read_bytes() == b"someone's file"


def test_a_run_killed_between_the_rename_and_its_record_resumes(tmp_path):
    """The journal says an output may be in place before it is renamed, so
    the file a kill left unrecorded is still known as Tiepoint's."""
    from tiepoint.batch import Manifest, run_batch
    from tiepoint.methods import resolve

    src = _photos(tmp_path / "in", n=2)
    out = tmp_path / "out"
    run_batch(src, out, str(resolve("clahe")), jobs=1)
    sha = _sha(out / "0.JPG")
    m = json.loads((out / ".tiepoint/manifest.json").read_text())
    del m["files"]["0.JPG"], m["written"]["0.JPG"]  # as if never recorded ...
    (out / ".tiepoint/manifest.json").write_text(json.dumps(m))
    (out / ".tiepoint/journal.jsonl").write_text(json.dumps({"rel": "0.JPG", "pending": sha}) + "\n")  # ... but said
    assert Manifest(out).owns("0.JPG", out / "0.JPG")
    s = run_batch(src, out, str(resolve("clahe")), jobs=1)
    assert s.failed == 0 and s.done == 1 and _sha(out / "0.JPG") == sha


def test_tune_write_refuses_a_foreign_file_before_the_tune(tmp_path, capsys):
    src = _photos(tmp_path / "in")
    out = tmp_path / "out"
    out.mkdir()
    (out / "2.JPG").write_text("not Tiepoint's")
    assert main(["tune", str(src), str(tmp_path / "ws"), "--write", str(out)]) == 2
    assert "2.JPG" in _err_lines(capsys)[0]
    assert not (tmp_path / "ws" / "tune.json").exists()  # refused before any work
    assert main(["tune", str(src), str(tmp_path / "ws"), "--write", str(src / "x")]) == 2  # into the input: now too
    assert "inside the input folder" in _err_lines(capsys)[0]


# ------------------------------------------------ 2. a workspace's folder made a link


def test_a_variant_images_folder_replaced_by_a_link_is_refused(tmp_path, capsys):
    src = _photos(tmp_path / "in")
    photos = _photos(tmp_path / "holiday", n=3)
    before = {p.name: _sha(p) for p in photos.iterdir()}
    ws = tmp_path / "ws"
    (ws / "variants" / "clahe").mkdir(parents=True)
    os.symlink(photos, ws / "variants" / "clahe" / "images")
    (ws / ".tiepoint-workspace").write_text("{}")
    assert main(["compare", str(src), str(ws), "--methods", "clahe", "--no-control", "--no-report"]) == 2
    (line,) = _err_lines(capsys)
    assert "symbolic link" in line and "images" in line
    assert {p.name: _sha(p) for p in photos.iterdir()} == before
    assert not (ws / "variants" / "original").exists()  # refused before any work
    with pytest.raises(ValueError, match="symbolic link"):
        Workspace(ws).variant("clahe").images
    os.symlink(photos, ws / "tune")
    with pytest.raises(ValueError, match="symbolic link"):
        Workspace(ws).tune


def test_a_folder_of_someone_elses_files_is_not_taken_as_a_workspace(tmp_path, capsys):
    src = _photos(tmp_path / "in")
    ws = tmp_path / "mine"
    ws.mkdir()
    (ws / "results.json").write_text('{"my": "results"}')
    assert main(["compare", str(src), str(ws), "--methods", "", "--no-control", "--no-report"]) == 2
    assert "not a Tiepoint workspace" in _err_lines(capsys)[0]
    assert (ws / "results.json").read_text() == '{"my": "results"}'
    assert main(["tune", str(src), str(ws)]) == 2
    assert (ws / "results.json").read_text() == '{"my": "results"}'
    # an unrelated file that Tiepoint would not write is no reason to refuse; a workspace of an earlier version,
    # whose records are Tiepoint's, is taken
    (ws / "results.json").unlink()
    (ws / "notes.txt").write_text("mine")
    Workspace(ws).claim()
    old = tmp_path / "old"
    old.mkdir()
    (old / "stages.json").write_text(json.dumps({"look": {"fingerprint": "abc", "seconds": 1.0}}))
    Workspace(old).claim()
    assert (old / ".tiepoint-workspace").is_file()


# ------------------------------------------------ 3 and 12. runs in folders inside each other


HOLD = """
import sys, time
from tiepoint.runtime import FolderLock
lock = FolderLock(sys.argv[1], sys.argv[2]).acquire()
print("locked", flush=True)
time.sleep(120)
"""


def _hold(folder: Path, name: str):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(folder), name], stdout=subprocess.PIPE, text=True, env=env)
    assert p.stdout.readline().strip() == "locked"
    return p


@pytest.mark.parametrize("held, taken", [("out", "out/sub"), ("out/sub", "out"), ("ws", "ws/tune")])
def test_a_run_in_a_folder_inside_or_around_a_busy_one_is_refused(tmp_path, held, taken):
    (tmp_path / held).mkdir(parents=True, exist_ok=True)
    (tmp_path / taken).mkdir(parents=True, exist_ok=True)
    name = ".lock" if held.startswith("ws") else ".tiepoint/lock"
    p = _hold(tmp_path / held, name)
    try:
        with pytest.raises(FolderInUse, match=f"in use by process {p.pid}") as e:
            FolderLock(tmp_path / taken, ".lock").acquire()
        assert "\n" not in str(e.value)
        FolderLock(tmp_path / "elsewhere", ".lock").acquire().release()  # a folder beside it is free
    finally:
        p.kill()
        p.wait()
    FolderLock(tmp_path / taken, ".lock").acquire().release()  # free once the holder is gone


def test_two_enhance_runs_into_a_folder_and_its_sub_folder(tmp_path, capsys):
    src = _photos(tmp_path / "in")
    _photos(src / "sub", n=2)
    out = tmp_path / "out"
    (out / "sub").mkdir(parents=True)
    p = _hold(out, ".tiepoint/lock")  # a run into out is running
    try:
        assert main(["enhance", str(src / "sub"), str(out / "sub"), "--method", "clahe", "--jobs", "1"]) == 2
        assert f"inside {out.resolve()}" in _err_lines(capsys)[0]
    finally:
        p.kill()
        p.wait()
    assert not list((out / "sub").glob("*.JPG"))
    p = _hold(out / "sub", ".tiepoint/lock")  # the other way round
    try:
        assert main(["enhance", str(src), str(out), "--method", "clahe", "--jobs", "1"]) == 2
        assert "inside it is in use" in _err_lines(capsys)[0]
    finally:
        p.kill()
        p.wait()
    # one after the other: the second finds the first's files in its way and says so, replacing none
    assert main(["enhance", str(src / "sub"), str(out / "sub"), "--method", "he", "--jobs", "1"]) == 0
    mine = {f.name: _sha(f) for f in (out / "sub").glob("*.JPG")}
    assert main(["enhance", str(src), str(out), "--method", "clahe", "--jobs", "1"]) == 2
    assert "did not write" in _err_lines(capsys)[0]
    assert {f.name: _sha(f) for f in (out / "sub").glob("*.JPG")} == mine


def test_tune_into_its_own_images_folder_leaves_nothing_there(tmp_path, capsys):
    src = _photos(tmp_path / "in")
    before = sorted(p.name for p in src.iterdir())
    assert main(["tune", str(src), str(src)]) == 2
    assert sorted(p.name for p in src.iterdir()) == before  # no .lock left in the images folder
    assert main(["tune", str(src), str(tmp_path)]) == 2  # the workspace above the images, as compare refuses it
    assert "inside the workspace" in _err_lines(capsys)[-1]
