"""The three ways a model is georeferenced: to EXIF GPS (``gps``), to
control points by one similarity (``gcp-similarity``) and with the control
inside the bundle adjustment (``gcp-bundle``); on models built by hand with
known cameras and points, and on the real brighton survey's EXIF."""

import math
from fractions import Fraction

import numpy as np
import pycolmap
import pytest
from PIL import Image

from tiepoint.geo import gps
from tiepoint.geo.gcp import parse_gcp
from tiepoint.geo.georeference import GeoError, control_disagrees, georeference

# ----------------------------------------------------------- a block flown by hand (the truth)

F, W, H = 800.0, 1000, 750
ORIGIN = np.array([500000.0, 5000000.0, 0.0])  # UTM 15N, far from zero as real coordinates are
_NADIR = np.diag([1.0, -1.0, -1.0])  # world (east, north, up) to camera (right, down, forward)


def _terrain(x, y):
    return 3.0 * np.sin(x / 20.0) * np.cos(y / 25.0)


def _block(seed=0):
    """Truth: a 5 x 4 nadir block at 60 m over 150 x 110 m of terrain, 300 tie points and 8 targets,
    in a frame relative to ``ORIGIN``."""
    rng = np.random.default_rng(seed)
    centres = [np.array([10.0 + 32.0 * c, 10.0 + 30.0 * r, 60.0]) + rng.normal(0, 0.3, 3)
               for r in range(4) for c in range(5)]
    rots = []
    for _ in centres:
        a, b, c = rng.normal(0, math.radians(1.5), 3)
        rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
        ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
        rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
        rots.append(rx @ ry @ rz @ _NADIR)
    xy = np.c_[rng.uniform(-5, 145, 300), rng.uniform(-5, 105, 300)]
    ties = np.c_[xy, _terrain(xy[:, 0], xy[:, 1])]
    txy = np.array([[12, 12], [70, 8], [130, 14], [10, 55], [75, 50], [135, 58], [15, 95], [128, 96]], float)
    targets = {f"gcp{i + 1:02d}": np.array([x, y, _terrain(x, y)]) for i, (x, y) in enumerate(txy)}
    return centres, rots, ties, targets


def _project(r, c, p):
    pc = r @ (p - c)
    return np.array([F * pc[0] / pc[2] + W / 2, F * pc[1] / pc[2] + H / 2]) if pc[2] > 0 else None


def _seen(r, c, p, margin=5):
    uv = _project(r, c, p)
    return uv if uv is not None and margin <= uv[0] < W - margin and margin <= uv[1] < H - margin else None


def _dome(p, depth):
    """A smooth bend: down by ``depth`` at 75 m from the block's centre, as a self-calibrated camera leaves it."""
    r2 = (p[0] - 70.0) ** 2 + (p[1] - 55.0) ** 2
    return p - np.array([0.0, 0.0, depth * r2 / 75.0 ** 2])


def _model(depth=0.6, scale=0.05, theta=0.7, seed=0):
    """The SfM model: the truth bent by ``_dome`` and then moved by a similarity (``scale``, a turn of
    ``theta`` about the vertical, a shift), with the exact pixels of every tie point."""
    centres, rots, ties, _ = _block(seed)
    rz = np.array([[math.cos(theta), -math.sin(theta), 0], [math.sin(theta), math.cos(theta), 0], [0, 0, 1]])
    shift = np.array([3.0, -2.0, 1.0])

    def move(p):
        return scale * rz @ _dome(p, depth) + shift

    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_RADIAL", width=W, height=H,
                                                    params=[F, W / 2, H / 2, 0.0], camera_id=1))
    obs = {k: [] for k in range(len(ties))}
    for i, (c, r) in enumerate(zip(centres, rots), 1):
        pts = []
        for k, p in enumerate(ties):
            uv = _seen(r, c, p)
            if uv is not None:
                obs[k].append((i, len(pts)))
                pts.append(pycolmap.Point2D(uv))
        r_model = r @ rz.T
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(r_model), -r_model @ move(c))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"IMG_{i:04d}.jpg", camera_id=1, image_id=i,
                                                        points2D=pts), pose)
    for k, p in enumerate(ties):
        if len(obs[k]) >= 2:
            track = pycolmap.Track()
            for i, idx in obs[k]:
                track.add_element(i, idx)
            rec.add_point3D(move(p), track)
    return rec


