"""The built-in rendered survey: the default rendering unchanged, the
procedural terrain, the lens, GPS in the EXIF and a real CRS, and a survey
that is kept when asked for again (``tiepoint demo``)."""

import hashlib
import json
import os
import time

import cv2
import numpy as np
import pycolmap
import pyproj
import pytest

from tiepoint.cli import main
from tiepoint.survey.render import (DRONE_LENS, ProceduralTerrain, SurveySpec, _dms, camera_rays, gps_fixes,
                                           make_survey, open_survey, surface_distance, survey_problem, terrain_kind)
from tiepoint.geo.gcp import parse_gcp
from tiepoint.sfm import reconstruct as R

pycolmap.logging.minloglevel = 2

# 2 x 2 images of 320 x 240 at 30 m: a ground sampling distance of 0.108 m, as the default survey's
TINY = dict(cols=2, rows=2, width=320, height=240, altitude=30.0, targets=4, seed=3)
UTM32N = "EPSG:32632"


def _target_centre(grey: np.ndarray, near: np.ndarray, r: int = 4) -> np.ndarray:
    """The centre of a quadrant target within 1.5 px of ``near`` (COLMAP
    pixel coordinates: the first pixel's centre at 0.5), from the image
    alone: the point about which the 9 x 9 pixels around it are most nearly
    symmetric (the target is unchanged by a half turn), found on a grid of
    0.1 px and then 0.01 px."""
    d = np.stack(np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1)), -1).reshape(-1, 2)
    best = np.asarray(near, float)
    for step in (0.1, 0.01):
        o = np.arange(-15, 16) * step
        c = np.stack([g.ravel() for g in np.meshgrid(o, o)], 1) + best - 0.5  # OpenCV's pixel coordinates
        a, b = (cv2.remap(grey, (c[:, None, 0] + k * d[:, 0]).astype(np.float32),
                          (c[:, None, 1] + k * d[:, 1]).astype(np.float32), cv2.INTER_CUBIC) for k in (1, -1))
        best = c[np.argmin(((a - b) ** 2).sum(1))] + 0.5
    return best


def _observations(root, margin=16):
    g = parse_gcp(root / "gcp_list.txt")
    spec = open_survey(root).spec
    for t in g.targets.values():
        for o in t.observations:
            if margin <= o.x < spec.width - margin and margin <= o.y < spec.height - margin:
                yield t, o


def test_default_rendering_is_the_earlier_versions_byte_for_byte(tmp_path):
    # hashes of the survey as the renderer before the procedural terrain, the lens and GPS wrote it
    # (same OpenCV and NumPy rounding assumed: other builds may differ in the last bit of a pixel);
    # but for the true camera, written as RADIAL (k2 = 0) since 17 December 2026 instead of SIMPLE_RADIAL
    make_survey(tmp_path, SurveySpec(cols=2, rows=2, width=160, height=120, altitude=20.0, targets=4, seed=3))
    want = {"bright/IMG_0001.jpg": "fe531ed888a359c670785eaa5dae48a609cef6426888c837bdf3010f68ac2e21",
            "dark/IMG_0004.jpg": "0495fa9f4c7a997056b20fffb87afe1b2717b768f8c0796d490b7c7c74b27125",
            "gcp_list.txt": "abad68fc8183c2d8e1b3fab75f8f863e1854167b46cfa1da5769c8c7db28c0fd",
            "terrain.npz": "2e05928c31a8abd819b84f28b7ec917c2a58271571e81b099d82effc0aa21954",
            "truth/images.bin": "5b98bf06eda33367f13d4a1bb7e87643d792313225465e8e415971ad492f31ce",
            "truth/cameras.bin": "576b6849284cf42d215f238a041c5c2a0c4ca5b963f9c21e6b72d815541df4fa"}
    got = {rel: hashlib.sha256((tmp_path / rel).read_bytes()).hexdigest() for rel in want}
    assert got == want


def test_block_shapes_and_terrain_choice():
    assert SurveySpec().terrain == "auto" and terrain_kind(SurveySpec()) == "raster"  # the published demo
    s = SurveySpec.for_images(20)
    assert (s.cols, s.rows) == (5, 4)
    for n in (50, 200, 800, 1000):
        s = SurveySpec.for_images(n)
        assert n <= s.cols * s.rows < n + s.cols and terrain_kind(s) == "procedural"


