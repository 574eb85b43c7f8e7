"""Ground control: the parser, the control/check split, georeferencing with
check points, DSM and orthophoto on the synthetic survey (known truth), and
copr's real targets."""

import math
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from tiepoint.geo.gcp import GcpError, Observation, Target, parse_gcp, split_targets
from tiepoint.geo.georeference import georeference, triangulate
from tiepoint.geo.raster import NODATA, dsm_and_ortho, dsm_from_points, fill_holes


def _write(tmp_path, text, name="gcp_list.txt"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("header,epsg", [
    ("+proj=utm +zone=11 +ellps=WGS84 +datum=WGS84 +units=m +no_defs", None),
    ("EPSG:32611", 32611),
    ("WGS84 UTM 11N", 32611),
    ("WGS84 UTM 33S", 32733),
])
def test_header_forms(tmp_path, header, epsg):
    import pyproj

    g = parse_gcp(_write(tmp_path, f"{header}\n1 2 3 10 20 a.jpg gcp1\n"))
    crs = pyproj.CRS.from_wkt(g.crs_wkt)
    if epsg:
        assert crs.to_epsg() == epsg
    else:
        assert crs.utm_zone == "11N"


def test_lines_comments_tabs_and_unnamed_targets(tmp_path):
    text = ("EPSG:32611\n# a comment line\n"
            "100.5\t200.25\t3\t10\t20\tIMG 1.jpg\tgcpA\n"  # tabs: a name with a space
            "100.5 200.25 3 30 40 IMG_2.jpg gcpA   # trailing comment\n"
            "\n"
            "7 8 9 1 2 IMG_3.jpg\n"
            "7 8 9 5 6 IMG_4.jpg\n"
            "1 1 1 5 6 IMG_4.jpg\n")
    g = parse_gcp(_write(tmp_path, text))
    assert sorted(g.targets) == ["gcpA", "target01", "target02"]
    a = g.targets["gcpA"]
    assert a.xyz.tolist() == [100.5, 200.25, 3.0]
    assert [o.image for o in a.observations] == ["IMG 1.jpg", "IMG_2.jpg"]
    assert [o.image for o in g.targets["target01"].observations] == ["IMG_3.jpg", "IMG_4.jpg"]
    assert not g.flat_z


@pytest.mark.parametrize("line,why", [
    ("1 2 3 4 5", "expected 6 or 7 fields"),
    ("1 2 3 4 5 a.jpg b c", "expected 6 or 7 fields"),
    ("1 2 x 4 5 a.jpg", "must be numbers"),
    ("1 2 3 -4 5 a.jpg", "must not be negative"),
    ("1 2 nan 4 5 a.jpg", "finite"),
])
def test_bad_lines_name_the_line(tmp_path, line, why):
    p = _write(tmp_path, f"EPSG:32611\n1 2 3 4 5 ok.jpg g1\n{line}\n")
    with pytest.raises(GcpError) as e:
        parse_gcp(p)
    assert f"{p}:3:" in str(e.value) and why in str(e.value)


def test_bad_files(tmp_path):
    with pytest.raises(GcpError, match="empty"):
        parse_gcp(_write(tmp_path, "# nothing\n"))
    with pytest.raises(GcpError, match=":1: .*not a projection"):
        parse_gcp(_write(tmp_path, "1 2 3 4 5 a.jpg\n"))
    with pytest.raises(GcpError, match="no observations"):
        parse_gcp(_write(tmp_path, "EPSG:32611\n"))
    with pytest.raises(GcpError, match="other coordinates"):
        parse_gcp(_write(tmp_path, "EPSG:32611\n1 2 3 4 5 a.jpg g\n1 2 4 4 5 b.jpg g\n"))
    with pytest.raises(GcpError, match="cannot be read"):
        parse_gcp(tmp_path / "missing.txt")


def test_a_repeated_line_is_dropped_with_a_warning_and_a_conflict_is_an_error(tmp_path):
    p = _write(tmp_path, "EPSG:32611\n1 2 3 10 20 a.jpg g1\n1 2 3 30 40 b.jpg g1\n1 2 3 10 20 a.jpg g1\n"
                         "7 8 9 1 2 c.jpg\n7 8 9 1.0 2.00 c.jpg\n")
    g = parse_gcp(p)
    assert [(o.image, o.line) for o in g.targets["g1"].observations] == [("a.jpg", 2), ("b.jpg", 3)]
    assert len(g.targets["target01"].observations) == 1
    assert g.warnings == [f"{p}:4: repeats line 2 (g1 in a.jpg); dropped",
                          f"{p}:6: repeats line 5 (target01 in c.jpg); dropped"]
    assert parse_gcp(_write(tmp_path, "EPSG:32611\n1 2 3 10 20 a.jpg g1\n", "clean.txt")).warnings == []
    p = _write(tmp_path, "EPSG:32611\n1 2 3 10 20 a.jpg g1\n1 2 3 30 40 b.jpg g1\n1 2 3 11 20 a.jpg g1\n")
    with pytest.raises(GcpError) as e:
        parse_gcp(p)
    assert str(e.value) == (f"{p}:4: target g1 is observed in a.jpg twice at different pixels "
                            "(line 2: 10 20; line 4: 11 20)")


def _grid_targets(n=3):
    return {f"t{i}{j}": Target(f"t{i}{j}", np.array([i * 10.0, j * 10.0, 0.0])) for i in range(n) for j in range(n)}


def test_split_corners_spread_and_explicit():
    t = _grid_targets()
    control, check = split_targets(t, auto="corners")
    assert len(check) == 4 and set(check) == {"t00", "t02", "t20", "t22"}  # the four corners
    control, check = split_targets(t, auto="spread")
    assert len(check) == 4 and len(control) == 5 and not set(check) & set(control)
    assert split_targets(t, auto="spread") == (control, check)  # seeded: the same split again
    assert split_targets(t, check=["t11"]) == (sorted(set(t) - {"t11"}), ["t11"])
    with pytest.raises(ValueError, match="unknown check"):
        split_targets(t, check=["nope"])
    # never fewer than three control points
    assert split_targets(dict(list(t.items())[:4]))[1] == [split_targets(dict(list(t.items())[:4]))[1][0]]


def test_dsm_from_points_and_holes():
    xyz = np.array([[0.1, 0.1, 1.0], [0.2, 0.2, 3.0], [0.15, 0.12, 2.0], [2.5, 2.5, 7.0]])
    grid, (x0, ytop, res) = dsm_from_points(xyz, resolution=1.0)
    assert grid.shape == (3, 3) and (x0, ytop) == (0.1, 2.5)
    assert grid[2, 0] == 2.0  # median of 1, 2, 3 in the bottom-left cell
    assert grid[0, 2] == 7.0 and (grid == NODATA).sum() == 7
    assert fill_holes(grid)[1, 1] in (2.0, 7.0) and (fill_holes(grid) != NODATA).all()


@pytest.fixture(scope="module")
def bright_model(experiment):
    _, _, v = experiment
    return pycolmap.Reconstruction(v["reference"]["paths"]["models"][0] + "/0")


@pytest.mark.slow
def test_exact_observations_give_near_zero_check_errors(bright_model, survey):
    g = parse_gcp(survey.root / "gcp_list.txt")
    control, check = split_targets(g.targets)
    acc, _ = georeference(bright_model, g, control, check)
    assert len(acc["check"]) == len(check) and not acc["untriangulated"]
    # GSD is 0.11 m: the SfM model from exact target pixels puts check points within centimetres
    assert acc["rmse_xy"] < 0.05 and acc["rmse_z"] < 0.15
    assert acc["z_meaningful"] and acc["control_rmse_xy"] < 0.05


@pytest.mark.slow
def test_pixel_noise_grows_errors_and_a_wrong_control_point_is_rejected(bright_model, survey):
    g = parse_gcp(survey.root / "gcp_list.txt")
    control, check = split_targets(g.targets)
    exact, _ = georeference(bright_model, g, control, check, mode="similarity")
    rng = np.random.default_rng(0)
    for t in g.targets.values():
        t.observations = [Observation(o.image, o.x + rng.normal(0, 3), o.y + rng.normal(0, 3), o.line)
                          for o in t.observations]
    noisy, _ = georeference(bright_model, g, control, check, mode="similarity")
    assert noisy["rmse_xy"] > exact["rmse_xy"] and noisy["rmse_z"] > exact["rmse_z"]
    assert noisy["rmse_xy"] < 1.0
    g = parse_gcp(survey.root / "gcp_list.txt")
    g.targets[control[0]].xyz = g.targets[control[0]].xyz + np.array([15.0, -10.0, 5.0])  # a typo in the file
    bad, _ = georeference(bright_model, g, control, check, mode="similarity")
    assert bad["rejected_control"] == [control[0]]
    assert bad["rmse_xy"] < 0.1


@pytest.mark.slow
def test_untriangulated_targets_are_listed_with_reasons(bright_model, survey):
    g = parse_gcp(survey.root / "gcp_list.txt")
    name = sorted(g.targets)[0]
    g.targets[name].observations = g.targets[name].observations[:1]
    t = triangulate(bright_model, g.targets[name])
    assert t.xyz is None and "needs 2" in t.reason
    control, check = split_targets(g.targets, check=[name])
    acc, _ = georeference(bright_model, g, control, check)
    assert acc["untriangulated"] == [{"name": name, "reason": t.reason}]
    assert math.isnan(acc["rmse_xy"])


def _nadir_orthophoto(rec, image_dir, dsm, grid, res):
    """The orthophoto by its definition, for the test below: every cell
    projected into every registered image in turn (no footprint windows, no
    cell skipped), kept from the first view that sees it most nadir, its
    colour sampled bilinearly from that image."""
    import cv2

    from tiepoint.io.images import read_image

    x0, ytop, _ = grid
    h, w = dsm.shape
    z = dsm.astype(np.float64)
    xs, ys = x0 + (np.arange(w) + 0.5) * res, ytop - (np.arange(h) + 0.5) * res
    gx, gy = np.meshgrid(xs, ys)
    origin = np.array([xs.mean(), ys.mean(), float(np.median(z))])
    p = np.c_[gx.ravel() - origin[0], gy.ravel() - origin[1], z.ravel() - origin[2]]
    best, pick, at = np.full(len(p), -1.0), np.full(len(p), -1), np.zeros((len(p), 2), np.float32)
    images = [rec.image(i) for i in sorted(rec.reg_image_ids())]
    for k, im in enumerate(images):
        m, cam = np.asarray(im.cam_from_world().matrix(), float), rec.camera(im.camera_id)
        t = m[:, :3] @ origin + m[:, 3]
        pc = np.stack([m[r, 0] * p[:, 0] + m[r, 1] * p[:, 1] + m[r, 2] * p[:, 2] + t[r] for r in range(3)], 1)
        uv = np.full((len(p), 2), -1.0)
        front = pc[:, 2] > 1e-9
        uv[front] = cam.img_from_cam(pc[front], False)
        seen = front & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height - 1)
        ray = np.asarray(im.projection_center(), float) - origin - p
        rx, ry, rz = ray[:, 0], ray[:, 1], ray[:, 2]
        cos = rz / np.maximum(np.sqrt(rx * rx + ry * ry + rz * rz), 1e-12)
        win = seen & (cos > best)
        best[win], pick[win], at[win] = cos[win], k, uv[win]
    out = np.zeros((len(p), 4), np.uint8)
    for k, im in enumerate(images):
        sel = np.flatnonzero(pick == k)
        if len(sel):
            pix = np.ascontiguousarray(read_image(image_dir / im.name).pixels[..., :3])
            for c in range(0, len(sel), 30000):  # remap wants maps under 32767 on a side
                part = sel[c:c + 30000]
                out[part, :3] = cv2.remap(pix, at[part, None, 0], at[part, None, 1], cv2.INTER_LINEAR).reshape(-1, 3)
            out[sel, 3] = 255
    return out.reshape(h, w, 4)