def _gcp_file(tmp_path, moved=None, seed=0):
    """gcp_list.txt with the targets' exact pixels; ``moved``: target name -> an error in its coordinates."""
    centres, rots, _, targets = _block(seed)
    lines = ["EPSG:32615"]
    for name, t in targets.items():
        surveyed = t + ORIGIN + (moved or {}).get(name, 0.0)
        for i, (c, r) in enumerate(zip(centres, rots), 1):
            uv = _seen(r, c, t, margin=20)
            if uv is not None:
                lines.append(f"{surveyed[0]:.4f}\t{surveyed[1]:.4f}\t{surveyed[2]:.4f}\t{uv[0]:.4f}\t{uv[1]:.4f}\t"
                             f"IMG_{i:04d}.jpg\t{name}")
    p = tmp_path / "gcp_list.txt"
    p.write_text("\n".join(lines) + "\n")
    return parse_gcp(p)


CONTROL = ["gcp02", "gcp04", "gcp05", "gcp06", "gcp07"]
CHECK = ["gcp01", "gcp03", "gcp08"]  # three corners: where a dome shows most


def test_control_in_the_bundle_removes_the_bend_that_a_similarity_leaves(tmp_path):
    g = _gcp_file(tmp_path)
    rec = _model()
    sim, _ = georeference(rec, g, CONTROL, CHECK, mode="similarity")
    bundle, geo = georeference(rec, g, CONTROL, CHECK, mode="bundle")
    assert sim["method"] == "gcp-similarity" and bundle["method"] == "gcp-bundle"
    # a 0.6 m dome: one similarity cannot follow it
    assert sim["rmse_z"] > 0.1
    # the truth comes back to millimetres (the pixels are exact; GSD is 7.5 cm)
    assert bundle["rmse_xy"] < 0.005 and bundle["rmse_z"] < 0.005
    assert bundle["control_rmse_xy"] < 0.005 and bundle["control_rmse_z"] < 0.005
    assert bundle["bundle"]["targets"] == CONTROL  # the check points never enter
    assert bundle["scale"] == pytest.approx(20.0, rel=0.01)  # the model was 1:20
    # the model written is in the control frame: camera 1 is back at its true centre
    c1 = np.asarray(geo.find_image_with_name("IMG_0001.jpg").projection_center())
    assert np.abs(c1 - (_block()[0][0] + ORIGIN)).max() < 0.01
    assert rec.num_points3D() == geo.num_points3D()  # the targets are not left in the model
    assert geo.find_image_with_name("IMG_0001.jpg").num_points2D() == rec.find_image_with_name("IMG_0001.jpg").num_points2D()
    # without a bend both modes agree on the truth
    flat = _model(depth=0.0)
    assert georeference(flat, g, CONTROL, CHECK, mode="similarity")[0]["rmse_z"] < 0.005
    assert georeference(flat, g, CONTROL, CHECK, mode="bundle")[0]["rmse_z"] < 0.005


def test_a_wrong_control_coordinate_stays_out_of_the_bundle(tmp_path):
    g = _gcp_file(tmp_path, moved={"gcp05": np.array([6.0, -4.0, 0.0])})  # a typo of metres
    acc, _ = georeference(_model(), g, CONTROL, CHECK, mode="bundle")
    assert acc["rejected_control"] == ["gcp05"] and "gcp05" not in acc["bundle"]["targets"]
    assert acc["rmse_xy"] < 0.01 and acc["rmse_z"] < 0.01