def test_procedural_terrain_memory_does_not_grow_with_the_block():
    spec = SurveySpec(terrain="procedural")
    small = ProceduralTerrain(spec, (0.0, 0.0, 200.0, 200.0))
    big = ProceduralTerrain(spec, (0.0, 0.0, 3000.0, 3000.0))  # a raster at 4 cm: 5.6e9 cells
    size = [sum(v.nbytes for v in vars(t).values() if isinstance(v, np.ndarray))
            + sum(a.nbytes for a in t.noise) for t in (small, big)]
    assert size[1] < 80e6 and size[1] - size[0] < 10e6  # only the table of 12 m fields grows


@pytest.mark.parametrize("terrain", ["raster", "procedural"])
def test_targets_lie_on_the_true_surface(tmp_path, terrain):
    s = make_survey(tmp_path, SurveySpec(terrain=terrain, **TINY))
    xyz = np.array(list(s.targets.values()))
    # metres; the raster's terrain.npz holds means of 5 x 5 cells, a few cm off on this small, steep block
    assert surface_distance(xyz, tmp_path / "terrain.npz").max() < (0.05 if terrain == "raster" else 0.01)


def test_rendering_workers_write_the_same_files(tmp_path):
    spec = SurveySpec(terrain="procedural", crs=UTM32N, gps_noise_m=2.0,
                      **{**TINY, "cols": 5, "rows": 4, "width": 160, "height": 120})
    make_survey(tmp_path / "one", spec)
    make_survey(tmp_path / "two", spec, jobs=2)
    assert (tmp_path / "one" / "survey.json").read_bytes() == (tmp_path / "two" / "survey.json").read_bytes()


def test_procedural_ground_looks_like_the_raster(tmp_path):
    grey = {}
    for terrain in ("raster", "procedural"):
        s = make_survey(tmp_path / terrain, SurveySpec(terrain=terrain, **TINY))
        grey[terrain] = np.array([cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(s.bright.iterdir())],
                                 float)
    for stat in (np.mean, np.std):
        assert stat(grey["procedural"]) == pytest.approx(stat(grey["raster"]), rel=0.2)


def test_lens_rays_are_colmaps_undistortion():
    spec = SurveySpec(k1=-0.2, k2=0.05, **TINY)
    rays = camera_rays(spec, supersample=2)
    cam = spec.camera(2)
    assert cam.model.name == "RADIAL" and list(cam.params)[3:] == [-0.2, 0.05]
    h, w = rays.shape[:2]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    uv = cam.img_from_cam(rays.reshape(-1, 3))
    assert np.abs(uv - np.stack([u.ravel(), v.ravel()], 1)).max() < 1e-6
    # and the corners really bend: the same pixel's ray without the lens points elsewhere
    plain = camera_rays(SurveySpec(**TINY), supersample=2)
    assert np.abs(rays[0, 0, :2] - plain[0, 0, :2]).max() * cam.params[0] > 20  # pixels at 2x


@pytest.mark.parametrize("terrain", ["raster", "procedural"])
@pytest.mark.parametrize("lens", [(0.0, 0.0), (-0.2, 0.05)])
def test_true_camera_projects_each_target_where_the_image_shows_it(tmp_path, terrain, lens):
    k1, k2 = lens
    s = make_survey(tmp_path, SurveySpec(terrain=terrain, k1=k1, k2=k2, **TINY))
    truth = pycolmap.Reconstruction(s.truth)
    cam = truth.camera(1)
    assert cam.model.name == "RADIAL" and len(cam.params) == 5  # k2 = 0 for a one-term lens
    errors, pinhole_shift = [], []
    for t, o in _observations(s.root):
        im = truth.find_image_with_name(o.image)
        pc = im.cam_from_world() * t.xyz
        assert np.allclose(cam.img_from_cam(pc), [o.x, o.y], atol=1e-3)  # gcp_list.txt is the true projection
        grey = cv2.imread(str(s.bright / o.image), cv2.IMREAD_GRAYSCALE).astype(np.float32)
        errors.append(np.linalg.norm(_target_centre(grey, np.array([o.x, o.y]) + [0.8, -0.7]) - [o.x, o.y]))
        f, cx, cy = cam.params[0], cam.params[1], cam.params[2]
        pinhole_shift.append(np.linalg.norm([f * pc[0] / pc[2] + cx - o.x, f * pc[1] / pc[2] + cy - o.y]))
    assert len(errors) >= 12
    # sub-pixel; the raster's targets are painted on its 4 cm cells, up to 0.26 px off on their own
    worst, mean = (0.45, 0.3) if terrain == "raster" else (0.25, 0.1)
    assert max(errors) < worst and np.mean(errors) < mean, errors
    if k1:
        assert max(pinhole_shift) > 3.0  # the lens moved them: a pinhole camera would miss


