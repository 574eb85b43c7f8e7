"""The batch engine: bad and odd inputs, resume, parallel and Dask runs,
a real SIGKILL part-way, video frames."""

import hashlib
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from tiepoint.batch import Manifest, colmap_camera, run_batch
from tiepoint.io.images import ImageError, read_image
from tiepoint.io.video import extract_frames
from tiepoint.methods import resolve
from tiepoint.text import printable

PIPE = str(resolve("clahe"))


def _photo(w=64, h=48, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx * 2, yy * 3, (xx + yy)], -1) % 200
    return np.clip(base + rng.normal(0, 8, (h, w, 3)), 0, 255).astype(np.uint8) // 2


def _exif(orientation=1):
    ex = Image.Exif()
    ex[0x010F] = "Canon"
    ex[0x0110] = "Canon EOS DIGITAL REBEL XSi"
    ex[0x0112] = orientation
    sub = ex.get_ifd(0x8769)
    sub[0x920A] = 18.0
    return ex.tobytes()


def _checksums(root):
    """Every file's hash but the lock's (it names its last holder)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*"))
            if p.is_file() and not p.is_symlink() and p.relative_to(root) != Path(".tiepoint/lock")}


@pytest.fixture
def corpus(tmp_path):
    """Good, bad and odd inputs; returns (folder, expected good names, expected bad names)."""
    d = tmp_path / "in"
    d.mkdir()
    good, bad = [], []
    for o in range(1, 9):
        Image.fromarray(_photo(seed=o)).save(d / f"orient_{o}.jpg", quality=92, exif=_exif(o))
        good.append(f"orient_{o}.jpg")
    Image.fromarray(_photo()).convert("CMYK").save(d / "cmyk.jpg")
    Image.fromarray(_photo()).convert("P").save(d / "palette.png")
    Image.fromarray(_photo()).convert("RGBA").save(d / "rgba.png")
    Image.fromarray(_photo()[..., 0]).save(d / "grey.png")
    Image.fromarray(np.full((1, 1, 3), 90, np.uint8)).save(d / "one pixel.png")
    cv2.imwrite(str(d / "deep.png"), (_photo().astype(np.uint16) * 200))
    cv2.imwrite(str(d / "deep.tif"), (_photo().astype(np.uint16) * 200))
    Image.fromarray(_photo()).save(d / "wrong_extension.jpg", "PNG")
    (d / "sub dir ü").mkdir()
    Image.fromarray(_photo(seed=9)).save(d / "sub dir ü" / "naïve name.jpg", quality=90)
    good += ["cmyk.jpg", "palette.png", "rgba.png", "grey.png", "one pixel.png", "deep.png", "deep.tif",
             "wrong_extension.jpg", "sub dir ü/naïve name.jpg"]
    (d / "empty.jpg").write_bytes(b"")
    full = io.BytesIO()
    Image.fromarray(_photo(200, 200)).save(full, "JPEG")
    (d / "truncated.jpg").write_bytes(full.getvalue()[:1500])
    (d / "noise.jpg").write_bytes(np.random.default_rng(0).bytes(3000))
    Image.new("L", (3000, 2000)).save(d / "huge.png")  # over the test's pixel limit
    gone = d / "vanished.jpg"
    Image.fromarray(_photo()).save(gone)
    os.symlink(gone, d / "vanishes.jpg")
    gone.unlink()  # the link stays: the file vanished after it was listed
    os.symlink(d, d / "sub dir ü" / "loop")  # a symlink loop
    bad += ["empty.jpg", "truncated.jpg", "noise.jpg", "huge.png", "vanishes.jpg"]
    # issue 12: grey+alpha, a motion photo's trailer, a cut JPEG with an end marker, a tiny JPEG claiming
    # 180 MP, names with a newline and a terminal escape
    Image.fromarray(np.dstack([_photo()[..., 0], _photo(seed=3)[..., 1]]), "LA").save(d / "grey alpha.png")
    (d / "motion.jpg").write_bytes(full.getvalue() + b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 4)
    (d / "cut.jpg").write_bytes(full.getvalue()[: len(full.getvalue()) // 2] + b"\xff\xd9")
    tiny = bytearray(_jpeg_bytes(np.full((16, 16, 3), 90, np.uint8)))
    sof = tiny.find(b"\xff\xc0")
    tiny[sof + 5:sof + 9] = (9000).to_bytes(2, "big") + (20000).to_bytes(2, "big")
    (d / "claims 180 MP.jpg").write_bytes(bytes(tiny))
    Image.fromarray(_photo(seed=4)).save(d / "new\nline.jpg")
    (d / "esc\x1b[31mape.jpg").write_bytes(b"\xff\xd8\xff garbage")
    good += ["grey alpha.png", "motion.jpg", "new\nline.jpg"]
    bad += ["cut.jpg", "claims 180 MP.jpg", "esc\x1b[31mape.jpg"]
    # not read, one line each: other formats, a video, links to folders (the loop above and this one)
    Image.fromarray(_photo()).save(d / "anim.gif")
    Image.fromarray(_photo()).save(d / "web.webp")
    (d / "flight.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42")
    (tmp_path / "elsewhere").mkdir()
    Image.fromarray(_photo()).save(tmp_path / "elsewhere" / "linked.jpg")
    os.symlink(tmp_path / "elsewhere", d / "linked folder")
    (d / "notes.txt").write_text("not an image, not a word about it")
    return d, good, bad


NOT_READ = ["anim.gif", "web.webp", "flight.mp4", "linked folder", "loop"]


def _jpeg_bytes(a, **kw):
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, "JPEG", **kw)
    return buf.getvalue()


def test_corpus(tmp_path, corpus, capsys):
    d, good, bad = corpus
    before = _checksums(d)
    out = tmp_path / "out"
    s = run_batch(d, out, PIPE, jobs=1, max_pixels=1_000_000, verify="none")
    err = capsys.readouterr().err.strip().splitlines()
    assert (s.done, s.failed, s.not_read) == (len(good), len(bad), len(NOT_READ))
    shown = {name: printable(name) for name in bad + NOT_READ}  # a newline or an escape is printed escaped
    for name in bad:
        lines = [line for line in err if shown[name] in line]
        assert len(lines) == 1 and lines[0].startswith("error: "), (name, err)
    for name in NOT_READ:
        lines = [line for line in err if line.startswith("skipped: ") and f"{shown[name]}: " in line]
        assert len(lines) == 1, (name, err)
    assert not any("\x1b" in line for line in err)
    assert any("over the limit" in line for line in err)
    assert any("premature end" in line and "cut.jpg" in line for line in err)
    for name in good:
        a, b = read_image(d / name), read_image(out / name)
        assert b.pixels.shape == a.pixels.shape and b.pixels.dtype == a.pixels.dtype, name
        assert b.format == a.format
    assert read_image(out / "grey alpha.png").pixels.shape == (48, 64, 2)
    alpha_in, alpha_out = (read_image(f / "grey alpha.png").pixels[..., 1] for f in (d, out))
    assert np.array_equal(alpha_out, alpha_in)  # the alpha passes through untouched
    assert (out / "motion.jpg").read_bytes().endswith(b"ftypmp42" + bytes(range(256)) * 4)
    for o in range(1, 9):  # stored layout and the orientation tag are both kept
        with Image.open(out / f"orient_{o}.jpg") as im:
            assert im.getexif()[0x0112] == o and im.size == (64, 48)
    assert _checksums(d) == before  # originals untouched
    assert not list(out.rglob("*.part"))


def test_resume_skips_up_to_date_and_redoes_changed(tmp_path, corpus):
    d, good, _ = corpus
    out = tmp_path / "out"
    run_batch(d, out, PIPE, jobs=1, max_pixels=1_000_000, verify="none")
    first = _checksums(out)
    s = run_batch(d, out, PIPE, jobs=1, max_pixels=1_000_000, verify="none")
    assert s.done == 0 and s.skipped == len(good)
    Image.fromarray(_photo(seed=42)).save(d / "orient_3.jpg", quality=92, exif=_exif(3))
    s = run_batch(d, out, PIPE, jobs=1, max_pixels=1_000_000, verify="none")
    assert s.done == 1 and s.skipped == len(good) - 1
    assert _checksums(out)["orient_3.jpg"] != first["orient_3.jpg"]
    s = run_batch(d, out, str(resolve("he")), jobs=1, max_pixels=1_000_000, verify="none")
    assert s.done == len(good)  # other options: everything again
    # a touched but unchanged input is recognised by its hash
    os.utime(d / "grey.png", ns=(1, 1))
    s = run_batch(d, out, str(resolve("he")), jobs=1, max_pixels=1_000_000, verify="none")
    assert s.done == 0


def test_refuses_input_folder_and_unwritable_output(tmp_path, corpus, capsys):
    from tiepoint.batch import BatchError

    d, good, _ = corpus
    with pytest.raises(BatchError, match="inside the input"):
        run_batch(d, d / "enhanced", PIPE)
    # an output folder that cannot be written (a file stands where a folder must go;
    # chmod is no obstacle to root)
    out = tmp_path / "out"
    out.mkdir()
    (out / "sub dir ü").write_bytes(b"in the way")
    s = run_batch(d, out, PIPE, jobs=1, max_pixels=1_000_000, verify="none")
    assert s.done == len(good) - 1
    assert any("naïve name.jpg" in e for e in s.errors)


def test_links_that_lead_into_the_input_tree_are_refused(tmp_path, capsys):
    """Regression: with out/sub a link to in/sub, enhance wrote over
    in/sub/b.jpg.  Every output path is resolved first; one that lands on an
    input or inside the input tree is refused, and nothing is written."""
    from tiepoint.cli import main

    src = tmp_path / "in"
    (src / "sub").mkdir(parents=True)
    Image.fromarray(_photo(seed=1)).save(src / "a.jpg")
    Image.fromarray(_photo(seed=2)).save(src / "sub" / "b.jpg")
    (tmp_path / "elsewhere").mkdir()
    Image.fromarray(_photo(seed=3)).save(tmp_path / "elsewhere" / "c.jpg")
    os.symlink(tmp_path / "elsewhere" / "c.jpg", src / "c.jpg")  # an input that is a link to a file elsewhere
    before = _checksums(src) | _checksums(tmp_path / "elsewhere")

    cases = {}
    out = tmp_path / "out1"  # the case: a folder link into the input tree
    out.mkdir()
    os.symlink("../in/sub", out / "sub")
    cases["sub/b.jpg"] = (src, out)
    out = tmp_path / "out2"  # an output that is itself a link to an input
    out.mkdir()
    os.symlink(src / "a.jpg", out / "a.jpg")
    cases["a.jpg"] = (src, out)
    out = tmp_path / "out3"  # an output that a link leads onto an input's target outside the tree
    (out / "far").mkdir(parents=True)
    os.symlink(tmp_path / "elsewhere", out / "far" / "link")
    cases["c.jpg"] = (src / "c.jpg", out / "far" / "link" / "c.jpg")
    out = tmp_path / "out4"  # a file input whose output folder is a link to the input's folder
    os.symlink(src / "sub", out)
    cases["out4/b.jpg"] = (src / "sub" / "b.jpg", out)
    for name, (a, b) in cases.items():
        assert main(["enhance", str(a), str(b), "--method", "clahe", "--jobs", "1"]) == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 2 and err[1].startswith("tiepoint: ") and "refusing" in err[1], (name, err)  # pipeline, why
        assert name in err[1] and "symbolic link" in err[1]
    assert _checksums(src) | _checksums(tmp_path / "elsewhere") == before  # no original touched
    assert not (tmp_path / "out1" / ".tiepoint").exists()  # refused before anything was written


HOLD_LOCK = """
import sys, time
from tiepoint.runtime import FolderLock
lock = FolderLock(sys.argv[1], ".tiepoint/lock").acquire()
print("locked", flush=True)
time.sleep(120)
"""


def test_second_run_into_a_busy_output_folder_is_refused_and_deletes_nothing(tmp_path):
    """Regression: a second run into the same output folder deleted the
    first one's in-flight ``.tiepoint-*.part`` files at its start.  The
    folder's lock is held here by another process, as a running enhance
    holds it; the second run names it in one line, exits 2 and leaves the
    part file alone, and once the holder is gone a run cleans it up."""
    d = _folder(tmp_path, n=3)
    out = tmp_path / "out"
    (out / "sub").mkdir(parents=True)
    part = out / "sub" / ".tiepoint-inflight.part"
    part.write_bytes(b"another run is writing this")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(out)], stdout=subprocess.PIPE, text=True, env=env)
    cmd = [sys.executable, "-m", "tiepoint", "enhance", str(d), str(out), "--method", "clahe", "--jobs", "1"]
    try:
        assert holder.stdout.readline().strip() == "locked"
        r = subprocess.run(cmd, capture_output=True, text=True, env=env)
        assert r.returncode == 2, r.stderr
        (line,) = [x for x in r.stderr.splitlines() if x.startswith("tiepoint: ")]
        assert f"in use by process {holder.pid}" in line and str(out) in line
        assert part.exists() and not list(out.glob("IMG_*.jpg"))
    finally:
        holder.kill()
        holder.wait()
    assert subprocess.run(cmd, capture_output=True, env=env).returncode == 0
    assert not part.exists() and len(list(out.glob("IMG_*.jpg"))) == 3


def _group(pgid):
    """Live (not zombie) processes of a process group, from /proc."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z" and int(fields[2]) == pgid:
            found.append(int(pid))
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill_9_of_the_main_process_leaves_no_process_behind(tmp_path):
    """Regression: after ``kill -9`` of enhance's main process alone, its
    fork server, resource tracker and pool workers lived on (each worker
    holds the fork server's alive pipe, so neither ever saw the end)."""
    d = tmp_path / "photos"
    d.mkdir()
    photo = _jpeg_bytes(_photo(320, 240), quality=92, exif=_exif())
    for i in range(200):  # enough that the run is still going when its first output appears
        (d / f"IMG_{i:04d}.jpg").write_bytes(photo)
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    proc = subprocess.Popen([sys.executable, "-m", "tiepoint", "enhance", str(d), str(out), "--method", "clahe",
                             "--jobs", "2"], stderr=subprocess.DEVNULL, start_new_session=True, env=env)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not list(out.glob("IMG_*.jpg")) and proc.poll() is None:
            time.sleep(0.02)
        assert proc.poll() is None, "the run ended before it could be killed"
        assert len(_group(proc.pid)) >= 4  # main, fork server, resource tracker, 2 workers
        os.kill(proc.pid, signal.SIGKILL)  # the main process only
        proc.wait()
        deadline = time.time() + 20
        while time.time() < deadline and _group(proc.pid):
            time.sleep(0.05)
        assert _group(proc.pid) == []
    finally:
        for pid in _group(proc.pid):
            os.kill(pid, signal.SIGKILL)