def test_the_prior_sets_how_far_the_control_may_move(tmp_path):
    """Control coordinates 5 cm off in Z: a 1 mm prior holds the targets there, a 10 m prior lets the
    images' rays decide (the targets come back to where the pixels put them)."""
    g = _gcp_file(tmp_path, moved={n: np.array([0.0, 0.0, 0.05 * (-1) ** k]) for k, n in enumerate(CONTROL)})
    rec = _model(depth=0.0)
    tight, _ = georeference(rec, g, CONTROL, CHECK, std_xy=0.001, std_z=0.001)
    loose, _ = georeference(rec, g, CONTROL, CHECK, std_xy=10.0, std_z=10.0)
    assert tight["control_rmse_z"] < loose["control_rmse_z"]
    assert loose["control_rmse_z"] == pytest.approx(0.05, abs=0.01)
    with pytest.raises(ValueError, match="gcp mode"):
        georeference(rec, g, CONTROL, CHECK, mode="affine")


def test_control_with_every_z_the_same_is_not_held_to_that_height(tmp_path):
    """copr's gcp_list.txt gives every target Z = 0 over real relief: the adjustment must leave Z to the
    images (a 10 cm prior on a wrong height bends the block), and still hold XY to the control."""
    g = _gcp_file(tmp_path)
    for t in g.targets.values():
        t.xyz[2] = 0.0
    assert g.flat_z
    rec = _model(depth=0.0)
    acc, _ = georeference(rec, g, CONTROL, CHECK, mode="bundle")
    assert acc["bundle"]["std_z"] is None  # Z free: said so in the record
    assert acc["rmse_xy"] < 0.02  # XY as the control says, to centimetres (GSD 7.5 cm)
    held, _ = georeference(rec, g, CONTROL, CHECK, mode="bundle", std_z=0.1, flat_z_free=False)
    assert held["rmse_xy"] > 2 * acc["rmse_xy"]  # what holding Z at 0 did: the block bent


def _dir(p):
    p.mkdir(parents=True, exist_ok=True)
    return p


def test_repeats_are_warned_of_by_their_mean_as_the_table_shows_it():
    from tiepoint.experiment.compare import aggregate as _aggregate

    def repeat(ctrl_xy, error=False):
        acc = ({"error": "no model"} if error else
               {"rmse_xy": 0.1, "rmse_z": 0.2, "control_rmse_xy": ctrl_xy, "control_rmse_z": 0.01,
                "bundle": {"std_xy": 0.01, "std_z": 0.1},
                "warning": control_disagrees(ctrl_xy, 0.01, 0.01, 0.1)})
        return {"models": 1, "registered": 9, "points3D": 100, "observations": 300, "track_length": 3.0,
                "reprojection_error": 0.5, "accuracy": {k: v for k, v in acc.items() if v is not None}}

    for order in ((0.05, 0.5), (0.5, 0.05)):
        acc = _aggregate([repeat(x) for x in order])["accuracy"]
        assert acc["control_rmse_xy"] == pytest.approx(0.275)
        assert "0.275 in XY, 28 times --gcp-std-xy 0.01" in acc["warning"]  # whichever repeat came first
    calm = _aggregate([repeat(0.05), repeat(0.07)])["accuracy"]
    assert "warning" not in calm and calm["control_rmse_xy"] == pytest.approx(0.06)
    assert "error" not in _aggregate([repeat(0, error=True), repeat(0.05)])["accuracy"]  # the one that worked


def test_control_worse_than_its_prior_is_warned_of():
    """copr's case: hand-held-GPS targets (metres) under the default 1 cm prior. The adjusted block
    cannot follow their errors, the residuals stay metres, and the user is told what to do."""
    w = control_disagrees(0.2, 0.05, 0.01, 0.1)
    assert w.startswith("after the adjustment the control points lie 0.2 in XY, 20 times --gcp-std-xy 0.01 (RMS")
    assert "--gcp-mode similarity" in w and " in Z" not in w  # 0.05 is half of Z's 0.1
    assert control_disagrees(0.09, 0.99, 0.01, 0.1) is None  # 9 and 9.9 standard deviations: within
    assert "12 times --gcp-std-z 0.1" in control_disagrees(0.0, 1.2, 0.01, 0.1)
    assert control_disagrees(0.0, 50.0, 0.01, None) is None  # Z free: no prior to disagree with
    assert control_disagrees(float("nan"), float("nan"), 0.01, 0.1) is None