def test_gps_in_exif_and_gcp_list_in_utm(tmp_path):
    s = make_survey(tmp_path, SurveySpec(crs=UTM32N, **TINY))
    doc = json.loads((tmp_path / "survey.json").read_text())
    assert doc["crs"] == UTM32N and doc["origin"] == [500000.0, 5300000.0, 600.0]
    assert doc["gps"]["noise_m"] == 0.0 and doc["gps"]["rmse_xy_m"] < 1e-3 and doc["gps"]["rmse_z_m"] < 1e-3
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", UTM32N, always_xy=True)
    for name, centre in s.centres.items():
        bm = pycolmap.Bitmap.read(str(s.dark / name), False)
        lat, lon, alt = bm.exif_latitude(), bm.exif_longitude(), bm.exif_altitude()
        assert 47.8 < lat < 47.9 and 8.9 < lon < 9.1  # on land in southern Germany
        e, n = to_utm.transform(lon, lat)
        assert np.allclose([e, n, alt], s.to_crs(centre), atol=0.005), name  # metres
    g = parse_gcp(tmp_path / "gcp_list.txt")
    assert "32632" in pyproj.CRS.from_wkt(g.crs_wkt).to_string()
    for name, t in g.targets.items():
        assert np.allclose(s.from_crs(t.xyz), s.targets[name], atol=1e-4)
    # COLMAP takes the positions as priors
    db = tmp_path / "database.db"
    R.extract(db, s.dark, sorted(s.centres), R.SfmOptions())
    database = pycolmap.Database.open(db)
    try:
        assert database.num_pose_priors() == 4
        # the default camera model is RADIAL (f, cx, cy, k1, k2), one camera for the survey
        cameras = database.read_all_cameras()
        assert [(c.model.name, len(c.params)) for c in cameras] == [("RADIAL", 5)]
    finally:
        database.close()
    assert R.has_gps(db)


def test_gps_noise_is_seeded_and_of_the_size_asked():
    centres = np.random.default_rng(0).uniform(0, 500, (3000, 3))
    exact = gps_fixes(SurveySpec(crs=UTM32N), centres)
    noisy = gps_fixes(SurveySpec(crs=UTM32N, gps_noise_m=2.0), centres)
    assert np.array_equal(noisy, gps_fixes(SurveySpec(crs=UTM32N, gps_noise_m=2.0), centres))
    assert not np.array_equal(noisy, gps_fixes(SurveySpec(crs=UTM32N, gps_noise_m=2.0, seed=1), centres))
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", UTM32N, always_xy=True)
    err = np.stack([*to_utm.transform(noisy[:, 1], noisy[:, 0]), noisy[:, 2]], 1) \
        - np.stack([*to_utm.transform(exact[:, 1], exact[:, 0]), exact[:, 2]], 1)
    assert np.std(err, axis=0) == pytest.approx([2.0, 2.0, 2.0], rel=0.06)
    assert np.abs(np.mean(err, axis=0)).max() < 0.15


@pytest.mark.parametrize("degrees", [47.8417, 9.0, 47.99999999999, 0.0166666666666, 179.9999999999999])
def test_exif_degrees_minutes_seconds(degrees):
    d, m, s = (float(v) for v in _dms(degrees))
    assert d == int(d) and m == int(m) and 0 <= m < 60 and 0 <= s < 60  # a carry never leaves 60 seconds
    assert d + m / 60 + s / 3600 == pytest.approx(degrees, abs=0.5e-6 / 3600)  # to half a millionth of a second


def test_noise_does_not_change_the_pixels(tmp_path):
    a = make_survey(tmp_path / "a", SurveySpec(crs=UTM32N, **TINY))
    b = make_survey(tmp_path / "b", SurveySpec(crs=UTM32N, gps_noise_m=2.0, **TINY))
    for name in a.centres:
        assert np.array_equal(cv2.imread(str(a.bright / name)), cv2.imread(str(b.bright / name)))
    assert json.loads((b.root / "survey.json").read_text())["gps"]["rmse_xy_m"] > 0.5