@pytest.mark.slow
def test_the_orthophoto_takes_each_cell_from_its_most_nadir_view(bright_model, survey):
    """The orthophoto, pixel for pixel, against its definition worked out
    cell by cell over every image (:func:`_nadir_orthophoto`): the
    footprint windows and the cells skipped because an earlier view saw
    them more nadir change the work, not one pixel."""
    from tiepoint.geo.raster import orthophoto

    g = parse_gcp(survey.root / "gcp_list.txt")
    control, check = split_targets(g.targets)
    _, geo = georeference(bright_model, g, control, check)
    xyz = np.array([p.xyz for p in geo.points3D.values()], float)
    dsm, grid = dsm_from_points(xyz)
    ortho, (ox, oy, res) = orthophoto(geo, survey.bright, dsm, grid, grid[2] / 4, max_side=300)
    assert (ox, oy) == grid[:2] and max(ortho.shape[:2]) <= 301 and 0.5 < (ortho[..., 3] > 0).mean()
    h, w = ortho.shape[:2]
    filled = cv2_resize(fill_holes(dsm), w, h)
    want = _nadir_orthophoto(geo, survey.bright, filled, grid, res)
    assert np.array_equal(ortho, want), f"{(ortho != want).any(2).sum()} of {h * w} pixels differ"