def test_metre_good_control_under_a_centimetre_prior_gets_the_warning_and_a_fitting_prior_does_not(tmp_path, capsys):
    rng = np.random.default_rng(3)
    errors = {n: np.r_[rng.normal(0, 1.0, 2), 0.0] for n in CONTROL}  # XY good to a metre, as copr's
    g = _gcp_file(tmp_path, moved=errors)
    rec = _model(depth=0.0)
    tight, _ = georeference(rec, g, CONTROL, CHECK, max_error=10.0, std_xy=0.01, std_z=0.1)
    assert tight["control_rmse_xy"] > 0.1  # the images do not follow the control's errors
    assert "times --gcp-std-xy 0.01" in tight["warning"]
    # the command line says it on stderr, with --json too (stdout is the record)
    from tiepoint.cli import main

    rec.write(_dir(tmp_path / "model"))
    for extra in ([], ["--json"]):
        capsys.readouterr()
        assert main(["georeference", str(tmp_path / "model"), str(tmp_path / "gcp_list.txt"), "--check",
                     ",".join(CHECK), "--geo-max-error", "10", "--gcp-std-xy", "0.01", "--gcp-std-z", "0.1",
                     "--out", str(tmp_path / "geo")] + extra) == 0
        err = capsys.readouterr().err
        assert err == f"tiepoint: warning: {tight['warning']}\n"
    fitting, _ = georeference(rec, g, CONTROL, CHECK, max_error=10.0, std_xy=1.0, std_z=1.0)
    assert "warning" not in fitting
    assert tight["rmse_xy"] > 2 * fitting["rmse_xy"]  # what the warning is about: 1.6 m against 0.7 m here
    assert "warning" not in georeference(rec, g, CONTROL, CHECK, max_error=10.0, mode="similarity")[0]
    exact, _ = georeference(rec, _gcp_file(tmp_path), CONTROL, CHECK)
    assert "warning" not in exact
    # issue 27, item 8: by default the control's accuracy is estimated from the data (its a posteriori standard
    # deviation, iterated until it settles): about the metre it is good to, and check points as good as that prior's
    estimated, _ = georeference(rec, g, CONTROL, CHECK, max_error=10.0)
    std = estimated["control_std"]
    assert std["estimated"] and std["settled"] and 0.4 < std["xy"] < 2.5 and "warning" not in estimated
    assert estimated["rmse_xy"] < 1.2 * fitting["rmse_xy"] and estimated["bundle"]["std_xy"] == std["xy"]
    assert georeference(rec, g, CONTROL, CHECK, max_error=10.0, std_xy=0.5, std_z=0.5)[0]["control_std"] == {
        "xy": 0.5, "z": 0.5, "estimated": False, "adjustments": 1, "settled": True, "history": [[0.5, 0.5]]}


# ------------------------------------------------------------------------------ GPS


def _rational(x, digits=10000):
    return Fraction(round(x * digits), digits)


def _tag(path, lat, lon, alt, source=None):
    """A JPEG with a GPS IFD written as a camera does (degrees, minutes, seconds): a blank one, or a copy of
    ``source`` with its EXIF and quantisation kept."""
    from PIL import TiffImagePlugin

    def dms(v):
        v = abs(v)
        d = int(v)
        m = int((v - d) * 60)
        s = (v - d - m / 60) * 3600
        return tuple(TiffImagePlugin.IFDRational(q.numerator, q.denominator) for q in (Fraction(d), Fraction(m),
                                                                                        _rational(s)))

    img = Image.open(source) if source else Image.new("RGB", (32, 24), (90, 120, 60))
    exif = img.getexif()
    a = _rational(abs(alt), 1000)
    exif[gps.GPS_IFD] = {1: "N" if lat >= 0 else "S", 2: dms(lat), 3: "E" if lon >= 0 else "W", 4: dms(lon),
                         5: b"\x00" if alt >= 0 else b"\x01", 6: TiffImagePlugin.IFDRational(a.numerator, a.denominator)}
    img.save(path, exif=exif, **({"quality": "keep"} if source else {}))


