"""Pose errors against a reference model, on models built by hand (no COLMAP run)."""

import math

import numpy as np
import pycolmap
import pytest

from tiepoint.sfm.reconstruct import pose_errors


def _rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    t = math.radians(deg)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(t) * k + (1 - math.cos(t)) * k @ k


def _model(centres, rotations):
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=100, height=100, params=[100, 50, 50])
    cam.camera_id = 1
    rec.add_camera_with_trivial_rig(cam)
    for i, (c, r) in enumerate(zip(centres, rotations), start=1):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"{i}.jpg", camera_id=1, image_id=i),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(r), -r @ c))
    return rec


@pytest.mark.parametrize("line", [False, True])
def test_pose_errors_zero_for_a_similar_copy(line):
    rng = np.random.default_rng(0)
    n = 8
    centres = np.c_[np.arange(n) * 1.0, np.zeros(n), np.zeros(n)] if line else rng.normal(size=(n, 3)) * 3
    rots = [_rot(rng.normal(size=3), rng.uniform(0, 40)) for _ in range(n)]
    ref = _model(centres, rots)
    # the same cameras in another world frame: X' = s R X + t
    s, r_w, t = 2.5, _rot([0.3, 1, 0.2], 70), np.array([4.0, -2.0, 9.0])
    moved = [s * r_w @ c + t for c in centres]
    moved_rots = [r @ r_w.T for r in rots]
    e = pose_errors(_model(moved, moved_rots), ref)
    assert e["images"] == n
    assert e["position_median"] < 1e-6
    # with every centre on one line the rotation about that line is not fixed by the
    # centres; orientations fix it (centre-only alignment gave tens of degrees here)
    assert e["rotation_max_deg"] < 1e-4


def test_pose_errors_measure_a_known_rotation_error():
    rng = np.random.default_rng(1)
    centres = rng.normal(size=(6, 3)) * 3
    rots = [_rot(rng.normal(size=3), 20) for _ in range(6)]
    bad = list(rots)
    bad[2] = _rot([0, 0, 1], 2.0) @ rots[2]  # one camera turned by 2 degrees
    e = pose_errors(_model(centres, bad), _model(centres, rots))
    assert e["rotation_max_deg"] == pytest.approx(2.0, abs=0.4)
    assert e["rotation_median_deg"] < 0.5