@pytest.mark.parametrize("bad, reason", [
    (dict(gps_noise_m=2.0), "needs a crs"),
    (dict(crs="EPSG:4326"), "not a projected CRS"),
    (dict(crs="not a crs"), "not a projection"),
    (dict(k1=-1.0), "folds the image"),
    (dict(terrain="voxels"), "terrain"),
])
def test_spec_refuses(bad, reason):
    with pytest.raises(ValueError, match=reason):
        SurveySpec(**bad)


def test_a_survey_is_kept_only_while_it_checks_out(tmp_path):
    spec = SurveySpec(crs=UTM32N, **TINY)
    s = make_survey(tmp_path, spec)
    assert survey_problem(tmp_path, spec) is None
    again = open_survey(tmp_path)
    assert again.spec == spec and again.crs == UTM32N and np.array_equal(again.origin, s.origin)
    assert all(np.array_equal(again.centres[n], c) for n, c in s.centres.items())
    assert "k1 0.0 -> -0.1" in survey_problem(tmp_path, SurveySpec(crs=UTM32N, k1=-0.1, **TINY))
    img = tmp_path / "dark" / "IMG_0002.jpg"
    data = bytearray(img.read_bytes())
    data[-10] ^= 1  # same size, other bytes
    img.write_bytes(bytes(data))
    assert survey_problem(tmp_path, spec) == "dark/IMG_0002.jpg has changed"
    img.unlink()
    assert survey_problem(tmp_path, spec) == "dark/IMG_0002.jpg is missing"
    # a smaller survey in the same folder takes the larger one's images away
    small = SurveySpec(**{**TINY, "rows": 1})
    make_survey(tmp_path, small)
    assert sorted(p.name for p in (tmp_path / "bright").iterdir()) == ["IMG_0001.jpg", "IMG_0002.jpg"]
    assert survey_problem(tmp_path, small) is None
    (tmp_path / "bright" / "IMG_0009.jpg").write_bytes((tmp_path / "bright" / "IMG_0001.jpg").read_bytes())
    assert "did not render (bright/IMG_0009.jpg" in survey_problem(tmp_path, small)


def _mtimes(folder):
    return {p: p.stat().st_mtime_ns for p in sorted(folder.rglob("*")) if p.is_file()}


def test_demo_keeps_the_survey_it_rendered(tmp_path, capsys):
    args = ["demo", str(tmp_path), "--images", "4", "--image-size", "160x120", "--terrain", "procedural",
            "--render-only"]
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "[1/3] survey: rendering 4 images (2 x 2)" in err and "rendered 4/4 images" in err
    first = _mtimes(tmp_path / "survey")
    doc = json.loads((tmp_path / "survey" / "survey.json").read_text())
    assert doc["crs"] == UTM32N and doc["gps"]["noise_m"] == 2.0 and doc["images"] == 4
    time.sleep(0.01)
    assert main(args) == 0
    assert "kept" in capsys.readouterr().err
    assert _mtimes(tmp_path / "survey") == first
    assert main(args[:3] + ["6"] + args[4:]) == 0  # another size: rendered again
    assert "another survey (cols 2 -> 3" in capsys.readouterr().err
    later = _mtimes(tmp_path / "survey")
    assert all(later[p] != t for p, t in first.items() if p in later)
    assert len(list((tmp_path / "survey" / "dark").iterdir())) == 6


def test_demo_with_a_stray_image_in_a_subfolder_says_so_instead_of_rendering_every_time(tmp_path, capsys):
    # the experiment reads bright/ and dark/ recursively; the renderer used to delete only its own
    # top-level names but flag any image, so every demo rendered the survey again and never kept it
    args = ["demo", str(tmp_path), "--images", "4", "--image-size", "160x120", "--terrain", "procedural",
            "--render-only"]
    assert main(args) == 0
    stray = tmp_path / "survey" / "dark" / "extra" / "mine.png"
    stray.parent.mkdir()
    stray.write_bytes(b"not really a png")
    assert survey_problem(tmp_path / "survey", open_survey(tmp_path / "survey").spec) == \
        "dark/ holds images the survey did not render (dark/extra/mine.png ...)"
    before = _mtimes(tmp_path / "survey")
    capsys.readouterr()
    assert main(args) == 2
    assert capsys.readouterr().err == (f"tiepoint: {stray}: not an image the survey renders; move it out of "
                                       f"{tmp_path / 'survey' / 'dark'} (the experiment would read it)\n")
    assert _mtimes(tmp_path / "survey") == before  # nothing rendered, nothing deleted
    stray.unlink()
    assert main(args) == 0
    assert "are the ones asked for (survey.json): kept" in capsys.readouterr().err
    assert _mtimes(tmp_path / "survey") == {p: t for p, t in before.items() if p != stray}