def test_disk_full_while_the_manifest_is_written_is_one_line(tmp_path, monkeypatch, capsys):
    """Regression: a full disk while the manifest was written ended in a
    traceback.  The journal goes to /dev/full (a real ENOSPC from the
    kernel: the run goes on), then writing manifest.json fails too."""
    import errno

    import tiepoint.batch as batch
    from tiepoint.cli import main

    d = _folder(tmp_path, n=3)
    out = tmp_path / "out"
    (out / ".tiepoint").mkdir(parents=True)
    os.symlink("/dev/full", out / ".tiepoint" / "journal.jsonl")
    real = batch.write_atomic

    def full(path, data):
        if Path(path).parent.name == ".tiepoint":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        real(path, data)

    monkeypatch.setattr(batch, "write_atomic", full)
    assert main(["enhance", str(d), str(out), "--method", "clahe", "--jobs", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    (line,) = [x for x in err if x.startswith("tiepoint: ")]
    assert "manifest.json: No space left on device" in line and "Traceback" not in "".join(err)
    assert len(list(out.glob("IMG_*.jpg"))) == 3 and not list(out.rglob("*.part"))  # the outputs are whole
    assert "--overwrite" in line  # what the next run needs: nothing proves the outputs are Tiepoint's
    monkeypatch.setattr(batch, "write_atomic", real)
    os.unlink(out / ".tiepoint" / "journal.jsonl")
    assert main(["enhance", str(d), str(out), "--method", "clahe", "--jobs", "1"]) == 2  # refused, one line
    assert main(["enhance", str(d), str(out), "--method", "clahe", "--jobs", "1", "--overwrite"]) == 0  # mended


DROP_DAC = """
import ctypes, os, sys
libc = ctypes.CDLL(None, use_errno=True)
for cap in (1, 2):  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH: root then obeys file modes like anyone
    if libc.prctl(24, cap, 0, 0, 0) != 0:  # PR_CAPBSET_DROP
        sys.exit(3)
os.execv(sys.executable, [sys.executable] + sys.argv[1:])
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="drops Linux capabilities when run as root")
def test_up_to_date_outputs_in_a_read_only_folder(tmp_path):
    """Regression: a second run on an output folder made read-only ended in
    a traceback (the manifest was rewritten, unchanged).  As root the run
    drops the capabilities that ignore file modes."""
    d = _folder(tmp_path, n=3)
    out = tmp_path / "out"
    run_batch(d, out, PIPE, jobs=1)
    for p in [out, *out.rglob("*")]:
        p.chmod(p.stat().st_mode & ~0o222)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    cmd = ["-m", "tiepoint", "enhance", str(d), str(out), "--method", "clahe", "--jobs", "1"]
    cmd = [sys.executable, "-c", DROP_DAC, *cmd] if os.geteuid() == 0 else [sys.executable, *cmd]
    try:
        if os.geteuid() == 0:  # the modes hold for a process without those capabilities
            probe = subprocess.run([sys.executable, "-c", DROP_DAC, "-c", f"open({str(out / 'x')!r}, 'w')"],
                                   capture_output=True)
            if probe.returncode == 3:
                pytest.skip("root here cannot drop CAP_DAC_OVERRIDE, so no folder is read-only to it")
            assert b"PermissionError" in probe.stderr
        r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    finally:
        for p in [out, *out.rglob("*")]:
            p.chmod(p.stat().st_mode | 0o200)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert "0 written, 3 up to date, 0 failed" in r.stderr


@pytest.mark.parametrize("kwargs,why", [
    ({"quality": 500}, "quality must be 1 to 100, not 500"),
    ({"quality": 0}, "quality must be 1 to 100, not 0"),
    ({"jobs": -1}, "jobs must be 0"),
    ({"max_pixels": 0}, "pixel limit must be 1 or more"),
])
def test_bad_options_are_refused_up_front(tmp_path, kwargs, why):
    """The batch engine checks its options before anything is written (the
    command line refuses these values earlier still, see test_cli)."""
    from tiepoint.batch import BatchError, run_batch

    d = _folder(tmp_path, n=1)
    with pytest.raises(BatchError, match=why):
        run_batch(d, tmp_path / "out", "clahe clip=4 tiles=8", **kwargs)
    assert not (tmp_path / "out").exists()


def test_output_named_for_another_format_is_refused(tmp_path, capsys):
    """Regression: ``enhance a.jpg x.png`` wrote JPEG bytes under a .png
    name.  Tiepoint writes the input's format, so the name must say it."""
    from tiepoint.cli import main

    d = _folder(tmp_path, n=1)
    src = d / "IMG_0000.jpg"
    for name in ("x.png", "x.tif", "x"):
        assert main(["enhance", str(src), str(tmp_path / name), "--method", "clahe"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert "written as JPEG" in err[-1] and ".jpg or .jpeg" in err[-1] and not (tmp_path / name).exists()
    assert main(["enhance", str(src), str(tmp_path / "x.JPEG"), "--method", "clahe"]) == 0
    assert (tmp_path / "x.JPEG").read_bytes()[:3] == b"\xff\xd8\xff"


def _folder(tmp_path, n=12):
    d = tmp_path / "photos"
    d.mkdir()
    for i in range(n):
        Image.fromarray(_photo(320, 240, seed=i)).save(d / f"IMG_{i:04d}.jpg", quality=92, exif=_exif())
    return d


def test_same_bytes_one_process_two_processes_and_dask(tmp_path):
    from distributed import Client, LocalCluster

    d = _folder(tmp_path)
    run_batch(d, tmp_path / "one", PIPE, jobs=1)
    run_batch(d, tmp_path / "two", PIPE, jobs=2)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        s = run_batch(d, tmp_path / "dask", PIPE, scheduler=client)
    assert s.done == 12 and s.executor.startswith("dask")
    one = _checksums(tmp_path / "one")
    one.pop(".tiepoint/stat-cache.json")
    for other in ("two", "dask"):
        c = _checksums(tmp_path / other)
        c.pop(".tiepoint/stat-cache.json")
        assert c == one


def test_sigkill_part_way_then_resume_gives_the_same_folder(tmp_path):
    n = 60
    d = _folder(tmp_path, n=n)
    ref = tmp_path / "ref"
    run_batch(d, ref, PIPE, jobs=1)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "tiepoint", "enhance", str(d), str(out), "--method", "clahe", "--jobs", "1"]
    proc = subprocess.Popen(cmd, stderr=subprocess.DEVNULL, start_new_session=True)
    # however slow the start on a busy machine, kill as soon as a few outputs are there
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and len(list(out.glob("IMG_*.jpg"))) < 3:
        time.sleep(0.005)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = sorted(out.glob("IMG_*.jpg"))
    assert 0 < len(partial) < n, "the kill came too late to test anything"
    reference = _checksums(ref)
    for p in partial:  # every visible output is whole and final
        assert hashlib.sha256(p.read_bytes()).hexdigest() == reference[p.name]
    assert subprocess.run(cmd, stderr=subprocess.DEVNULL).returncode == 0
    after = _checksums(out)
    for c in (after, reference):
        c.pop(".tiepoint/stat-cache.json")
    assert after == reference
    assert not list(out.rglob("*.part"))


def test_manifest_records_hashes(tmp_path):
    d = _folder(tmp_path, n=2)
    run_batch(d, tmp_path / "o", PIPE, jobs=1)
    m = json.loads((tmp_path / "o/.tiepoint/manifest.json").read_text())["files"]
    e = m["IMG_0000.jpg"]
    assert e["input_sha256"] == hashlib.sha256((d / "IMG_0000.jpg").read_bytes()).hexdigest()
    assert e["output_sha256"] == hashlib.sha256((tmp_path / "o/IMG_0000.jpg").read_bytes()).hexdigest()
    assert json.loads(e["options"])["pipeline"] == PIPE
    assert Manifest(tmp_path / "o").up_to_date("IMG_0000.jpg", d / "IMG_0000.jpg", tmp_path / "o/IMG_0000.jpg",
                                               e["options"])


def test_colmap_sees_the_same_camera(tmp_path, shared):
    src = shared("copr", "images", "IMG_0022.jpg")
    s = run_batch(src, tmp_path / "IMG_0022.jpg", str(resolve("proposed")), jobs=1, verify="all")
    assert s.done == 1 and s.failed == 0
    a, b = colmap_camera(src), colmap_camera(tmp_path / "IMG_0022.jpg")
    assert a == b and a["camera"].startswith("Canon-Canon EOS DIGITAL REBEL XSi")
    with Image.open(src) as x, Image.open(tmp_path / "IMG_0022.jpg") as y:
        ex, ey = x.getexif(), y.getexif()
        assert (ex[0x010F], ex[0x0110]) == (ey[0x010F], ey[0x0110])
        assert ex.get_ifd(0x8769)[0x920A] == ey.get_ifd(0x8769)[0x920A]  # focal length
    # and the check does see a difference: the same pixels without EXIF
    stripped = tmp_path / "stripped.jpg"
    Image.open(src).save(stripped, quality=95)
    assert colmap_camera(stripped)["focal_length"] != a["focal_length"]


def test_video_frames(tmp_path):
    video = tmp_path / "tunnel.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (160, 120))
    assert w.isOpened()
    rng = np.random.default_rng(0)
    texture = (rng.random((120, 400)) * 255).astype(np.uint8)
    for i in range(60):
        frame = cv2.cvtColor(np.ascontiguousarray(texture[:, i * 4:i * 4 + 160]), cv2.COLOR_GRAY2BGR)
        if i in (10, 25):
            frame = cv2.GaussianBlur(frame, (0, 0), 4)  # motion blur stand-in
        w.write(frame)
    w.release()
    r = extract_frames(video, tmp_path / "f", every=5)
    assert r["read"] == 60 and r["written"] == 12
    names = sorted(p.name for p in (tmp_path / "f").iterdir() if not p.name.startswith("."))
    assert names == r["names"] and names[0] == "frame_000000.jpg" and names[-1] == "frame_000055.jpg"
    r = extract_frames(video, tmp_path / "g", fps=6)
    assert r["every"] == 5
    r = extract_frames(video, tmp_path / "h", every=1, drop_blurred=True)
    assert r["dropped_blurred"] == 2
    assert "frame_000010.jpg" not in r["names"] and "frame_000025.jpg" not in r["names"]


def test_a_named_pipe_or_a_link_to_a_device_among_the_images_is_never_opened(tmp_path):
    """A named pipe called ``pipe.jpg`` blocked ``enhance`` and ``compare``
    for ever (the open waits for a writer), and a link to /dev/zero called
    ``zero.png`` would be read without end. Both are skipped with one line
    each, never opened, and the batch goes on."""
    from tiepoint.io.images import scan_images

    d = tmp_path / "in"
    d.mkdir()
    Image.fromarray(_photo()).save(d / "a.jpg")
    os.mkfifo(d / "pipe.jpg")
    os.symlink("/dev/zero", d / "zero.png")
    images, not_read = scan_images(d)
    assert images == [d / "a.jpg"]
    assert [(p.name, why.split(" (")[0]) for p, why in not_read] == [("pipe.jpg", "not a regular file"),
                                                                     ("zero.png", "not a regular file")]
    r = subprocess.run([sys.executable, "-m", "tiepoint", "enhance", str(d), str(tmp_path / "out"), "--method", "he"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir() if not p.name.startswith(".")) == ["a.jpg"]
    skipped = [line for line in r.stderr.splitlines() if line.startswith("skipped: ")]
    assert len(skipped) == 2 and all("not a regular file" in line for line in skipped), r.stderr
    with pytest.raises(ImageError, match="pipe.jpg: not a regular file"):
        read_image(d / "pipe.jpg")  # named one by one, as on the command line
    with pytest.raises(ImageError, match="zero.png: not a regular file"):
        read_image(d / "zero.png")
    r = subprocess.run([sys.executable, "-m", "tiepoint", "enhance", str(d / "pipe.jpg"), str(tmp_path / "one")],
                       capture_output=True, text=True, timeout=120)
    errors = [line for line in r.stderr.splitlines() if line.startswith("tiepoint: ")]
    assert r.returncode == 2 and len(errors) == 1 and "pipe.jpg: not a regular file" in errors[0], r.stderr


def test_a_file_larger_than_any_image_of_the_pixel_limit_is_refused_unread(tmp_path):
    """A huge (here sparse) file named like an image was read whole into
    memory before its size was known; it is refused from its size."""
    from tiepoint.io.images import max_bytes

    big = tmp_path / "big.jpg"
    with open(big, "wb") as f:
        f.truncate(max_bytes(1000) + 1)  # sparse: no disk used
    assert max_bytes(1000) == 16000 + 64 * 2**20  # 16 bits in 8 channels, and 64 MiB of metadata
    with pytest.raises(ImageError, match=f"big.jpg: {max_bytes(1000) + 1} bytes or more, more than an image of "
                                         "at most 1000 pixels"):
        read_image(big, max_pixels=1000)


def test_an_input_replaced_by_one_of_the_same_size_and_time_is_enhanced_again(tmp_path):
    """The stat cache took an input of the same size and modification time
    as the one enhanced before (``cp -p`` of another frame, a tool that keeps
    times) for it, and kept the old output; the change time, which cannot
    be set back, now sends it to the hash."""
    d = tmp_path / "in"
    d.mkdir()
    a = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    Image.fromarray(a).save(d / "a.tif")  # uncompressed: other pixels, the same size
    run_batch(d, tmp_path / "out", "he", jobs=1)
    first = (tmp_path / "out" / "a.tif").read_bytes()
    st = (d / "a.tif").stat()
    Image.fromarray(255 - a).save(d / "a.tif")
    os.utime(d / "a.tif", ns=(st.st_atime_ns, st.st_mtime_ns))
    assert ((d / "a.tif").stat().st_size, (d / "a.tif").stat().st_mtime_ns) == (st.st_size, st.st_mtime_ns)
    s = run_batch(d, tmp_path / "out", "he", jobs=1)
    assert (s.done, s.skipped) == (1, 0)
    assert (tmp_path / "out" / "a.tif").read_bytes() != first