def cv2_resize(a, w, h):
    import cv2

    return cv2.resize(a, (w, h), interpolation=cv2.INTER_LINEAR)


@pytest.mark.slow
def test_dsm_matches_terrain_and_orthophoto_lands_on_the_ground(bright_model, survey, tmp_path):
    import rasterio

    g = parse_gcp(survey.root / "gcp_list.txt")
    control, check = split_targets(g.targets)
    _, geo = georeference(bright_model, g, control, check)
    r = dsm_and_ortho(geo, survey.bright, tmp_path, g.crs_wkt)
    truth = np.load(survey.root / "terrain.npz")
    with rasterio.open(r["dsm"]) as d:
        dsm = d.read(1)
        rows, cols = np.nonzero(dsm != d.nodata)
        xs, ys = rasterio.transform.xy(d.transform, rows, cols)
        assert d.crs is not None and d.nodata == NODATA
    tr = (np.array(xs) - float(truth["x0"])) / float(truth["res"])
    tc = (float(truth["y_top"]) - np.array(ys)) / float(truth["res"])
    inside = (tr >= 0) & (tr < truth["height"].shape[1] - 1) & (tc >= 0) & (tc < truth["height"].shape[0] - 1)
    true_z = truth["height"][tc[inside].astype(int), tr[inside].astype(int)]
    err = np.abs(dsm[rows[inside], cols[inside]] - true_z)
    assert np.median(err) < 0.25  # metres, on 8 m of relief, from the sparse cloud
    assert r["dsm_resolution_cm"] > 0
    with rasterio.open(r["orthophoto"]) as o:
        img = np.moveaxis(o.read(), 0, 2)
        tf = o.transform
        res = tf.a
    # each target is a black/white quadrant pattern: NW and SE white, NE and SW black
    hits = 0
    for t in g.targets.values():
        row, col = rasterio.transform.rowcol(tf, t.xyz[0], t.xyz[1])
        q = max(1, int(0.35 / res))
        if not (q <= row < img.shape[0] - q and q <= col < img.shape[1] - q) or img[row, col, 3] == 0:
            continue
        grey = img[..., :3].mean(2)
        # quadrant windows one pixel clear of the centre pixel (0.11 m: the placement tolerance)
        ne, sw = grey[row - q - 1:row - 1, col + 2:col + q + 2].mean(), grey[row + 2:row + q + 2, col - q - 1:col - 1].mean()
        nw, se = grey[row - q - 1:row - 1, col - q - 1:col - 1].mean(), grey[row + 2:row + q + 2, col + 2:col + q + 2].mean()
        assert min(nw, se) > max(ne, sw) + 60, t.name
        hits += 1
    assert hits >= len(g.targets) - 1