def test_the_renderer_deletes_only_its_own_names_also_of_a_file_that_appears_while_it_renders(tmp_path):
    spec = SurveySpec(crs=UTM32N, **TINY)
    make_survey(tmp_path, spec)
    late = tmp_path / "bright" / "mine" / "holiday.png"

    def copy_one_in(done, total):
        if done == 1:
            late.parent.mkdir(exist_ok=True)
            late.write_bytes(b"copied in meanwhile")

    make_survey(tmp_path, SurveySpec(**{**TINY, "rows": 1}), progress=copy_one_in)  # fewer images: IMG_0003... go
    assert late.read_bytes() == b"copied in meanwhile"
    assert sorted(p.name for p in (tmp_path / "bright").glob("*.jpg")) == ["IMG_0001.jpg", "IMG_0002.jpg"]
    with pytest.raises(ValueError, match="holiday.png: not an image the survey renders"):
        make_survey(tmp_path, spec)


def test_demo_options_reach_the_survey(tmp_path, capsys):
    assert main(["demo", str(tmp_path), "--images", "4", "--image-size", "160x120", "--lens", "--no-gps",
                 "--terrain", "procedural", "--render-only"]) == 0
    doc = json.loads((tmp_path / "survey" / "survey.json").read_text())
    assert doc["terrain"] == "procedural" and doc["crs"].startswith("+proj=tmerc") and doc["gps"] is None
    assert doc["camera"]["model"] == "RADIAL" and doc["camera"]["params"][3:] == list(DRONE_LENS)
    assert (doc["spec"]["width"], doc["spec"]["height"]) == (160, 120)
    capsys.readouterr()
    assert main(["demo", str(tmp_path), "--image-size", "160", "--render-only"]) == 2
    assert "--image-size expects WIDTHxHEIGHT, got '160'" in capsys.readouterr().err
    assert main(["demo", str(tmp_path), "--crs", "EPSG:4326", "--render-only"]) == 2
    assert "not a projected CRS" in capsys.readouterr().err


@pytest.mark.slow
def test_demo_second_run_reuses_rendering_and_stages(tmp_path, capsys):
    args = ["demo", str(tmp_path), "--images", "4", "--image-size", "320x240", "--jobs", "1"]
    t = time.perf_counter()
    assert main(args) == 0
    first_seconds = time.perf_counter() - t
    capsys.readouterr()
    survey = _mtimes(tmp_path / "survey")
    t = time.perf_counter()
    assert main(args) == 0
    second_seconds = time.perf_counter() - t
    err = capsys.readouterr().err
    assert "[1/3] survey:" in err and "kept" in err and "[3/3] report" in err
    assert _mtimes(tmp_path / "survey") == survey
    doc = json.loads((tmp_path / "experiment" / "results.json").read_text())
    assert doc["timing"]["resumed"] is True  # no stage of the experiment ran again
    assert second_seconds < first_seconds / 2
    assert os.path.isfile(tmp_path / "experiment" / "report.html")
    # the camera model is an option of the demo too (RADIAL by default); another one redoes the features
    assert doc["options"]["sfm"]["camera_model"] == "RADIAL"
    assert main(args + ["--camera-model", "SIMPLE_RADIAL"]) == 0
    capsys.readouterr()
    doc = json.loads((tmp_path / "experiment" / "results.json").read_text())
    assert doc["options"]["sfm"]["camera_model"] == "SIMPLE_RADIAL" and "resumed" not in doc["timing"]
    model = pycolmap.Reconstruction(next((tmp_path / "experiment" / "variants" / "original" / "sparse").glob("*/0")))
    assert {c.model.name for c in model.cameras.values()} == {"SIMPLE_RADIAL"}