def test_read_gps_refs_and_altitude_below_sea_level(tmp_path):
    _tag(tmp_path / "a.jpg", -33.865143, 151.209900, -12.5)
    _tag(tmp_path / "b.jpg", 46.842607, -91.994560, 198.309)
    Image.new("RGB", (8, 8)).save(tmp_path / "none.jpg")
    a, b = gps.read_gps(tmp_path / "a.jpg"), gps.read_gps(tmp_path / "b.jpg")
    assert a.lat == pytest.approx(-33.865143, abs=1e-7) and a.lon == pytest.approx(151.2099, abs=1e-7)
    assert a.alt == pytest.approx(-12.5)
    assert b.lat == pytest.approx(46.842607, abs=1e-7) and b.lon == pytest.approx(-91.99456, abs=1e-7)
    assert b.alt == pytest.approx(198.309)
    assert gps.read_gps(tmp_path / "none.jpg") is None
    (tmp_path / "broken.jpg").write_bytes(b"not a jpeg")
    fixes, warnings = gps.image_fixes(tmp_path, ["a.jpg", "none.jpg", "broken.jpg"])
    assert sorted(fixes) == ["a.jpg"] and len(warnings) == 1 and warnings[0].startswith(f"{tmp_path / 'broken.jpg'}: ")


@pytest.mark.parametrize("lat,lon,epsg", [
    (46.8426, -91.9946, 32615),  # brighton, Duluth MN: 15N
    (34.4140, -119.8789, 32611),  # copr, Goleta CA: 11N
    (-33.8651, 151.2099, 32756),  # Sydney: 56S
    (-0.0001, 6.0001, 32732),  # on the equator at a zone border: south, and the zone whose centre is nearer
])
def test_the_utm_zone_of_a_position(lat, lon, epsg):
    assert gps.utm_crs(lat, lon).to_epsg() == epsg


def test_read_gps_agrees_with_colmap_on_brighton(shared):
    images = shared("brighton", "images")
    names = sorted(p.name for p in images.iterdir() if p.suffix.lower() == ".jpg")
    fixes, warnings = gps.image_fixes(images, names)
    assert sorted(fixes) == names and not warnings
    for n in names:
        b = pycolmap.Bitmap.read(str(images / n), False)
        f = fixes[n]
        assert f.lat == pytest.approx(b.exif_latitude(), abs=1e-7)  # 1 cm
        assert f.lon == pytest.approx(b.exif_longitude(), abs=1e-7)
        assert f.alt == pytest.approx(b.exif_altitude(), abs=1e-3)  # COLMAP keeps it as a float
    positions, crs = gps.projected(fixes)
    assert gps.crs_name(crs) == "EPSG:32615"  # the images' UTM zone
    e = np.array([p[0] for p in positions.values()])
    assert 560000 < e.min() < e.max() < 580000  # Duluth's eastings in zone 15


def _gps_of(centres, crs="EPSG:32615"):
    """The fixes a receiver on each camera would write: the true centre, in latitude and longitude."""
    import pyproj

    back = pyproj.Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    out = {}
    for i, c in enumerate(centres, 1):
        lon, lat = back.transform(c[0], c[1])
        out[f"IMG_{i:04d}.jpg"] = gps.GpsFix(lat, lon, c[2])
    return out


def test_a_model_aligned_to_gps_with_noise_and_one_wrong_fix():
    centres, *_ = _block()
    rng = np.random.default_rng(5)
    noisy = [c + ORIGIN + rng.normal(0, 2.0, 3) for c in centres]  # 2 m GPS noise per axis
    noisy[7] = noisy[7] + np.array([40.0, -25.0, 0.0])  # a fix from before the receiver settled
    fixes = _gps_of(noisy)
    rec = _model(depth=0.0)
    g, geo, wkt = gps.georeference(rec, fixes)
    assert g["method"] == "gps" and g["crs"] == "EPSG:32615" and "UTM zone 15N" in wkt
    assert g["gps_images"] == 20 and g["gps_inliers"] == 19
    assert [r["name"] for r in g["gps_residuals"] if not r["inlier"]] == ["IMG_0008.jpg"]
    # 2 m per axis: about 3.5 m in 3D, averaged down by 19 cameras for the fit
    assert 2.0 < g["gps_rmse"] < 5.0
    truth = np.array([c + ORIGIN for c in centres])
    got = np.array([geo.find_image_with_name(f"IMG_{i:04d}.jpg").projection_center() for i in range(1, 21)])
    assert np.sqrt(((got - truth) ** 2).sum(1).mean()) < 1.5  # the block lands within metres of the truth
    assert g["scale"] == pytest.approx(20.0, rel=0.02)
    with pytest.raises(GeoError, match="only 2 registered image"):
        gps.georeference(rec, dict(list(fixes.items())[:2]))