def test_zlib_survives_pycolmap(tmp_path):
    """Regression: with pycolmap 4.2.1 imported before zlib, compressing
    (np.savez_compressed, gzip) aborted the process."""
    import subprocess
    import sys

    code = ("import tiepoint.sfm.reconstruct, zlib, io, numpy as np; b = io.BytesIO(); "
            "np.savez_compressed(b, a=np.arange(10000.0)); c = zlib.compressobj(); "
            "print(len(c.compress(b'y' * 100000) + c.flush()))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-500:]


def _small_model(folder):
    """Two images seeing three points, written as COLMAP's binary files."""
    rec = _model([np.zeros(3), np.array([1.0, 0, 0])], [np.eye(3), np.eye(3)])
    for k, x in enumerate((-1.0, 0.0, 1.0)):
        track = pycolmap.Track()
        for i in (1, 2):
            im = rec.image(i)
            im.points2D.append(pycolmap.Point2D(np.array([50.0 + 10 * k, 50.0])))
            track.add_element(i, len(im.points2D) - 1)
        rec.add_point3D(np.array([x, 0.0, 5.0]), track)
    folder.mkdir(parents=True)
    rec.write(folder)
    return folder


@pytest.mark.parametrize("name,cut,why", [
    ("points3D.bin", lambda b: b"", "cut short (0 bytes, not even a count)"),
    ("points3D.bin", lambda b: b[:len(b) - 9], "cut short in the track of point 3 of 3"),
    ("points3D.bin", lambda b: b[:8 + 67 + 10], "cut short at point 2 of 3"),  # a point with 2 views: 67 bytes
    ("points3D.bin", lambda b: b + b"\0", "1 bytes after its 3 points"),
    ("images.bin", lambda b: b[:len(b) // 2], "cut short"),
    ("cameras.bin", lambda b: b"\xff" * 8 + b[8:], "cut short (its count does not fit"),
    ("frames.bin", lambda b: b[:3], "cut short (its count does not fit its 3 bytes)"),
])
def test_a_model_file_cut_short_is_named_and_never_handed_to_colmap(tmp_path, name, cut, why):
    from tiepoint.io.colmap_arrays import model_problem
    from tiepoint.sfm.reconstruct import load_models, read_model

    model = _small_model(tmp_path / "sparse" / "0")
    # (three points: read whole, though the floor of a model, is_model, leaves it out of load_models' list)
    assert model_problem(model) is None and read_model(model).num_points3D() == 3
    f = model / name
    f.write_bytes(cut(f.read_bytes()))
    assert model_problem(model).startswith(f"{f}: {why}")
    with pytest.raises(ValueError, match="cut short|bytes after"):
        load_models(tmp_path / "sparse")


def test_an_empty_points_file_costs_no_memory(tmp_path):
    """pycolmap reads a count from an empty points3D.bin and allocated 8 to 17 GB for minutes (the
    fault test of a model cut short took the suite's process to 17 GB); here under a 3 GB limit."""
    import resource
    import subprocess
    import sys

    model = _small_model(tmp_path / "sparse" / "0")
    (model / "points3D.bin").write_bytes(b"")

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))

    code = ("import tiepoint\nfrom pathlib import Path\nfrom tiepoint.sfm.reconstruct import load_models\n"
            f"try:\n    load_models(Path({str(tmp_path / 'sparse')!r}))\n"
            "except ValueError as e:\n    print('refused:', e)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, preexec_fn=limit)
    assert r.returncode == 0 and r.stdout.startswith(f"refused: {model / 'points3D.bin'}: cut short"), r.stderr[-500:]


def test_spatial_neighbours_from_the_k_d_tree_are_those_of_every_distance():
    """The k-d tree (issue 28) gives each image the same nearest neighbours
    as sorting every distance would, ties (a regular grid) going by name."""
    import math

    from tiepoint.sfm.pairs import spatial

    def brute(positions, k, max_distance):
        names = sorted(positions)
        xy = np.array([positions[n][:2] for n in names], float)
        out = set()
        for i, n in enumerate(names):
            d = [(float(np.hypot(*(xy[j] - xy[i]))), j) for j in range(len(names)) if j != i]
            for dj, j in sorted(d)[:k]:
                if dj <= max_distance:
                    out.add(tuple(sorted((n, names[j]))))
        return sorted(out)

    rng = np.random.default_rng(3)
    grid = {f"G{i:03d}": np.array([i % 9 * 10.0, i // 9 * 10.0, 50.0]) for i in range(81)}
    scattered = {f"S{i:03d}": np.r_[rng.normal(0, 50, 2), 60.0] for i in range(150)}
    for positions in (grid, scattered):
        for k, md in ((1, math.inf), (4, math.inf), (8, 15.0), (20, math.inf)):
            assert spatial(positions, k, md) == brute(positions, k, md)
    # the corner's four: two at 10 m, one at 14.1 m, and of the two at 20 m the first by name (G002, not G018)
    assert [p for p in spatial(grid, 4) if p[0] == "G000"] == [("G000", "G001"), ("G000", "G002"), ("G000", "G009"),
                                                              ("G000", "G010")]


def _seeing(names: list[str], points: int) -> pycolmap.Reconstruction:
    """A model registering the images ``names`` (their ids in the order
    given), every image seeing each of ``points`` 3D points."""
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create(1, pycolmap.CameraModelId.SIMPLE_PINHOLE, 100.0, 100, 100)
    rec.add_camera_with_trivial_rig(cam)
    for i, n in enumerate(names, 1):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=n, camera_id=1, image_id=i),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.array([float(i), 0, 0])))
    for k in range(points):
        track = pycolmap.Track()
        for i in range(1, len(names) + 1):
            im = rec.image(i)
            im.points2D.append(pycolmap.Point2D(np.array([10.0 + k, 50.0])))
            track.add_element(i, len(im.points2D) - 1)
        rec.add_point3D(np.array([k * 0.1, 0.0, 5.0]), track)
    return rec


def test_a_degenerate_fit_is_not_a_model_and_the_largest_is_what_it_reconstructs():
    """Issue 27, item 6: four images over three points (reprojection 0) was
    taken as the largest model over a pair with 118 points."""
    from tiepoint.sfm.reconstruct import is_model, largest_first

    degenerate, pair = _seeing(["a", "b", "c", "d"], 3), _seeing(["e", "f"], 118)
    assert not is_model(degenerate) and is_model(pair)
    assert not is_model(_seeing(["a", "b", "c"], 9))  # fewer than 10 points
    assert not is_model(_seeing(list("abcdefgh"), 15)) and is_model(_seeing(list("abcdefgh"), 16))  # 2 per image
    assert [m.num_points3D() for m in largest_first([degenerate, pair])] == [118]
    big = _seeing(list("ghijk"), 40)
    assert [m.num_points3D() for m in largest_first([pair, big])] == [40, 118]  # more images first


def test_registration_in_a_sample_is_counted_per_patch():
    """Issue 26, item 3: separate patches may give a model each, but two
    models inside one patch are a split: per patch, only the images of its
    largest model count."""
    from tiepoint.sfm.reconstruct import patch_registration

    patches = [["a", "b", "c", "d", "e", "f"], ["g", "h", "i", "j"]]
    split = [_seeing(["a", "b", "c"], 30), _seeing(["d", "e", "f"], 40), _seeing(["g", "h", "i", "j"], 50)]
    reg, pts, obs = patch_registration(split, patches)
    assert reg == {"d", "e", "f", "g", "h", "i", "j"}  # patch 1: the model with more points of two equal ones
    assert pts == 90 and obs == 40 * 3 + 50 * 4
    whole = [_seeing(list("abcdefghij"), 25)]  # one model across both patches counts in each
    assert patch_registration(whole, patches)[0] == set("abcdefghij") and patch_registration(whole, patches)[1] == 25
    assert patch_registration([_seeing(["a", "b", "c", "d"], 3)], patches) == (set(), 0, 0)  # degenerate: nothing


def test_the_first_octave_is_colmaps_unless_asked():
    """COLMAP's doubled first octave (-1) by default at every size; 0 where
    asked.  The default is the old -1 in the stage's fingerprint, so
    workspaces made with it resume."""
    from dataclasses import replace

    from tiepoint.sfm.reconstruct import SfmOptions

    auto = SfmOptions()
    assert auto.first_octave is None and auto.resolved().first_octave == -1
    assert SfmOptions(max_image_size=4272).resolved().first_octave == -1
    assert SfmOptions(first_octave=0).resolved().first_octave == 0
    assert SfmOptions(first_octave=-1).resolved() == SfmOptions(first_octave=-1)
    assert auto.resolved().fields("extract") == SfmOptions(first_octave=-1).fields("extract")
    assert "first_octave" not in auto.resolved().fields("extract")
    assert "first_octave" in SfmOptions(first_octave=0).fields("extract")
    assert replace(auto, first_octave=0).fields("extract") != auto.resolved().fields("extract")
    with pytest.raises(ValueError, match="first octave"):
        SfmOptions(first_octave=2)


@pytest.mark.parametrize("saved_by_then", [True, False])
def test_a_workspace_saved_with_the_size_rule_reads_back_the_octave_it_was_extracted_at(tmp_path, saved_by_then):
    """A workspace saved from 23 to 24 December (its options name
    ``octave_side``; failed before with a TypeError, "not a readable
    experiment record") reopens, for ``dense``, with the first octave each
    variant's features were extracted at, as that version chose it per
    variant: 0 for COLMAP's SIFT on images read at 1,000 px or more, -1
    below (a half-size candidate's 800 px too) and for OpenCV's; so they
    are reused, not extracted again.  One saved before or after reads the
    first octave it names (unset: -1)."""
    import json
    from dataclasses import replace

    import cv2

    from tiepoint.experiment.compare import Experiment
    from tiepoint.experiment.options import ExperimentOptions
    from tiepoint.experiment.stages import octave_then

    photos = tmp_path / "photos"
    (photos / "sub").mkdir(parents=True)
    for k, name in enumerate(("p0.jpg", "sub/p1.jpg")):
        cv2.imwrite(str(photos / name), np.full((800, 1200, 3), 90 + k, np.uint8))
    ws = tmp_path / "ws"
    ws.mkdir()
    options = ExperimentOptions().todict()
    assert "octave_side" not in options and options["octave_by_size"] is False
    del options["octave_by_size"]
    if saved_by_then:
        options["octave_side"] = None
    (ws / "experiment.json").write_text(json.dumps({"images": str(photos), "options": options, "command": "c"},
                                                   default=str))
    exp, command = Experiment.reopen(ws)
    assert command == "c" and exp.opts.octave_by_size is saved_by_then and exp.opts.sfm.first_octave is None
    # the flag tampered with in the record: refused in one line, as any unreadable option is
    from tiepoint.experiment.options import ExperimentError

    tampered = json.loads((ws / "experiment.json").read_text())
    tampered["options"].pop("octave_side", None)
    tampered["options"]["octave_by_size"] = [1, 2]
    (ws / "experiment.json").write_text(json.dumps(tampered))
    with pytest.raises(ExperimentError, match="octave_by_size must be true or false"):
        Experiment.reopen(ws)
    (ws / "experiment.json").write_text(json.dumps({"images": str(photos), "options": options, "command": "c"},
                                                   default=str))
    names = ["p0.jpg", "sub/p1.jpg"]
    sfm = exp.opts.sfm
    assert octave_then(photos, names, sfm) == 0
    assert octave_then(photos, names, replace(sfm, max_image_size=800)) == -1  # a half-size candidate
    assert octave_then(photos, names, replace(sfm, extractor="opencv")) == -1
    assert octave_then(photos, ["p0.jpg"], replace(sfm, max_image_size=1000)) == 0
    assert octave_then(tmp_path, ["missing.jpg"], sfm) == -1  # unreadable: what that version did too

    # the extract stage of the reopened experiment: the features of the octave that version chose
    from tiepoint.experiment import stages as S
    from tiepoint.experiment.options import VariantSpec
    from tiepoint.sfm.reconstruct import SfmOptions, extract

    rng = np.random.default_rng(3)
    for name in names:
        cv2.imwrite(str(photos / name), cv2.GaussianBlur(rng.integers(0, 255, (800, 1200), np.uint8), (0, 0), 3))
    exp.opts = replace(exp.opts, sfm=replace(exp.opts.sfm, max_features=100))
    S.extract(exp.ctx, VariantSpec("original", "original", photos))
    want = tmp_path / f"octave-{0 if saved_by_then else -1}.db"
    extract(want, photos, names, replace(exp.opts.sfm, first_octave=0 if saved_by_then else -1))
    got = {}
    for db in (exp.ws.variant("original").database, want):
        d = pycolmap.Database.open(db)
        try:
            got[db] = {im.name: np.asarray(d.read_keypoints(im.image_id)) for im in d.read_all_images()}
        finally:
            d.close()
    a, b = got.values()
    assert sorted(a) == names and all(np.array_equal(a[n], b[n]) for n in names)


@pytest.mark.slow
def test_a_real_photograph_read_at_1600_px_keeps_the_doubled_octaves_features(shared, tmp_path):
    """Found on real surveys (issue 29): the default of 23 December, the
    first octave 0 from 1,000 px, chosen on renders whose texture fills the
    feature cap either way, found half the features on brighton's DJI
    photographs at 1,600 x 900 (5,304 against 11,190 per image) and half
    the 3D points.  The default extraction is COLMAP's doubled octave's,
    feature for feature (failed before the fix)."""
    from tiepoint.sfm.reconstruct import SfmOptions, extract, feature_stats

    folder = shared("brighton", "images")
    name = sorted(p.name for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg"))[0]
    got = {}
    for label, opts in (("default", SfmOptions()), ("-1", SfmOptions(first_octave=-1)),
                        ("0", SfmOptions(first_octave=0))):
        db = tmp_path / f"{label}.db"
        extract(db, folder, [name], opts)
        d = pycolmap.Database.open(db)
        try:
            im = d.read_all_images()[0]
            got[label] = np.asarray(d.read_keypoints(im.image_id))
        finally:
            d.close()
        assert feature_stats(db).keypoints_per_image[name] == len(got[label])
    assert np.array_equal(got["default"], got["-1"])
    assert len(got["0"]) < 0.75 * len(got["-1"])  # what the old default gave: the reason it is not one


def test_an_images_features_do_not_depend_on_the_threads_that_extract_the_set(tmp_path):
    """The look extracts with every core: COLMAP's features of each image are
    the same whether one thread or eight extract the set, and so are the
    images' numbers (COLMAP numbers an image when a thread finishes it: the
    tune killed and resumed on CI differed from a clean one, for the numbers
    decide each pair's order in the matcher)."""
    from PIL import Image

    from tiepoint.sfm.reconstruct import SfmOptions, extract

    rng = np.random.default_rng(1)
    folder = tmp_path / "img"
    folder.mkdir()
    base = np.clip(rng.normal(0, 1, (300, 500)).cumsum(0).cumsum(1), -1e9, 1e9)
    base = (255 * (base - base.min()) / (np.ptp(base) + 1e-9)).astype(np.uint8)
    for i in range(12):
        Image.fromarray(np.stack([base[:, 15 * i:15 * i + 320][:240]] * 3, -1)).save(folder / f"{i:02d}.jpg")
    names = sorted(p.name for p in folder.iterdir())
    out = {}
    for run, threads in enumerate((1, 8, 8, 8)):
        db = tmp_path / f"t{run}.db"
        extract(db, folder, names, SfmOptions(threads=threads, max_features=500, single_camera=False))
        d = pycolmap.Database.open(db)
        try:
            out[run] = [(im.image_id, im.camera_id, im.name, np.asarray(d.read_keypoints(im.image_id)).tobytes(),
                         np.asarray(d.read_descriptors(im.image_id).data).tobytes())
                        for im in sorted(d.read_all_images(), key=lambda im: im.image_id)]
        finally:
            d.close()
    assert [x[2] for x in out[0]] == names
    assert out[1] == out[0] and out[2] == out[0] and out[3] == out[0]


def test_renumbered_images_keep_their_gps_priors_and_camera(shared, tmp_path):
    """The renumbering in name order remakes the images by COLMAP's own
    reader: the GPS pose priors of the EXIF and the camera are those of a
    one-thread extraction (brighton, DJI EXIF)."""
    from tiepoint.sfm.reconstruct import SfmOptions, extract

    folder = shared("brighton", "images")
    names = sorted(p.name for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg"))[:6]
    out = []
    for run, threads in enumerate((1, 6)):
        db = tmp_path / f"t{run}.db"
        extract(db, folder, names, SfmOptions(threads=threads, max_image_size=320, max_features=200))
        d = pycolmap.Database.open(db)
        try:
            images = sorted(d.read_all_images(), key=lambda im: im.image_id)
            out.append(([im.name for im in images], [str(c) for c in d.read_all_cameras()],
                        [(p.corr_data_id.id, np.asarray(p.position).tolist()) for p in d.read_all_pose_priors()]))
        finally:
            d.close()
    assert out[0][0] == names and len(out[0][2]) == len(names)
    assert out[1] == out[0]


def test_a_renumbering_killed_midway_leaves_nothing_behind(tmp_path):
    """kill -9 while a database was renumbered leaves its half-written copy
    beside it; the next extraction removes it (with one thread it renumbers
    nothing, so nothing else would) and writes a whole database."""
    from PIL import Image

    from tiepoint.sfm.reconstruct import SfmOptions, database_images, extract

    rng = np.random.default_rng(2)
    folder = tmp_path / "img"
    folder.mkdir()
    base = (255 * rng.random((240, 400))).astype(np.uint8)
    for i in range(3):
        Image.fromarray(np.stack([base[:, 20 * i:20 * i + 320]] * 3, -1)).save(folder / f"{i}.jpg")
    db = tmp_path / "v" / "database.db"
    db.parent.mkdir()
    stale = [db.parent / "database.part.ordered.db", db.parent / "database.part.ordered.db-journal"]
    for p in stale:
        p.write_bytes(b"half a database")
    extract(db, folder, ["0.jpg", "1.jpg", "2.jpg"], SfmOptions(threads=1, max_features=200))
    assert not any(p.exists() for p in stale)
    assert database_images(db) == ["0.jpg", "1.jpg", "2.jpg"]
