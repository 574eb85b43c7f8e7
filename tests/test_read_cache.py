"""The reads of ``tune``'s sample images, kept for every candidate that
reads the same bytes at the same size (issue 26's cost): the features are
those of a fresh read, byte for byte; a cache file that cannot be trusted
is read again, never used, never an error; the folder is never a link."""

import io
import os

import numpy as np
import pycolmap
import pytest
from PIL import Image

from tiepoint.io.files import load_arrays, save_arrays
from tiepoint.sfm import cvsift
from tiepoint.sfm import reconstruct as R


def _photo(path, w=900, h=600, seed=0):
    rng = np.random.default_rng(seed)
    big = np.clip(rng.normal(0, 1, (h, w)).cumsum(0).cumsum(1), -1e9, 1e9)
    big = (255 * (big - big.min()) / (np.ptp(big) + 1e-9)).astype(np.uint8)
    big = np.clip(big.astype(int) + rng.integers(0, 60, big.shape), 0, 255).astype(np.uint8)
    Image.fromarray(np.stack([big] * 3, -1)).save(path, quality=95)
    return path


def test_saved_arrays_come_back_and_a_damaged_file_is_none(tmp_path):
    """Round trip; then every way the file can be wrong is None: missing,
    empty, truncated, not a zip, pickled objects, an array changed after
    it was written (its digest no longer matches), a name it lacks."""
    p = tmp_path / "a.npz"
    grey = np.arange(12, dtype=np.uint8).reshape(3, 4)
    save_arrays(p, grey=grey, size=np.array([4, 3]))
    got = load_arrays(p, ("grey", "size"))
    assert np.array_equal(got["grey"], grey) and got["size"].tolist() == [4, 3]
    assert load_arrays(tmp_path / "missing.npz", ("grey",)) is None
    assert load_arrays(p, ("grey", "other")) is None
    whole = p.read_bytes()
    for bad in (b"", whole[: len(whole) // 2], b"PK\x03\x04" + b"x" * 64, b"not an array"):
        p.write_bytes(bad)
        assert load_arrays(p, ("grey", "size")) is None
    buf = io.BytesIO()
    np.savez(buf, grey=np.array([object()], dtype=object), size=np.array([1, 1]), sha256=np.array("x"))
    p.write_bytes(buf.getvalue())
    assert load_arrays(p, ("grey", "size")) is None  # pickled objects are never loaded
    save_arrays(p, grey=grey, size=np.array([4, 3]))
    with np.load(p) as z:
        forged = {k: z[k] for k in z.files}
    forged["grey"] = forged["grey"] + 1  # changed, the old digest kept
    buf = io.BytesIO()
    np.savez(buf, **forged)
    p.write_bytes(buf.getvalue())
    assert load_arrays(p, ("grey", "size")) is None


def test_a_kept_read_gives_the_features_of_a_fresh_one(tmp_path):
    """A 900 x 600 photo read at 400 px (shrunk by COLMAP's rescale): the
    first read keeps its grey, the second takes it from there (the photo
    itself gone), and the window's keypoints and descriptors are those of a
    read without the cache, byte for byte; so is the grey, against
    COLMAP's own read and shrink by hand.  The seconds are counted: the
    read's, then the kept read's at what it cost."""
    photo = _photo(tmp_path / "p.jpg")
    opts = R.SfmOptions(max_image_size=400, window=0.5, peak_threshold=0.002)
    fresh = R.extract_window(photo, opts)
    cache = R.ReadCache(tmp_path / "features", {"p.jpg": "digest-of-p"})
    kept = cache.file("p.jpg", 400)
    first = R.extract_window(photo, opts, cache, "p.jpg")
    assert kept.is_file() and cache.read_seconds > 0 and cache.kept_seconds == 0
    took = cache.read_seconds
    photo.rename(tmp_path / "gone.jpg")
    second = R.extract_window(photo, opts, cache, "p.jpg")  # from the kept read: the photo is not there
    assert cache.read_seconds == took and cache.kept_seconds == pytest.approx(took)
    assert len(fresh[0]) > 20
    for a, b in ((fresh, first), (fresh, second)):
        assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()
    bitmap = pycolmap.Bitmap.read(str(tmp_path / "gone.jpg"), False)
    bitmap.rescale(400, 267)
    grey, w, h = cache.read(photo, "p.jpg", 400)
    assert (w, h) == (900, 600) and np.array_equal(grey, np.asarray(bitmap.to_array()))
    # another size, another digest: another file; read at its own size: nothing kept
    assert cache.file("p.jpg", 200) != kept
    assert R.ReadCache(cache.folder, {"p.jpg": "another"}).file("p.jpg", 400) != kept
    (tmp_path / "gone.jpg").rename(photo)
    R.extract_window(photo, R.SfmOptions(max_image_size=900, window=0.5), cache, "p.jpg")
    assert not cache.file("p.jpg", 900).exists()


def test_a_kept_read_that_cannot_be_used_is_read_again(tmp_path):
    """Damaged; whole but of another shape than the image read at that
    size gives, of another type, with a size or seconds that are not what
    they should be; a bare .npy; a named pipe (never opened for reading);
    and 300 copies with random bytes changed: each read again from the
    photo (or, where a changed byte left it whole, the same grey), the
    same features as a fresh read, never an error."""
    photo = _photo(tmp_path / "p.jpg")
    opts = R.SfmOptions(max_image_size=400, window=0.5, peak_threshold=0.002)
    fresh = R.extract_window(photo, opts)
    cache = R.ReadCache(tmp_path / "features", {"p.jpg": "d"})
    kept = cache.file("p.jpg", 400)
    R.extract_window(photo, opts, cache, "p.jpg")
    good = kept.read_bytes()
    grey = load_arrays(kept, ("grey",))["grey"]
    s = np.float64(0.5)
    damages = {
        "truncated": lambda: kept.write_bytes(good[:1000]),
        "shape": lambda: save_arrays(kept, grey=np.zeros((10, 10), np.uint8), size=np.array([900, 600]), seconds=s),
        "size": lambda: save_arrays(kept, grey=grey, size=np.array([0, 600]), seconds=s),
        "size as text": lambda: save_arrays(kept, grey=grey, size=np.array(["900", "600"]), seconds=s),
        "dtype": lambda: save_arrays(kept, grey=grey.astype(np.float32), size=np.array([900, 600]), seconds=s),
        "seconds": lambda: save_arrays(kept, grey=grey, size=np.array([900, 600]), seconds=np.zeros(3)),
        "npy": lambda: np.save(open(kept, "wb"), grey),
    }
    for what, damage in damages.items():
        kept.unlink(missing_ok=True)
        damage()
        got = R.extract_window(photo, opts, cache, "p.jpg")
        assert got[0].tobytes() == fresh[0].tobytes() and got[1].tobytes() == fresh[1].tobytes(), what
        assert load_arrays(kept, ("grey", "size"))["grey"].shape == (267, 400), what  # made right
    kept.unlink()
    os.mkfifo(kept)
    got = R.extract_window(photo, opts, cache, "p.jpg")  # would hang for ever if the pipe were opened
    assert got[0].tobytes() == fresh[0].tobytes()
    assert load_arrays(kept, ("grey",))["grey"].shape == (267, 400)  # replaced by a whole copy
    rng = np.random.default_rng(3)
    for _ in range(300):
        bad = bytearray(good)
        for at in rng.integers(0, len(bad), rng.integers(1, 5)):
            bad[at] = int(rng.integers(0, 256))
        kept.write_bytes(bytes(bad))
        g, w, h = cache.read(photo, "p.jpg", 400)
        assert (w, h) == (900, 600) and np.array_equal(g, grey)


def test_a_read_that_cannot_be_kept_still_counts(tmp_path):
    """The cache's folder cannot be written (a file where it should be): the
    read is used, nothing is kept, no error."""
    photo = _photo(tmp_path / "p.jpg")
    (tmp_path / "features").write_text("a file, not a folder")
    opts = R.SfmOptions(max_image_size=400, window=0.5, peak_threshold=0.002)
    cache = R.ReadCache(tmp_path / "features", {"p.jpg": "d"})
    assert R.extract_window(photo, opts, cache, "p.jpg")[0].tobytes() == R.extract_window(photo, opts)[0].tobytes()
    assert (tmp_path / "features").read_text() == "a file, not a folder"


def test_a_truncated_detection_in_the_cache_costs_a_detection(tmp_path):
    """OpenCV's kept detections: a file cut short (a zip without its end)
    raised BadZipFile out of the extract stage before; now it is detected
    again, as a damaged file of any other kind was; so is a whole one whose
    arrays are not of their shapes; and a link in the place of its lock
    file is never followed."""
    folder = tmp_path / "images"
    folder.mkdir()
    _photo(folder / "0.jpg", 320, 240)
    keys = {"0.jpg": "k0"}
    first = cvsift.detections(folder, ["0.jpg"], tmp_path / "c", keys, 3200, 0.001, 1000)
    path = tmp_path / "c" / "k0.npz"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    again = cvsift.detections(folder, ["0.jpg"], tmp_path / "c", keys, 3200, 0.001, 1000)
    assert np.array_equal(first["0.jpg"].keypoints, again["0.jpg"].keypoints)
    assert cvsift.Detection.load(path) is not None  # made right
    det = first["0.jpg"]
    save_arrays(path, keypoints=det.keypoints, response=np.float32(1.0), descriptors=det.descriptors,
                seconds=np.float64(0.1))  # whole, but its response not a list: not used
    assert cvsift.Detection.load(path) is None
    # the lock file's place taken by a link to someone's file: never followed, the detection made without it
    path.unlink()
    (tmp_path / "c" / ".k0.lock").unlink()
    theirs = tmp_path / "theirs.txt"
    os.symlink(theirs, tmp_path / "c" / ".k0.lock")
    again = cvsift.detections(folder, ["0.jpg"], tmp_path / "c", keys, 3200, 0.001, 1000)
    assert np.array_equal(first["0.jpg"].keypoints, again["0.jpg"].keypoints) and not theirs.exists()


def test_tune_reads_and_enhances_each_file_once_and_never_writes_through_a_link(survey, tmp_path, monkeypatch):
    """Four of the demo survey's images, CLAHE and the sweep with the
    refine rounds: one kept read per distinct file (the threshold and
    DSP-SIFT candidates of the original read the originals', those of an
    enhancement the images its first candidate made, which no later one
    makes again); and the ranking that of a tune in which every candidate
    enhances and reads its own (both turned off, in this process), measure
    for measure.  A killed run's half-written file there is removed by the
    next run; a ``features`` folder that is a symbolic link is refused
    before any work, and nothing is written where it points."""
    import json
    import shutil
    import subprocess
    import sys

    from tiepoint.experiment import tune as T
    from tiepoint.experiment.options import VariantSpec

    cmd = [sys.executable, "-m", "tiepoint", "tune", str(survey.dark), str(tmp_path / "ws"), "--methods", "clahe",
           "--sample", "4", "--patch", "4", "--sample-image-size", "400", "--jobs", "2", "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    rows = doc["ranking"]
    pipelines = {row["pipeline"] for row in rows if row["pipeline"]}
    by_name = {row["name"]: row for row in rows}
    order = [n for rnd in doc["rounds"] for n in rnd]
    maker = {}
    for n in order:
        if by_name[n]["pipeline"]:
            maker.setdefault(by_name[n]["pipeline"], n)
    again = [n for n in order if by_name[n]["pipeline"] and maker[by_name[n]["pipeline"]] != n]
    assert len(rows) >= 8 and again  # candidates of an enhancement made before them (CLAHE with DSP-SIFT, ...)
    kept = sorted((tmp_path / "ws" / "features").glob("grey-*.npz"))
    assert len(kept) == 4 * (1 + len(pipelines))  # the originals' four; each enhancement's four (shrunk to 400)
    variants = tmp_path / "ws" / "tune" / "variants"
    for name in again:
        assert not (variants / name / "images").exists(), name  # read the images made before, not made again

    measures = lambda d: [{k: v for k, v in row.items() if k != "seconds"} for row in d["ranking"]]
    one = T.tune(survey.dark, tmp_path / "one", T.TuneOptions(methods=["clahe"], sample=4, patch=4, image_size=400,
                                                              jobs=1), log=lambda m: None)
    assert measures(one) == measures(doc)  # one process, the same borrowing and kept reads
    assert all(not (tmp_path / "one" / "tune" / "variants" / n / "images").exists() for n in again)

    def own_work(self, c):  # every candidate enhances and reads its own, as before
        return self.ctx, VariantSpec(c.name, c.kind, self.images, c.pipeline, c.peak_threshold,
                                     dict(c.detector)), T.SAMPLE_STAGES

    monkeypatch.setattr(R.ReadCache, "read", lambda self, path, name, size: R.read_grey(path, size))
    monkeypatch.setattr(T.SampleRuns, "_work", own_work)
    plain = T.tune(survey.dark, tmp_path / "plain", T.TuneOptions(methods=["clahe"], sample=4, patch=4,
                                                                   image_size=400, jobs=1), log=lambda m: None)
    assert not list((tmp_path / "plain").glob("features/grey-*"))
    assert all((tmp_path / "plain" / "tune" / "variants" / n / "images").is_dir() for n in again)
    assert plain["sample"] == doc["sample"] and plain["rounds"] == doc["rounds"]
    assert measures(plain) == measures(doc)

    # a run killed while it kept a read leaves its temporary file: the next run (under the lock) removes it
    stale = tmp_path / "ws" / "features" / ".tiepoint-killed.part"
    stale.write_bytes(b"half a read")
    r = subprocess.run(cmd + ["--sample-window", "0.6"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    assert not stale.exists()

    # the workspace's own features folder swapped for a link to someone's folder, the tune asked again
    # with other options (so that it has work to do)
    shutil.rmtree(tmp_path / "ws" / "features")
    (tmp_path / "theirs").mkdir()
    os.symlink(tmp_path / "theirs", tmp_path / "ws" / "features")
    r = subprocess.run(cmd + ["--sample-window", "0.7"], capture_output=True, text=True, timeout=900)
    assert r.returncode != 0 and "symbolic link" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert list((tmp_path / "theirs").iterdir()) == []
    assert (tmp_path / "ws" / "tune.json").is_file()  # refused before any work: the last answer still there


def test_the_features_folder_of_a_workspace_is_never_a_link(survey, tmp_path):
    """Where OpenCV's detections and the sample's reads are kept: a
    symbolic link there is refused, naming it (the OpenCV extraction wrote
    through one before)."""
    from tiepoint.experiment.context import StageContext
    from tiepoint.experiment.options import ExperimentOptions

    (tmp_path / "theirs").mkdir()
    (tmp_path / "ws").mkdir()
    os.symlink(tmp_path / "theirs", tmp_path / "ws" / "features")
    ctx = StageContext.open(survey.dark, tmp_path / "ws", ExperimentOptions(sfm=R.SfmOptions(window=0.5)))
    with pytest.raises(ValueError, match="features: a symbolic link"):
        ctx.features
    # made a link after the run's own check: the stage that would write there fails in one line
    from tiepoint.experiment import stages as S
    from tiepoint.experiment.options import VariantSpec
    from tiepoint.sfm.ledger import StageError

    with pytest.raises(StageError, match="original: .*features: a symbolic link"):
        S.extract(ctx, VariantSpec("original", "original", survey.dark))
    assert list((tmp_path / "theirs").iterdir()) == []
    (tmp_path / "ws" / "features").unlink()
    assert ctx.features == tmp_path / "ws" / "features"
