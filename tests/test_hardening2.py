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


# ------------------------------------------------ 4, 5, 7, 10: degrees for metres, absurd numbers


def _gcp(tmp_path, head, rows):
    p = tmp_path / "gcp_list.txt"
    p.write_text(head + "\n" + "\n".join("\t".join(str(x) for x in r) for r in rows) + "\n")
    return p


@pytest.mark.parametrize("head, says", [("EPSG:4326", r"geographic \(degrees\)"), ("+proj=geocent +datum=WGS84", "geocentric"),
                                        ("+proj=longlat +datum=WGS84", r"geographic \(degrees\)")])
def test_control_in_degrees_is_refused(tmp_path, head, says):
    from tiepoint.geo.gcp import GcpError, parse_gcp

    p = _gcp(tmp_path, head, [(-119.8, 34.4, 0, 10, 10, "a.jpg", "g1")])
    with pytest.raises(GcpError, match=says):
        parse_gcp(p)
    assert main(["georeference", str(tmp_path), str(p), "--out", str(tmp_path / "o")]) == 2


def test_crs_in_degrees_is_refused_when_parsed(tmp_path, capsys):
    src = _photos(tmp_path / "in")
    for argv in (["compare", str(src), str(tmp_path / "ws"), "--crs", "EPSG:4326"],
                 ["georeference", str(tmp_path), "--images", str(src), "--crs", "+proj=geocent"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
        err = capsys.readouterr().err.splitlines()
        assert "--crs" in err[-1] and ("geographic" in err[-1] or "geocentric" in err[-1])
    assert not (tmp_path / "ws").exists()


def test_absurd_gps_altitude_is_refused_like_an_absurd_latitude(tmp_path):
    from tiepoint.geo.gps import GpsError, read_gps

    def photo(alt):
        ex = Image.Exif()
        gps = ex.get_ifd(0x8825)
        gps.update({1: "N", 2: (47.0, 30.0, 0.0), 3: "E", 4: (9.0, 0.0, 0.0), 5: b"\x00", 6: alt})
        p = tmp_path / f"alt{alt}.jpg"
        Image.new("RGB", (32, 32)).save(p, exif=ex)
        return p

    assert read_gps(photo(612.5)).alt == pytest.approx(612.5)
    for alt in (1e9, 25_000.0):
        with pytest.raises(GpsError, match="altitude .* is not on or above the Earth"):
            read_gps(photo(alt))


def test_one_target_under_two_names_is_refused(tmp_path):
    from tiepoint.geo.gcp import GcpError, parse_gcp

    rows = [(500000, 4000000, 10, 10, 10, "a.jpg", "g1"), (500000, 4000000, 10, 20, 20, "b.jpg", "g2")]
    with pytest.raises(GcpError, match=r"gcp_list.txt:3: target g2 has the coordinates of g1 \(line 2\)"):
        parse_gcp(_gcp(tmp_path, "WGS84 UTM 32N", rows))


def test_absurd_control_coordinates_are_refused(tmp_path):
    from tiepoint.geo.gcp import GcpError, parse_gcp

    with pytest.raises(GcpError, match="beyond any survey"):
        parse_gcp(_gcp(tmp_path, "WGS84 UTM 32N", [(9e299, 4000000, 10, 10, 10, "a.jpg", "g1")]))


def test_a_huge_control_file_is_answered_in_linear_time(tmp_path):
    """Issue 27, item 10: 32,000 lines took 14 s (quadratic), 744,000 never
    ended.  Now 100 targets seen 1,500 times each parse in about a second,
    and 200,000 targets are refused at the 10,001st."""
    import random
    import time

    from tiepoint.geo.gcp import GcpError, parse_gcp, split_targets

    rng = random.Random(0)
    rows = [(500000 + t * 7.0, 4000000 + t * 3.0, 0.0, rng.random() * 4000, rng.random() * 3000, f"I{i:04d}.jpg",
             f"g{t:03d}") for t in range(100) for i in range(1500)]
    t0 = time.perf_counter()
    g = parse_gcp(_gcp(tmp_path, "WGS84 UTM 32N", rows))
    assert len(g.targets) == 100 and sum(len(t.observations) for t in g.targets.values()) == 150_000
    assert len(split_targets(g.targets, None, "spread")[1]) == 50
    assert time.perf_counter() - t0 < 20
    many = [(500000 + i * 0.5, 4000000, 0.0, 10, 10, "a.jpg") for i in range(200_000)]
    t0 = time.perf_counter()
    with pytest.raises(GcpError, match="more than 10,000 targets"):
        parse_gcp(_gcp(tmp_path, "WGS84 UTM 32N", many))
    assert time.perf_counter() - t0 < 20


def test_the_split_of_many_targets_is_that_of_the_definition():
    """The farthest-point order (``spread``) kept up to date in one pass
    gives the split the definition does (recomputed in full, as before)."""
    from tiepoint.geo.gcp import Target, split_targets

    rng = np.random.default_rng(5)
    targets = {f"t{i:02d}": Target(f"t{i:02d}", np.r_[rng.uniform(0, 100, 2), 0.0]) for i in range(23)}
    names = sorted(targets)
    order = list(np.random.default_rng(0).permutation(names))
    xy = {n: targets[n].xyz[:2] for n in names}
    c = np.mean([xy[n] for n in names], axis=0)
    fps = [max(order, key=lambda n: float(np.linalg.norm(xy[n] - c)))]
    while len(fps) < len(names):
        rest = [n for n in order if n not in fps]
        fps.append(max(rest, key=lambda n: min(float(np.linalg.norm(xy[n] - xy[m])) for m in fps)))
    assert split_targets(targets, None, "spread", seed=0)[1] == sorted(fps[1::2][:11])


def test_images_of_two_sizes_are_refused_naming_the_option(tmp_path, capsys):
    """Issue 27, item 13: 'its database holds 2 of the 8 images', no cause given."""
    src = _photos(tmp_path / "in", n=4)
    Image.open(src / "0.JPG").resize((80, 60)).save(src / "0.JPG", quality=90)
    assert main(["compare", str(src), str(tmp_path / "ws"), "--methods", "", "--no-control", "--no-report"]) == 2
    (line,) = _err_lines(capsys)
    assert "images of 2 sizes (96x64: 3 (1.JPG ...), 80x60: 1 (0.JPG))" in line and "--camera-per-image" in line
    assert not (tmp_path / "ws" / "variants").exists()


def test_a_pool_worker_ended_by_sigterm_prints_no_native_stack_trace(tmp_path):
    """Issue 27, item 11: a full disk during tune ended in 40 lines of
    native stack dumps (COLMAP's glog answers the SIGTERM a broken pool
    sends its workers) before the one clean line."""
    code = """
import os, signal, time
from tiepoint.runtime import process_pool
def f(x):
    time.sleep(60)
if __name__ == "__main__":
    with process_pool(2, colmap_log=2) as pool:
        futs = [pool.submit(f, i) for i in range(2)]
        time.sleep(5)
        for pid in list(pool._processes):
            os.kill(pid, signal.SIGTERM)
        try:
            futs[0].result()
        except Exception as e:
            print(type(e).__name__)
"""
    script = tmp_path / "kill.py"
    script.write_text(code)
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "BrokenProcessPool" and "***" not in r.stderr and "stack trace" not in r.stderr


def test_a_full_disk_is_said_so_in_one_line(tmp_path, capsys):
    """A tune on a disk with no room: one line that says the disk is full
    (was: a traceback, 'look finished, but its database is incomplete')."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("a small disk needs mount (root) to make")
    try:
        src = _photos(tmp_path / "in", n=3)
        assert main(["tune", str(src), str(mnt / "ws")]) == 1
        (line,) = _err_lines(capsys)
        assert "the disk is full" in line and "MB free" in line
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


# ------------------------------------------------ 7, 11 and the minor ones: options checked when parsed


@pytest.mark.parametrize("argv, says", [
    (["compare", "IN", "WS", "--pipeline", "x=clahe", "--pipeline", "x=he"], "--pipeline 'x' is given twice"),
    (["tune", "IN", "WS", "--pipeline", "clahe-clip2=clahe clip=3"], "--pipeline name 'clahe-clip2' is taken"),
    (["tune", "IN", "WS", "--pipeline", "mine+sift-0.001=he"], "--pipeline name 'mine+sift-0.001' is taken"),
    (["tune", "IN", "WS", "--pipeline", "bad=clahe clip=-3"], "clip"),
    (["compare", "IN", "WS", "--methods", "clahe,clahe"], "--methods names clahe twice"),
    (["compare", "IN", "WS", "--sweep", "0,-1,nan"], "SIFT thresholds of the sweep must be between 0 and 1"),
    (["compare", "IN", "WS", "--seed", "4294967295", "--repeats", "2"], "the mapping seeds would pass 4294967295"),
    (["compare", "IN", "WS", "--camera-params", "nan"], "--camera-params 'nan': RADIAL takes 5 finite numbers"),
    (["tune", "IN", "WS", "--extractor", "opencv"], "give --sample-window 1"),
    (["enhance", "IN", "WS", "--method", "clahe tiles=1" + "0" * 400], "tiles"),
])
def test_options_are_refused_before_any_work(tmp_path, capsys, argv, says):
    src = _photos(tmp_path / "in")
    ws = tmp_path / "ws"
    argv = [str(src) if a == "IN" else str(ws) if a == "WS" else a for a in argv]
    assert main(argv) == 2
    (line,) = _err_lines(capsys)
    assert says in line
    assert not (ws / "variants").exists() and not (ws / "tune").exists()


@pytest.mark.parametrize("argv, says", [
    (["tune", "IN", "WS", "--seed", "-5"], "--seed: must be"), (["compare", "IN", "WS", "--seed", "-1"], "--seed"),
    (["compare", "IN", "WS", "--threads", "0"], "--threads"), (["tune", "IN", "WS", "--threads", "-1"], "--threads"),
    (["compare", "IN", "WS", "--scheduler", "javascript:alert(1)"], "is not a scheduler address"),
    (["demo", "WS", "--k1", "nan"], "--k1"), (["compare", "IN", "WS", "--gcp-std-xy", "1e-300"], "--gcp-std-xy"),
    (["tune", "IN", "WS", "--patch", "2"], "--patch"),
    (["tune", "IN", "WS", "--max-features", "1" + "0" * 400], "--max-features"),  # no OverflowError traceback
    (["compare", "IN", "WS", "--seed", "9" * 400], "--seed"),
])
def test_a_bad_option_value_names_the_option_when_parsed(tmp_path, capsys, argv, says):
    src = _photos(tmp_path / "in")
    argv = [str(src) if a == "IN" else str(tmp_path / "ws") if a == "WS" else a for a in argv]
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and says in capsys.readouterr().err.splitlines()[-1]
    assert not (tmp_path / "ws").exists()


def test_demo_refuses_an_image_size_no_memory_holds(tmp_path, capsys):
    assert main(["demo", str(tmp_path / "d"), "--image-size", "99999999x99999999", "--render-only"]) == 2
    assert "each side must be 16 to 20,000 pixels" in _err_lines(capsys)[0]


def test_the_names_tune_gives_are_reserved():
    from tiepoint.experiment.options import GENERATED
    from tiepoint.experiment.tune import NEIGHBOURS, WIDE

    assert {n for n, _ in WIDE} | {n for ns in NEIGHBOURS.values() for n, _ in ns} <= set(GENERATED)


def test_one_gps_position_for_every_image_is_not_taken_for_a_layout():
    """All images at one GPS position shrank tune's sample to 3 images in 8
    identical patches: such GPS tells the images apart no more than none."""
    from tiepoint.experiment.tune import choose_sample
    from tiepoint.geo.gps import spread_out

    names = [f"I{i:02d}.jpg" for i in range(30)]
    one = {n: np.array([500000.0, 4000000.0, 100.0]) for n in names}
    assert not spread_out(one) and spread_out({**one, "I00.jpg": np.array([500010.0, 4000000.0, 100.0])})
    s = choose_sample(names, 12, 8, {}, None, frames=True)  # what tune does once the GPS is set aside
    assert len(s.images) == 12 and len({tuple(p) for p in s.patches}) == len(s.patches)


def test_a_name_with_a_newline_stays_on_one_log_line(capsys):
    from tiepoint.experiment.context import log

    log("  clahe: cannot enhance evil\nname.jpg: \x1b[31mred")
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "evil\\nname.jpg" in err and "\x1b" not in err


DROP_DAC = """
import ctypes, os, sys
libc = ctypes.CDLL(None, use_errno=True)
for cap in (1, 2):  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH: root then obeys file modes like anyone
    if libc.prctl(24, cap, 0, 0, 0) != 0:
        sys.exit(3)
os.execv(sys.executable, [sys.executable, "-m", "tiepoint"] + sys.argv[1:])
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="drops Linux capabilities when run as root")
def test_enhance_into_a_read_only_folder_is_one_line_exit_2(tmp_path):
    src = _photos(tmp_path / "in")
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    r = subprocess.run([sys.executable, "-c", DROP_DAC, "enhance", str(src), str(out), "--jobs", "1"],
                       capture_output=True, text=True, env=env, timeout=120)
    out.chmod(0o755)
    lines = [x for x in r.stderr.splitlines() if x.startswith("tiepoint: ")]
    assert r.returncode == 2 and len(lines) == 1 and "cannot write there" in lines[0], r.stderr


# ------------------------------------------------ 9. --jobs 1000


def test_a_pool_is_never_larger_than_the_cores_the_work_or_the_memory(monkeypatch):
    from tiepoint import runtime

    monkeypatch.setattr(runtime, "cores", lambda: 2)
    monkeypatch.setattr(runtime, "available_memory", lambda: 24 << 30)
    assert runtime.pool_size(1000, 16) == 2  # the cores, not a thousand
    assert runtime.pool_size(1000, 1) == 1  # one task: one process
    assert runtime.pool_size(0, 0) == 1
    monkeypatch.setattr(runtime, "cores", lambda: 64)
    assert runtime.pool_size(1000, 100, 1 << 30) == 24  # what 24 GiB holds at 1 GiB each
    assert runtime.pool_size(1000, 100, 1 << 40) == 1


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads a process's children from /proc (Linux)")
def test_tune_with_a_thousand_jobs_starts_no_more_processes_than_the_cores(survey, tmp_path):
    """Issue 27, item 9: ``tune --jobs 1000`` started 339 processes and took
    the machine's memory; now at most the cores, counted while it runs."""
    import time

    from tiepoint.runtime import cores

    cmd = [sys.executable, "-m", "tiepoint", "tune", str(survey.dark), str(tmp_path / "ws"), "--methods", "clahe",
           "--sample", "6", "--patch", "3", "--no-refine", "--jobs", "1000"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    most = 0
    while proc.poll() is None:
        try:
            children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        except OSError:
            break
        most = max(most, len(children))
        time.sleep(0.05)
    assert proc.wait(timeout=600) == 0, proc.stderr.read()
    assert 1 <= most <= cores() + 1  # the pool's processes (and the resource tracker)


# ------------------------------------------------ frames: someone else's files


def _video(path: Path, frames: int = 12) -> Path:
    import cv2

    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (160, 120))
    texture = (np.random.default_rng(0).random((120, 400)) * 255).astype(np.uint8)
    for i in range(frames):
        w.write(cv2.cvtColor(np.ascontiguousarray(texture[:, i * 4:i * 4 + 160]), cv2.COLOR_GRAY2BGR))
    w.release()
    return path


def test_frames_never_replace_a_file_they_did_not_write(tmp_path, capsys):
    video = _video(tmp_path / "tunnel.avi")
    out = tmp_path / "frames"
    out.mkdir()
    mine = out / "frame_000004.jpg"  # the user's own photo, with the name a frame would take
    mine.write_bytes(b"my photo")
    assert main(["frames", str(video), str(out), "--every", "2"]) == 2
    lines = _err_lines(capsys)
    assert len(lines) == 1 and "frame_000004.jpg" in lines[0] and "a file Tiepoint did not write" in lines[0]
    assert mine.read_bytes() == b"my photo" and [p.name for p in out.glob("*.jpg")] == ["frame_000004.jpg"]
    mine.unlink()
    assert main(["frames", str(video), str(out), "--every", "2"]) == 0
    first = {p.name: _sha(p) for p in out.glob("*.jpg")}
    assert len(first) == 6
    assert main(["frames", str(video), str(out), "--every", "2"]) == 0  # its own frames: replaced, the same
    assert {p.name: _sha(p) for p in out.glob("*.jpg")} == first
    (out / "frame_000002.jpg").write_bytes(b"edited by hand")  # changed since: no longer the frame it wrote
    assert main(["frames", str(video), str(out), "--every", "2"]) == 2
    assert "frame_000002.jpg" in _err_lines(capsys)[-1] and (out / "frame_000002.jpg").read_bytes() == b"edited by hand"
    assert main(["frames", str(video), str(out), "--every", "2", "--overwrite"]) == 0
    assert {p.name: _sha(p) for p in out.glob("*.jpg")} == first
    (out / "frame_000000.jpg").unlink()
    os.symlink(tmp_path / "tunnel.avi", out / "frame_000000.jpg")  # a link in the way: refused, the video kept
    assert main(["frames", str(video), str(out), "--every", "2"]) == 2
    assert (tmp_path / "tunnel.avi").stat().st_size > 1000


def test_frames_killed_before_its_record_is_confirmed_resume(tmp_path):
    """A frame announced in the record but not confirmed (a run killed while
    writing) is the command's own: the rerun replaces it."""
    from tiepoint.io.video import FRAMES_RECORD, extract_frames

    video = _video(tmp_path / "tunnel.avi")
    out = tmp_path / "frames"
    r = extract_frames(video, out, every=3)
    record = json.loads((out / FRAMES_RECORD).read_text())
    assert sorted(record["frames"]) == r["names"] and all(len(v) == 64 for v in record["frames"].values())
    record["frames"] = {n: None for n in record["frames"]}  # as if killed after announcing them
    (out / FRAMES_RECORD).write_text(json.dumps(record))
    (out / r["names"][0]).write_bytes(b"half a frame")
    again = extract_frames(video, out, every=3)
    assert again["names"] == r["names"] and (out / r["names"][0]).read_bytes()[:2] == b"\xff\xd8"


def test_frames_keep_to_their_folder_and_their_record(tmp_path, capsys):
    """Found by review: ``--prefix ../esc`` wrote frames outside the output
    folder; a record that is a folder gave an error naming a temporary file;
    a folder where an announced frame would go was taken as the frame."""
    video = _video(tmp_path / "tunnel.avi", frames=4)
    out = tmp_path / "frames"
    for prefix in ("../esc", "sub/x", ".hidden", ""):
        with pytest.raises(SystemExit) as e:
            main(["frames", str(video), str(out), "--prefix", prefix])
        assert e.value.code == 2 and "--prefix" in capsys.readouterr().err
    assert not list(tmp_path.glob("esc*")) and not out.exists()
    out.mkdir()
    (out / ".tiepoint-frames.json").mkdir()
    assert main(["frames", str(video), str(out)]) == 2
    assert ".tiepoint-frames.json: not a file this command wrote" in _err_lines(capsys)[-1]
    (out / ".tiepoint-frames.json").rmdir()
    (out / ".tiepoint-frames.json").write_text(json.dumps({"frames": {"frame_000001.jpg": None}}))
    (out / "frame_000001.jpg").mkdir()  # announced, but a folder stands there
    assert main(["frames", str(video), str(out)]) == 2
    assert "frame_000001.jpg" in _err_lines(capsys)[-1] and (out / "frame_000001.jpg").is_dir()


def test_images_too_blank_to_sample_by_appearance_are_one_line(tmp_path, capsys):
    """Found by review: nine black images gave faiss's traceback from the
    vocabulary tree; now one line, exit 1."""
    src = tmp_path / "black"
    src.mkdir()
    for i in range(14):
        Image.new("RGB", (160, 120)).save(src / f"{i}.jpg")
    assert main(["tune", str(src), str(tmp_path / "ws"), "--methods", "clahe", "--sample", "6", "--patch", "3",
                 "--no-refine", "--jobs", "1"]) == 1
    (line,) = _err_lines(capsys)
    assert "too few to tell which look alike" in line and str(src) in line


def test_a_stage_record_edited_by_hand_is_done_again_not_a_traceback(tmp_path):
    from tiepoint.sfm.ledger import Ledger, StageRun

    led = Ledger(tmp_path)
    for bad in (None, [1], {}, "abc", float("nan"), -1, 1e400):
        (tmp_path / "stages.json").write_text(json.dumps({"extract": {"fingerprint": "k", "seconds": bad}}))
        assert led.done("extract", "k") is None, bad
        assert StageRun("extract", {"seconds": bad}).seconds == 0.0
    (tmp_path / "stages.json").write_text("[" * 200_000)  # nested past Python's recursion limit
    assert led.stages() == {}
    (tmp_path / "stages.json").write_text(json.dumps({"extract": {"fingerprint": "k", "seconds": 2.5}}))
    assert led.done("extract", "k")["seconds"] == 2.5


def test_a_resumed_tune_keeps_only_a_time_that_is_one(tmp_path):
    from tiepoint.experiment.tune import _kept_time

    doc = {"version": 7, "options": {}, "rounds": [], "sample": {}, "seconds": 1.5, "stage_seconds": {"sample": 1.0}}
    for bad in (float("nan"), 1e300, -3, "47", None):
        d = dict(doc)
        _kept_time(d, {**doc, "seconds": bad}, 0.0)
        assert d["seconds"] == 1.5 and "resumed" not in d, bad
    d = dict(doc)
    _kept_time(d, {**doc, "seconds": 47.0, "stage_seconds": {"sample": float("inf")}}, 0.0)
    assert d["seconds"] == 47.0 and d["stage_seconds"] == {"sample": 1.0} and d["resume_seconds"] == 1.5


def test_the_look_takes_its_own_detector_whatever_the_runs(tmp_path):
    """Found by review: the look passed the run's first octave to COLMAP but
    not into its fingerprint, so a second run with other options reused
    features made differently; with --extractor opencv it failed."""
    from tiepoint.experiment.look import look
    from tiepoint.sfm.reconstruct import SfmOptions, feature_stats

    src = _photos(tmp_path / "in", n=3, size=(200, 150))
    names = sorted(p.name for p in src.iterdir())
    counts = []
    for k, sfm in enumerate((SfmOptions(), SfmOptions(first_octave=1), SfmOptions(extractor="opencv"),
                             SfmOptions(dsp=True))):
        ws = Workspace(tmp_path / f"ws{k}")
        ws.root.mkdir()
        counts.append(feature_stats(look(ws, src, names, sfm, lambda m: None)).keypoints_per_image)
    assert counts[1:] == [counts[0]] * 3