@pytest.mark.slow
def test_a_gps_tagged_survey_without_control_gives_dsm_and_orthophoto_in_its_utm_zone(survey, tmp_path):
    """The rendered survey placed in UTM 15N, each image tagged with its camera's position plus 2 m of GPS
    noise per axis: the experiment georeferences it without control, and the DSM lands on the true terrain
    within the GPS error."""
    import pyproj
    import rasterio

    from tiepoint.experiment.compare import Experiment
    from tiepoint.experiment.options import ExperimentOptions
    from tiepoint.survey.render import surface_distance

    images = tmp_path / "images"
    images.mkdir()
    back = pyproj.Transformer.from_crs("EPSG:32615", "EPSG:4326", always_xy=True)
    rng = np.random.default_rng(2)
    for name, c in sorted(survey.centres.items()):
        e, n, alt = c + ORIGIN + rng.normal(0, 2.0, 3)
        lon, lat = back.transform(e, n)
        _tag(images / name, lat, lon, alt, source=survey.bright / name)
    pycolmap.logging.minloglevel = 2
    doc = Experiment(images, tmp_path / "ws", ExperimentOptions(methods=[], thresholds=[], jobs=1)).run()
    (v,) = doc["variants"]
    g = v["georeference"]
    assert g["method"] == "gps" and g["crs"] == "EPSG:32615" and "accuracy" not in v
    assert g["gps_images"] == len(survey.centres) and 1.0 < g["gps_rmse"] < 6.0
    with rasterio.open(g["dsm"]) as d:
        assert d.crs.to_epsg() == 32615
        dsm = d.read(1)
        rows, cols = np.nonzero(dsm != d.nodata)
        xs, ys = rasterio.transform.xy(d.transform, rows, cols)
    with rasterio.open(g["orthophoto"]) as o:
        assert o.crs.to_epsg() == 32615 and o.count == 4 and (o.read(4) > 0).mean() > 0.5
    ground = np.c_[np.array(xs) - ORIGIN[0], np.array(ys) - ORIGIN[1], dsm[rows, cols]]
    err = surface_distance(ground, survey.root / "terrain.npz")
    assert np.median(err) < 3.0  # metres: the GPS's error, on 8 m of relief


def test_cli_georeference_to_gps_writes_rasters_in_the_utm_zone(tmp_path, capsys):
    import json

    import rasterio

    from tiepoint.cli import main

    centres, *_ = _block()
    rec = _model(depth=0.0)
    model = tmp_path / "model"
    model.mkdir()
    rec.write(model)
    images = tmp_path / "images"
    images.mkdir()
    Image.new("RGB", (W, H), (120, 110, 90)).save(tmp_path / "blank.jpg")
    for name, f in _gps_of([c + ORIGIN for c in centres]).items():
        _tag(images / name, f.lat, f.lon, f.alt, source=tmp_path / "blank.jpg")
    out = tmp_path / "geo"
    assert main(["georeference", str(model), "--images", str(images), "--out", str(out), "--json"]) == 0
    g = json.loads(capsys.readouterr().out)
    assert g["method"] == "gps" and g["crs"] == "EPSG:32615" and g["gps_rmse"] < 0.01  # exact fixes
    for name in ("dsm.tif", "orthophoto.tif"):
        with rasterio.open(out / name) as r:
            assert r.crs.to_epsg() == 32615
    assert (out / "georeference.json").is_file() and pycolmap.Reconstruction(out / "model").num_reg_images() == 20
    assert main(["georeference", str(model), "--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == ["tiepoint: without a GCP_LIST, --images is needed: the model is georeferenced to their EXIF GPS"]