def test_copr_targets_and_flat_z(shared):
    g = parse_gcp(shared("copr", "gcp_list.txt"))
    assert len(g.targets) == 10 and sum(len(t.observations) for t in g.targets.values()) == 27
    assert g.flat_z


def test_similarity_from_coplanar_targets():
    """Regression: copr's targets all have Z = 0; pycolmap's estimate_sim3d
    gives no transform for coplanar points, so georeferencing failed."""
    from tiepoint.geo.georeference import robust_similarity, umeyama

    rng = np.random.default_rng(0)
    src = rng.normal(size=(6, 3))
    th = 0.7
    r = np.array([[math.cos(th), -math.sin(th), 0.2], [math.sin(th), math.cos(th), 0.1], [0, 0, 1.0]])
    r = np.linalg.qr(r)[0]
    dst = np.c_[rng.uniform(0, 50, (6, 2)) + [235000, 3811000], np.zeros(6)]  # flat, in UTM
    src = (dst - dst.mean(0)) @ r / 3.0  # the model frame: rotated and scaled
    assert pycolmap.estimate_sim3d(src, dst) is None
    m = umeyama(src, dst)
    assert np.abs(src @ m[:, :3].T + m[:, 3] - dst).max() < 1e-6
    bad = dst.copy()
    bad[2, 0] += 20.0
    m, inliers, _ = robust_similarity(src, bad, 0.5)
    assert inliers.tolist() == [True, True, False, True, True, True]
    assert umeyama(src[:3] * [1, 0, 0], dst[:3]) is None  # collinear: no answer


