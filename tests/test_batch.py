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

import cv2
import numpy as np
import pytest
from PIL import Image

from tiepoint.batch import Manifest, colmap_camera, run_batch
from tiepoint.io.images import read_image
from tiepoint.io.video import extract_frames
from tiepoint.methods import resolve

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
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.is_symlink()}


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
    return d, good, bad


def test_corpus(tmp_path, corpus, capsys):
    d, good, bad = corpus
    before = _checksums(d)
    out = tmp_path / "out"
    s = run_batch(d, out, PIPE, jobs=1, max_pixels=1_000_000, verify="none")
    err = capsys.readouterr().err.strip().splitlines()
    assert (s.done, s.failed) == (len(good), len(bad))
    for name in bad:
        lines = [line for line in err if name in line]
        assert len(lines) == 1, (name, err)
    assert any("over the limit" in line for line in err)
    for name in good:
        a, b = read_image(d / name), read_image(out / name)
        assert b.pixels.shape == a.pixels.shape and b.pixels.dtype == a.pixels.dtype, name
        assert b.format == a.format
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
    d = _folder(tmp_path, n=40)
    ref = tmp_path / "ref"
    run_batch(d, ref, PIPE, jobs=1)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "tiepoint", "enhance", str(d), str(out), "--method", "clahe", "--jobs", "1"]
    proc = subprocess.Popen(cmd, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 60
    while time.time() < deadline and len(list(out.glob("IMG_*.jpg"))) < 8:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = sorted(out.glob("IMG_*.jpg"))
    assert 0 < len(partial) < 40, "the kill came too late to test anything"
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
    names = sorted(p.name for p in (tmp_path / "f").iterdir())
    assert names == r["names"] and names[0] == "frame_000000.jpg" and names[-1] == "frame_000055.jpg"
    r = extract_frames(video, tmp_path / "g", fps=6)
    assert r["every"] == 5
    r = extract_frames(video, tmp_path / "h", every=1, drop_blurred=True)
    assert r["dropped_blurred"] == 2
    assert "frame_000010.jpg" not in r["names"] and "frame_000025.jpg" not in r["names"]
