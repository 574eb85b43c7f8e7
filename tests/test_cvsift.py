"""OpenCV's SIFT into COLMAP's database (issue 29): one detection at the
sweep's lowest threshold gives every member the keypoints of a detection
at its own threshold, byte for byte; the database is COLMAP's own."""

import numpy as np
import pycolmap
import pytest
from PIL import Image

from tiepoint.sfm import cvsift


def _scene(tmp_path, n=3, w=320, h=240):
    """Photos of one textured plane seen from shifted viewpoints, with EXIF (a focal length)."""
    rng = np.random.default_rng(0)
    big = np.clip(rng.normal(0, 1, (h * 2, w * 3)).cumsum(0).cumsum(1), -1e9, 1e9)
    big = (255 * (big - big.min()) / (np.ptp(big) + 1e-9)).astype(np.uint8)
    big = np.clip(big.astype(int) + rng.integers(0, 60, big.shape), 0, 255).astype(np.uint8)
    ex = Image.Exif()
    ex[0x010F], ex[0x0110] = "Test", "Cam"
    ex.get_ifd(0x8769)[0x920A] = 5.0
    ex.get_ifd(0x8769)[0xA405] = 30
    folder = tmp_path / "images"
    folder.mkdir()
    for i in range(n):
        crop = big[h // 4: h // 4 + h, 20 * i: 20 * i + w]
        Image.fromarray(np.stack([crop] * 3, -1)).save(folder / f"{i}.jpg", quality=95, exif=ex)
    return folder


def test_rootsift_bytes_by_hand():
    d = np.zeros((1, 128), np.float32)
    d[0, 0], d[0, 1] = 3.0, 1.0  # L1 4: 0.75 and 0.25; square roots 0.866 and 0.5; times 512: 443 -> 255, 256 -> 255
    d[0, 2] = 0.0
    out = cvsift.rootsift_bytes(d)
    assert out.dtype == np.uint8 and out[0, 0] == 255 and out[0, 1] == 255 and out[0, 2] == 0
    e = np.full((1, 128), 1.0, np.float32)  # each 1/128: sqrt = 0.0884, times 512 = 45.25 -> 45
    assert set(cvsift.rootsift_bytes(e)[0]) == {45}


def test_one_detection_serves_every_threshold_of_the_sweep(tmp_path):
    folder = _scene(tmp_path, n=2)
    for name in ("0.jpg", "1.jpg"):
        low = cvsift.detect(folder / name, 3200, 0.001, 8192)
        assert np.all(np.diff(low.response) <= 0)  # strongest first
        for t in (0.02 / 3, 0.004, 0.002):
            direct = cvsift.detect(folder / name, 3200, t, 8192)
            k1, d1 = cvsift.keypoints_at(low, t, 8192)
            k2, d2 = cvsift.keypoints_at(direct, t, 8192)
            assert len(k1) > 0 and np.array_equal(k1, k2) and np.array_equal(d1, d2)
        k, _ = cvsift.keypoints_at(low, 0.001, 50)  # a cap keeps the strongest
        assert len(k) == 50 and np.array_equal(k, low.keypoints[:50])


def test_the_database_is_colmaps_own(tmp_path):
    folder = _scene(tmp_path, n=3)
    names = ["0.jpg", "1.jpg", "2.jpg"]
    dets = cvsift.detections(folder, names, tmp_path / "cache", {n: n.replace(".", "_") for n in names}, 3200,
                             0.001, 4096)
    ro = pycolmap.ImageReaderOptions()
    ro.camera_model = "RADIAL"
    db_path = tmp_path / "database.db"
    cvsift.write_database(db_path, folder, names, pycolmap.CameraMode.SINGLE, ro,
                          lambda n: cvsift.keypoints_at(dets[n], 0.002, 4096))
    db = pycolmap.Database.open(db_path)
    try:
        (cam,) = db.read_all_cameras()
        assert cam.model_name == "RADIAL" and cam.has_prior_focal_length and (cam.width, cam.height) == (320, 240)
        for im in db.read_all_images():
            kp = db.read_keypoints(im.image_id)
            want, _ = cvsift.keypoints_at(dets[im.name], 0.002, 4096)
            assert np.array_equal(kp, want) and db.read_descriptors(im.image_id).data.dtype == np.uint8
            assert 0.5 <= kp[:, 0].min() and kp[:, 0].max() <= 320 and kp[:, 1].max() <= 240  # COLMAP's +0.5 pixels
    finally:
        db.close()
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = 1
    pycolmap.match_exhaustive(db_path, matching_options=mo, device=pycolmap.Device.cpu)
    db = pycolmap.Database.open(db_path)
    try:
        assert db.num_verified_image_pairs() == 3 and db.num_inlier_matches() > 100  # COLMAP matches them
    finally:
        db.close()


def test_detections_are_made_once_and_shared(tmp_path, monkeypatch):
    folder = _scene(tmp_path, n=2)
    calls = []
    real = cvsift.detect
    monkeypatch.setattr(cvsift, "detect", lambda *a: calls.append(a[0].name) or real(*a))
    keys = {"0.jpg": "k0", "1.jpg": "k1"}
    first = cvsift.detections(folder, ["0.jpg", "1.jpg"], tmp_path / "c", keys, 3200, 0.001, 1000, threads=2)
    again = cvsift.detections(folder, ["0.jpg", "1.jpg"], tmp_path / "c", keys, 3200, 0.001, 1000)
    assert sorted(calls) == ["0.jpg", "1.jpg"]  # the second run read the cache
    assert all(np.array_equal(first[n].keypoints, again[n].keypoints) for n in keys)
    (tmp_path / "c" / "k0.npz").write_bytes(b"damaged")
    cvsift.detections(folder, ["0.jpg"], tmp_path / "c", keys, 3200, 0.001, 1000)
    assert calls.count("0.jpg") == 2  # a damaged cache file costs a detection, nothing else


def test_pairs_matched_in_chunks_give_the_database_of_one_call(tmp_path, monkeypatch):
    """Issue 29: a long matching reports its progress, pair chunk by pair
    chunk; each pair is matched and verified on its own, so the same."""
    import shutil

    from tiepoint.sfm import reconstruct as R

    folder = _scene(tmp_path, n=4)
    names = sorted(p.name for p in folder.iterdir())
    dets = cvsift.detections(folder, names, tmp_path / "cache", {n: n for n in names}, 3200, 0.002, 2000)
    ro = pycolmap.ImageReaderOptions()
    one, many = tmp_path / "one.db", tmp_path / "many.db"
    cvsift.write_database(one, folder, names, pycolmap.CameraMode.SINGLE, ro,
                          lambda n: cvsift.keypoints_at(dets[n], 0.002, 2000))
    shutil.copy(one, many)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("\n".join(f"{a} {b}" for i, a in enumerate(names) for b in names[i + 1:]) + "\n")
    R.match(one, "pairs", R.SfmOptions(), pairs)
    said = []
    monkeypatch.setattr(R, "MATCH_CHUNK", 2)
    R.match(many, "pairs", R.SfmOptions(), pairs, progress=lambda d, t, s: said.append((d, t)))
    assert said == [(2, 6), (4, 6), (6, 6)]

    def geometries(path):
        db = pycolmap.Database.open(path)
        try:
            ids, gs = db.read_two_view_geometries()
            return {int(i): np.asarray(g.inlier_matches).tobytes() for i, g in zip(ids, gs)}, db.num_matches()
        finally:
            db.close()

    assert geometries(one) == geometries(many) and geometries(one)[1] > 0


# ------------------------------------------------ COLMAP's SIFT in a window (tune's sample, issue 26)


def _db_features(database):
    db = pycolmap.Database.open(database)
    try:
        im = db.read_all_images()[0]
        return np.asarray(db.read_keypoints(im.image_id)), np.asarray(db.read_descriptors(im.image_id).data)
    finally:
        db.close()


@pytest.mark.parametrize("size, dsp", [(3200, False), (200, False), (3200, True)])
def test_the_whole_window_is_colmaps_own_extraction(tmp_path, size, dsp):
    """``extract_window`` at window 1 gives what COLMAP's extract_features
    stores for the image: the same keypoints (to float32 rounding of the
    affine shape) and the same descriptor bytes; shrunk to 200 px too (COLMAP
    scales the keypoints back), and with DSP-SIFT."""
    from tiepoint.sfm import reconstruct as R

    folder = _scene(tmp_path, n=1)
    opts = R.SfmOptions(max_image_size=size, dsp=dsp)
    R.extract(tmp_path / "db.db", folder, ["0.jpg"], opts)
    kp, desc = _db_features(tmp_path / "db.db")
    k2, d2 = R.extract_window(folder / "0.jpg", opts)
    assert len(kp) > 50 and kp.shape == k2.shape
    assert np.abs(kp[:, :2] - k2[:, :2]).max() == 0 and np.abs(kp - k2).max() < 1e-4
    assert np.array_equal(desc, d2)


def test_a_window_takes_the_centre_at_the_full_density(tmp_path):
    """Window 0.5: keypoints only in the centred half of the width and of
    the height, in the image's own pixels; the cap scaled by the area; and
    written through the extract stage, the database's camera is the whole
    image's."""
    from tiepoint.sfm import reconstruct as R

    folder = _scene(tmp_path, n=2)
    whole = R.extract_window(folder / "0.jpg", R.SfmOptions())[0]
    half = R.extract_window(folder / "0.jpg", R.SfmOptions(window=0.5))[0]
    assert half[:, 0].min() >= 80 and half[:, 0].max() <= 240 and half[:, 1].min() >= 60 and half[:, 1].max() <= 180
    inside = (whole[:, 0] >= 80) & (whole[:, 0] <= 240) & (whole[:, 1] >= 60) & (whole[:, 1] <= 180)
    assert 0.6 * inside.sum() <= len(half) <= 1.4 * inside.sum()  # about the same keypoints there (borders aside)
    capped = R.extract_window(folder / "0.jpg", R.SfmOptions(window=0.5, max_features=400))[0]
    assert len(capped) <= 2 * 100  # 400 x a quarter, with second orientations
    R.extract(tmp_path / "w.db", folder, ["0.jpg", "1.jpg"], R.SfmOptions(window=0.5))
    R.extract(tmp_path / "full.db", folder, ["0.jpg", "1.jpg"], R.SfmOptions())

    def cameras(path):
        db = pycolmap.Database.open(path)
        try:
            return [(c.width, c.height, list(c.params)) for c in db.read_all_cameras()]
        finally:
            db.close()

    assert cameras(tmp_path / "w.db") == cameras(tmp_path / "full.db")  # the EXIF focal length of the whole image
    assert cameras(tmp_path / "w.db")[0][:2] == (320, 240)
    assert np.array_equal(_db_features(tmp_path / "w.db")[0], half)
    for bad in (0.05, 1.5, "half"):
        with pytest.raises(ValueError, match="window"):
            R.SfmOptions(window=bad)
    with pytest.raises(ValueError, match="window"):
        R.SfmOptions(window=0.5, extractor="opencv")


def test_the_window_scales_the_affine_shape_as_colmap_when_x_and_y_shrink_apart(tmp_path):
    """A 600 x 599 image read at 301 px is shrunk by 1.993 across and
    1.997 down: COLMAP scales a keypoint's a11 and a21 by the first, a12
    and a22 by the second (found by review: the two were swapped)."""
    from tiepoint.sfm import reconstruct as R

    rng = np.random.default_rng(2)
    big = np.clip(rng.normal(0, 1, (599, 600)).cumsum(0).cumsum(1), -1e9, 1e9)
    big = (255 * (big - big.min()) / (np.ptp(big) + 1e-9)).astype(np.uint8)
    folder = tmp_path / "odd"
    folder.mkdir()
    Image.fromarray(np.stack([big] * 3, -1)).save(folder / "0.jpg", quality=95)
    opts = R.SfmOptions(max_image_size=301)
    R.extract(tmp_path / "db.db", folder, ["0.jpg"], opts)
    kp, desc = _db_features(tmp_path / "db.db")
    k2, d2 = R.extract_window(folder / "0.jpg", opts)
    assert len(kp) > 20 and kp.shape == k2.shape and np.array_equal(desc, d2)
    assert np.abs(kp - k2).max() < 1e-4


def test_a_window_of_an_image_narrower_than_the_least_window_stays_inside_it(tmp_path):
    from tiepoint.sfm import reconstruct as R

    folder = tmp_path / "thin"
    folder.mkdir()
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (400, 10, 3), dtype=np.uint8)).save(folder / "0.png")
    kp, _ = R.extract_window(folder / "0.png", R.SfmOptions(window=0.5))
    assert len(kp) == 0 or (kp[:, 0].min() >= 0 and kp[:, 0].max() <= 10)