def test_threshold_from_the_data_rejects_a_gross_error():
    from tiepoint.geo.georeference import robust_similarity

    rng = np.random.default_rng(3)
    dst = np.c_[rng.uniform(0, 60, (7, 2)), rng.uniform(0, 3, 7)]
    src = dst / 2.0 + rng.normal(0, 0.2, dst.shape)  # a model that bends by decimetres
    bad = dst.copy()
    bad[4] += [12.0, -9.0, 0.0]
    m, inliers, thr = robust_similarity(src, bad, None, floor=0.05)
    assert inliers.tolist() == [True, True, True, True, False, True, True]
    assert 0.05 < thr < 5.0


# ----------------------------------------------------- a model built by hand (no COLMAP run)

F, W, H = 500.0, 640, 480
#: the georeferenced frame: geo = 2 Rz(90 deg) model + (500000, 4000000, 100)
_ROT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
_SHIFT = np.array([500000.0, 4000000.0, 100.0])
_POINTS = {"gcp01": (1.0, 1.0, 0.0), "gcp02": (3.0, -1.0, 0.5), "gcp03": (2.0, 2.0, -0.5),
           "gcp04": (1.0, -2.0, 1.0), "gcp05": (3.0, 1.5, 0.0)}


def _pinhole_model(xs=(0.0, 2.0, 4.0), unregistered=("IMG_9.jpg",)) -> pycolmap.Reconstruction:
    """Pinhole cameras (f 500 px, 640 x 480) looking along +z from z = -10 at x = xs, named IMG_1.jpg ...;
    the ``unregistered`` images are in the model without a pose."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=W, height=H,
                                                    params=[F, F, W / 2, H / 2], camera_id=1))
    for i, x in enumerate(xs, 1):
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.array([-x, 0.0, 10.0]))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"IMG_{i}.jpg", camera_id=1, image_id=i), pose)
    for k, name in enumerate(unregistered, 100):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=k))
    return rec


def _pixel(xyz, camera_x):
    """Where a model point falls in the camera at ``camera_x``: u = f (X - x) / (Z + 10) + 320, v likewise."""
    x, y, z = xyz
    return F * (x - camera_x) / (z + 10.0) + W / 2, F * y / (z + 10.0) + H / 2


def _gcp_lines(seen: dict[str, list[tuple[str, float]]]) -> str:
    """A gcp_list.txt: each target's surveyed position (the model point in the geo frame) and its pixels in
    the images given as (name, camera x)."""
    lines = ["EPSG:32611"]
    for name, views in seen.items():
        geo = 2.0 * _ROT @ np.array(_POINTS[name]) + _SHIFT
        for image, cx in views:
            u, v = _pixel(_POINTS[name], cx)
            lines.append(f"{geo[0]:.6f} {geo[1]:.6f} {geo[2]:.6f} {u:.6f} {v:.6f} {image} {name}")
    return "\n".join(lines) + "\n"


_ALL_THREE = [("IMG_1.jpg", 0.0), ("IMG_2.jpg", 2.0), ("IMG_3.jpg", 4.0)]


def test_georeference_of_a_model_built_by_hand(tmp_path):
    g = parse_gcp(_write(tmp_path, _gcp_lines({n: _ALL_THREE for n in _POINTS})))
    acc, _ = georeference(_pinhole_model(), g, ["gcp01", "gcp02", "gcp03", "gcp04"], ["gcp05"])
    assert acc["scale"] == pytest.approx(2.0, rel=1e-6)
    assert acc["rmse_xy"] < 1e-4 and acc["rmse_z"] < 1e-4 and not acc["untriangulated"]


def test_why_a_target_is_not_triangulated_names_each_image(tmp_path):
    g = parse_gcp(_write(tmp_path, "EPSG:32611\n1 2 3 10 20 IMG_7.jpg t\n1 2 3 10 20 IMG_9.jpg t\n"
                                   "1 2 3 700 10 IMG_1.jpg t\n1 2 3 100 100 IMG_2.jpg t\n"))
    t = triangulate(_pinhole_model(), g.targets["t"])
    assert t.xyz is None and t.views == 1
    assert t.reason == ("observed in IMG_7.jpg, IMG_9.jpg, IMG_1.jpg, IMG_2.jpg, only IMG_2.jpg usable "
                        "(not in the model: IMG_7.jpg; not registered: IMG_9.jpg; "
                        "pixel outside the 640x480 image: IMG_1.jpg (700, 10)); needs 2 registered images")


@pytest.fixture
def model_dir(tmp_path):
    d = tmp_path / "model"
    d.mkdir()
    _pinhole_model().write(d)  # the written model keeps the registered images only
    return d


def test_cli_georeference_writes_and_warns_of_repeated_lines(tmp_path, model_dir, capsys):
    import json

    from tiepoint.cli import main

    text = _gcp_lines({n: _ALL_THREE for n in _POINTS})
    gcp = _write(tmp_path, text + text.splitlines()[1] + "\n")
    out = tmp_path / "geo"
    assert main(["georeference", str(model_dir), str(gcp), "--check", "gcp05", "--out", str(out), "--json"]) == 0
    captured = capsys.readouterr()
    assert captured.err.splitlines() == [f"tiepoint: warning: {gcp}:17: repeats line 2 (gcp01 in IMG_1.jpg); dropped"]
    acc = json.loads(captured.out)
    assert acc["check_names"] == ["gcp05"] and acc["rmse_xy"] < 1e-4
    assert (out / "accuracy.json").is_file() and pycolmap.Reconstruction(out / "model").num_reg_images() == 3


def test_cli_georeference_says_which_targets_images_and_why(tmp_path, model_dir, capsys):
    from tiepoint.cli import main

    gcp = _write(tmp_path, _gcp_lines({"gcp01": _ALL_THREE, "gcp02": [("IMG_7.jpg", 0.0), ("IMG_8.jpg", 2.0)],
                                       "gcp03": [("IMG_9.jpg", 0.0), ("IMG_1.jpg", 0.0)], "gcp04": _ALL_THREE}))
    out = tmp_path / "geo"
    assert main(["georeference", str(model_dir), str(gcp), "--check", "gcp04", "--out", str(out)]) == 1
    assert capsys.readouterr().err.splitlines() == [
        "tiepoint: only 1 of 3 control points could be triangulated (gcp01), the similarity needs 3: "
        "gcp02: observed in IMG_7.jpg, IMG_8.jpg, none usable (not in the model: IMG_7.jpg, IMG_8.jpg); "
        "needs 2 registered images; "
        "gcp03: observed in IMG_9.jpg, IMG_1.jpg, only IMG_1.jpg usable (not in the model: IMG_9.jpg); "
        "needs 2 registered images"]
    assert not (out / "accuracy.json").exists()
    # a file whose images are none of the model's: say so
    gcp = _write(tmp_path, _gcp_lines({n: [("DJI_1.JPG", 0.0), ("DJI_2.JPG", 2.0)] for n in _POINTS}), "other.txt")
    assert main(["georeference", str(model_dir), str(gcp), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.endswith("(none of the 2 images that other.txt names is in the model, whose images are named like "
                        "IMG_1.jpg)\n") and err.count("\n") == 1


def test_cli_georeference_never_writes_over_its_input_model(tmp_path, model_dir, capsys):
    """``--out`` one level above the model (``sparse/0`` as MODEL, ``sparse`` as
    ``--out`` of a model folder called ``model``) made ``model/`` the input
    model itself, and the georeferenced model was written over it."""
    from tiepoint.cli import main

    gcp = _write(tmp_path, _gcp_lines({n: _ALL_THREE for n in _POINTS}))
    before = {p.name: p.read_bytes() for p in model_dir.iterdir()}
    assert main(["georeference", str(model_dir), str(gcp), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "its model/ is the input model" in err[0], err
    assert {p.name: p.read_bytes() for p in model_dir.iterdir()} == before


def test_cli_georeference_rerun_leaves_only_its_own_results(tmp_path, model_dir, capsys):
    """A second run into the same folder replaced the model and the record
    but kept the first run's DSM, orthophoto and GPS record beside them
    (another model's), and a run killed while it wrote left a half model.
    The model is now written aside and put in place whole, what an earlier
    run wrote and this one does not is removed, a killed run's leftovers
    go, and nothing else in the folder is touched."""
    import json
    import os

    from tiepoint.cli import main

    gcp = _write(tmp_path, _gcp_lines({n: _ALL_THREE for n in _POINTS}))
    out = tmp_path / "geo"
    assert main(["georeference", str(model_dir), str(gcp), "--check", "gcp05", "--out", str(out)]) == 0
    first = json.loads((out / "accuracy.json").read_text())
    mask = os.umask(0)
    os.umask(mask)
    assert (out / "model").stat().st_mode & 0o777 == 0o777 & ~mask  # as mkdir makes it, not mkdtemp's 0700
    # what an earlier run with --images and GPS wrote (and its marker says so), a run killed while it wrote its
    # model, and a file of the user's
    for name in ("dsm.tif", "orthophoto.tif", "georeference.json"):
        (out / name).write_text("an earlier run's")
    (out / ".tiepoint-georeference.json").write_text(json.dumps(["accuracy.json", "dsm.tif", "georeference.json",
                                                                "model", "orthophoto.tif"]))
    (out / ".tiepoint-model-k1ll3d").mkdir()
    (out / ".tiepoint-model-k1ll3d" / "cameras.bin").write_bytes(b"\x01")
    (out / ".tiepoint-k1ll3d.part").write_text('{"rmse')  # a record cut by a kill (found by killing it at 3.8 s)
    (out / "notes.txt").write_text("the user's")
    assert main(["georeference", str(model_dir), str(gcp), "--check", "gcp05", "--out", str(out)]) == 0
    capsys.readouterr()
    assert sorted(p.name for p in out.iterdir() if p.name != ".tiepoint.lock") == [
        ".tiepoint-georeference.json", "accuracy.json", "model", "notes.txt"]
    assert json.loads((out / "accuracy.json").read_text()) == first
    assert pycolmap.Reconstruction(out / "model").num_reg_images() == 3
    assert json.loads((out / ".tiepoint-georeference.json").read_text()) == ["accuracy.json", "model"]


def test_cli_georeference_keeps_what_it_did_not_write(tmp_path, model_dir, capsys):
    """An output folder of someone else's (OpenDroneMap's, say) loses
    nothing: its rasters stay, and a ``model/`` of its own is refused."""
    from tiepoint.cli import main

    gcp = _write(tmp_path, _gcp_lines({n: _ALL_THREE for n in _POINTS}))
    theirs = tmp_path / "odm"
    (theirs / "model").mkdir(parents=True)
    (theirs / "model" / "mine.txt").write_text("theirs")
    (theirs / "dsm.tif").write_text("theirs")
    assert main(["georeference", str(model_dir), str(gcp), "--out", str(theirs)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "its model/ was not written by tiepoint georeference" in err[0], err
    assert (theirs / "model" / "mine.txt").read_text() == "theirs"
    (theirs / "model" / "mine.txt").unlink()
    (theirs / "model").rmdir()
    assert main(["georeference", str(model_dir), str(gcp), "--out", str(theirs)]) == 0
    assert (theirs / "dsm.tif").read_text() == "theirs" and (theirs / "accuracy.json").is_file()


def test_cli_georeference_second_run_into_a_busy_folder_is_refused(tmp_path, model_dir):
    import subprocess
    import sys

    from tiepoint.runtime import FolderLock

    gcp = _write(tmp_path, _gcp_lines({n: _ALL_THREE for n in _POINTS}))
    out = tmp_path / "geo"
    out.mkdir()
    with FolderLock(out):  # a run in progress (this process)
        r = subprocess.run([sys.executable, "-m", "tiepoint", "georeference", str(model_dir), str(gcp),
                            "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.startswith("tiepoint: ") and "in use by process" in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1 and not (out / "model").exists()


@pytest.mark.parametrize("out", ["/proc/version", "FILE", "FILE/sub", "MISSING_MODEL"])
def test_cli_georeference_refuses_bad_paths_in_one_line(tmp_path, model_dir, capsys, out):
    from tiepoint.cli import main

    if out == "/proc/version" and not Path(out).is_file():
        pytest.skip("no /proc/version here")
    gcp = _write(tmp_path, _gcp_lines({n: _ALL_THREE for n in _POINTS}))
    (tmp_path / "FILE").write_text("a file")
    model = tmp_path / "nothing" if out == "MISSING_MODEL" else model_dir
    out = tmp_path / "geo" if out == "MISSING_MODEL" else Path(out.replace("FILE", str(tmp_path / "FILE")))
    assert main(["georeference", str(model), str(gcp), "--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("tiepoint: ")
    assert ("not a COLMAP model" if model != model_dir else "is not a folder") in err[0]


def test_few_noisy_control_points_are_not_rejected_by_a_sample_s_own_residuals():
    """Regression: with five control points, the median residual of a three-point sample's fit is the
    residual of a point of the sample itself, so the threshold came out far below the noise and a
    consistent point was rejected (copr's corner split lost gcp03, and its check RMSE XY was 1.90 m
    instead of 1.46 m).  Rousseeuw and Leroy's finite-sample factor 1 + 5 / (n - 3) corrects the scale."""
    from tiepoint.geo.georeference import robust_similarity

    rng = np.random.default_rng(11)
    dst = np.c_[rng.uniform(0, 40, (5, 2)), np.zeros(5)]
    src = dst / 3.0
    noisy = dst + np.c_[rng.normal(0, 1.0, (5, 2)), np.zeros(5)]  # hand-held GPS: a metre each
    _, inliers, thr = robust_similarity(src, noisy, None, floor=0.05)
    assert inliers.all(), (inliers, thr)
    bad = noisy.copy()
    bad[1] += [25.0, 0.0, 0.0]  # and a wrong coordinate is still found, among six
    _, inliers, _ = robust_similarity(np.r_[src, [[5.0, 5.0, 0.0]]], np.r_[bad, [[15.0, 15.0, 0.0]]], None, 0.05)
    assert inliers.tolist() == [True, False, True, True, True, True]
