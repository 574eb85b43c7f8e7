"""Dense clouds and meshes: the stereo kernels on scenes with a known answer,
COLMAP's array format, and the whole stage on the synthetic survey (true
terrain) through pycolmap's undistortion, fusion and Poisson meshing."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from tiepoint import stereo
from tiepoint.survey.render import surface_coverage, surface_distance
from tiepoint.io.colmap_arrays import load_points, ply_counts, read_colmap_array, write_colmap_array
from tiepoint.sfm.dense import DenseOptions, dense_reconstruct, select_sources

pycolmap.logging.minloglevel = 2


# ------------------------------------------------------------------ files


def test_colmap_array_format_matches_pycolmap(tmp_path):
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    write_colmap_array(tmp_path / "d.bin", a)
    assert (tmp_path / "d.bin").read_bytes()[:6] == b"3&2&1&"
    d = pycolmap.DepthMap()
    d.read(str(tmp_path / "d.bin"))
    assert np.array_equal(d.to_array(), a)
    # and pycolmap's own writer reads back with ours
    pycolmap.DepthMap.from_array(a * 2, 0.0, 10.0).write(str(tmp_path / "p.bin"))
    assert np.array_equal(read_colmap_array(tmp_path / "p.bin"), a * 2)
    n = np.random.default_rng(0).normal(size=(4, 5, 3)).astype(np.float32)
    write_colmap_array(tmp_path / "n.bin", n)
    raw = np.frombuffer((tmp_path / "n.bin").read_bytes()[6:], "<f4")
    assert np.array_equal(raw[:20], n[..., 0].ravel())  # channel planes, each row by row
    assert np.array_equal(read_colmap_array(tmp_path / "n.bin"), n)


def test_colmap_array_bad_files(tmp_path):
    (tmp_path / "x.bin").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="not a COLMAP array"):
        read_colmap_array(tmp_path / "x.bin")
    (tmp_path / "y.bin").write_bytes(b"3&2&1&" + b"\0" * 8)
    with pytest.raises(ValueError, match="8 bytes of data, expected 24"):
        read_colmap_array(tmp_path / "y.bin")


# ------------------------------------------------------------------ kernels


def _camera(f=300.0, w=160, h=120):
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def _texture(rng, w, h):
    t = rng.random((h // 2, w // 2)).astype(np.float32)
    return cv2.GaussianBlur(cv2.resize(t, (w, h), interpolation=cv2.INTER_CUBIC), (0, 0), 0.8)


def test_plane_homography_maps_plane_points():
    K = _camera()
    ref = stereo.View(np.zeros((120, 160), np.float32), K, np.eye(3), np.zeros(3))
    rot = cv2.Rodrigues(np.array([0.02, -0.05, 0.01]))[0]
    src = stereo.View(np.zeros((120, 160), np.float32), K, rot, np.array([-0.4, 0.1, 0.05]))
    X = np.array([0.3, -0.2, 5.0])  # on the plane z = 5 of the reference camera
    x_ref = K @ X
    x_src = K @ (rot @ X + src.t)
    got = stereo.plane_homography(ref, src, 5.0) @ x_ref
    assert np.allclose(got[:2] / got[2], x_src[:2] / x_src[2], atol=1e-9)


def _plane_scene(depth, shift_px, rng):
    """A textured fronto-parallel plane at ``depth`` seen by a reference
    camera and two sources moved sideways (so the plane shifts by
    ``shift_px`` and ``-shift_px`` pixels)."""
    K = _camera()
    w, h = 160, 120
    base = shift_px * depth / K[0, 0]
    tex = _texture(rng, w + 40, h)
    ref_img = tex[:, 20:20 + w]
    views = [stereo.View(np.ascontiguousarray(ref_img), K, np.eye(3), np.zeros(3))]
    for s in (1, -1):
        # camera at +b sees the plane shifted by -f b / z; the texture moves left
        m = np.float32([[1, 0, s * shift_px + 20], [0, 1, 0]])
        img = cv2.warpAffine(tex, m, (w, h), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)
        views.append(stereo.View(img, K, np.eye(3), np.array([-s * base, 0.0, 0.0])))
    return views


def test_depth_map_recovers_a_plane(rng):
    depth = 8.0
    ref, *srcs = _plane_scene(depth, 6.3, rng)
    d, ncc = stereo.depth_map(ref, srcs, 4.0, 16.0)
    inner = d[15:-15, 15:-15]
    assert (inner > 0).mean() > 0.95
    # sub-pixel: a 0.05 px disparity error is 0.8 % of depth at 6.3 px
    assert np.median(np.abs(inner[inner > 0] - depth)) / depth < 0.004
    assert np.median(ncc[15:-15, 15:-15]) > 0.95


def test_depth_map_rejects_untextured_pixels(rng):
    ref, *srcs = _plane_scene(8.0, 6.3, rng)
    flat = ref.image.copy()
    flat[:, :60] = 0.5
    ref = stereo.View(flat, ref.K, ref.R, ref.t)
    d, _ = stereo.depth_map(ref, srcs, 4.0, 16.0)
    assert (d[:, :50] == 0).all()
    assert (d[10:-10, 80:-10] > 0).mean() > 0.9


def test_plane_warp_does_not_depend_on_opencv_threads(rng):
    """Regression: cv2.warpPerspective splits rows between threads and the
    result moved by 3e-8 with the thread count (one homography in 20 here),
    which changed dense clouds after another stage had set
    cv2.setNumThreads(1)."""
    image = rng.random((180, 240), dtype=np.float32)
    threads = cv2.getNumThreads()
    try:
        for _ in range(20):
            hm = np.eye(3) + rng.normal(0, [[0.02, 0.02, 2], [0.02, 0.02, 2], [2e-5, 2e-5, 0]])
            cv2.setNumThreads(1)
            one = stereo._warp(image, hm, (240, 180), cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
            cv2.setNumThreads(2)
            two = stereo._warp(image, hm, (240, 180), cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
            assert np.array_equal(one, two)
            assert cv2.getNumThreads() == 2  # the caller's setting is restored
    finally:
        cv2.setNumThreads(threads)


def test_normal_map_of_a_slanted_plane():
    K = _camera()
    h, w = 120, 160
    n_true = np.array([0.3, -0.2, -1.0])
    n_true /= np.linalg.norm(n_true)
    # plane n . X = -4 (in front, facing the camera): z = -4 / (n . ray)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    z = (-4.0 / (rays @ n_true)).astype(np.float32)
    n = stereo.normal_map(z, K)
    inner = n[5:-5, 5:-5].reshape(-1, 3)
    ang = np.degrees(np.arccos(np.clip(inner @ n_true, -1, 1)))
    assert ang.max() < 0.05
    assert (n[:2] == 0).all()  # no neighbours at the border: no normal


def test_consistency_filter_keeps_agreeing_depths(rng):
    depth = 8.0
    ref, *srcs = _plane_scene(depth, 6.3, rng)
    d = np.full(ref.image.shape, depth, np.float32)
    bad = d.copy()
    bad[40:60, 40:60] = 6.0  # a blunder in one map
    others = [(np.full(s.image.shape, depth, np.float32), s) for s in srcs]
    out = stereo.consistent(bad, ref, others)
    assert (out[40:60, 40:60] == 0).all()
    assert (out[:, 80:] == depth).all()
    strict = stereo.consistent(d, ref, others, stereo.StereoOptions(filter_min_num_consistent=3))
    assert (strict == 0).all()  # only two other maps: none can reach three
    assert (stereo.consistent(d, ref, []) == 0).all()


def test_options_are_checked():
    with pytest.raises(ValueError):
        stereo.StereoOptions(refine_steps=2)
    with pytest.raises(ValueError):
        DenseOptions(backend="opencl")
    with pytest.raises(ValueError):
        DenseOptions(poisson_depth=0)
    if not pycolmap.has_cuda:
        from tiepoint.sfm.dense import DenseError

        with pytest.raises(DenseError, match="without CUDA"):
            DenseOptions(backend="cuda").uses_cuda()


# ------------------------------------------------------------ the stage


@pytest.fixture(scope="module")
def truth_model(experiment, survey, tmp_path_factory):
    """The survey's true cameras with points triangulated from the bright
    renders' matches: the dense stage measured on its own, free of the
    sparse model's own errors."""
    ws, _, _ = experiment
    out = tmp_path_factory.mktemp("truth-tri")
    rec = pycolmap.triangulate_points(pycolmap.Reconstruction(survey.truth), ws / "variants/reference/database.db",
                                      survey.bright, out)
    assert rec.num_points3D() > 1000
    return out


@pytest.mark.slow
def test_dense_survey_accuracy_and_coverage(truth_model, survey, tmp_path):
    res = dense_reconstruct(truth_model, survey.bright, survey.bright, tmp_path / "dense",
                            DenseOptions(jobs=2, mesh=False))
    xyz = load_points(res["paths"]["cloud"])
    assert len(xyz) == res["dense_points"] > 100_000
    same, rgb = load_points(res["paths"]["cloud"], colours=True)
    assert np.array_equal(same, xyz) and rgb.dtype == np.uint8 and rgb.shape == xyz.shape
    assert 40 < rgb.mean() < 230  # the renders' colours, not the zeros of a missing column
    gsd = json.loads((survey.root / "survey.json").read_text())["gsd_m"]
    dist = surface_distance(xyz, survey.root / "terrain.npz")
    assert np.median(dist) < 0.5 * gsd  # the issue asks for below 1 GSD; measured 0.33
    cov = surface_coverage(xyz, survey.root / "terrain.npz", pycolmap.Reconstruction(survey.truth))
    assert cov >= 0.8  # measured 0.82 on 0.2 m cells (1.85 GSD)
    # the COLMAP dense workspace is complete: maps for every image
    for name in (tmp_path / "dense" / "stereo" / "fusion.cfg").read_text().split():
        assert read_colmap_array(tmp_path / "dense" / "stereo" / "depth_maps" / f"{name}.geometric.bin").shape \
            == (479, 639)
    assert (tmp_path / "dense" / "fused.ply.vis").exists()
    assert not [p.name for p in (tmp_path / "dense").rglob("*part*")]  # no half files left behind


@pytest.mark.slow
def test_dense_is_deterministic(truth_model, survey, tmp_path):
    """Same cloud and mesh, byte for byte, with one worker or two."""
    a = dense_reconstruct(truth_model, survey.bright, survey.bright, tmp_path / "a",
                          DenseOptions(max_image_size=240, jobs=2, poisson_depth=8))
    b = dense_reconstruct(truth_model, survey.bright, survey.bright, tmp_path / "b",
                          DenseOptions(max_image_size=240, poisson_depth=8))
    assert (tmp_path / "a/fused.ply").read_bytes() == (tmp_path / "b/fused.ply").read_bytes()
    assert (tmp_path / "a/meshed-poisson.ply").read_bytes() == (tmp_path / "b/meshed-poisson.ply").read_bytes()
    assert a["dense_points"] == b["dense_points"] > 10_000
    assert a["mesh_vertices"] > 0 and a["mesh_faces"] > a["mesh_vertices"]
    assert ply_counts(a["paths"]["mesh"]) == {"vertex": a["mesh_vertices"], "face": a["mesh_faces"]}


@pytest.mark.slow
def test_sources_are_symmetric_and_overlapping(truth_model):
    rec = pycolmap.Reconstruction(truth_model)
    src = select_sources(rec, 4, 3.0, 20)
    assert set(src) == set(rec.reg_image_ids())
    for i, js in src.items():
        assert 4 <= len(js) <= 8 and i not in js
        for j in js:
            assert i in src[j]
    # a corner image of the 4 x 3 grid takes its row and column neighbours
    names = {rec.image(i).name: i for i in src}
    first = {rec.image(j).name for j in src[names["IMG_0001.jpg"]]}
    assert {"IMG_0002.jpg", "IMG_0008.jpg"} <= first


@pytest.mark.slow
def test_compare_dense_and_dense_command(experiment, tmp_path):
    """``tiepoint dense WORKSPACE`` on a finished experiment: every variant
    gains a cloud and a mesh, the DSM comes from the dense cloud, the sparse
    stages are reused, and a second run resumes."""
    from tiepoint.cli import main

    ws, before, _ = experiment
    copy = tmp_path / "ws"
    shutil.copytree(ws, copy)
    args = ["dense", str(copy), "--dense-max-image-size", "240", "--no-report", "--poisson-depth", "8"]
    assert main(args) == 0
    doc = json.loads((copy / "results.json").read_text())
    assert doc["options"]["dense"]["max_image_size"] == 240
    by = {v["name"]: v for v in doc["variants"]}
    for v in by.values():
        assert v["dense_points"] > 5_000, v["name"]
        assert v["mesh_faces"] > 0 and v["dense_seconds"] > 0
        assert (copy / "variants" / v["name"] / "dense" / "0" / "fused.ply").exists()
        assert v["paths"]["dense_cloud"].startswith(str(copy))
        assert v["accuracy"]["dsm_from"] == "dense"
        assert v["run_colmap_seconds"] == 0  # sparse stages reused
    # the bright renders give the densest cloud; the dark originals the thinnest
    assert by["reference"]["dense_points"] > by["original"]["dense_points"]
    assert doc["timing"]["dense_seconds"] > 0
    # sparse figures are unchanged
    old = {v["name"]: v for v in before["variants"]}
    assert all(by[n]["points3D"] == old[n]["points3D"] for n in by)
    assert main(args) == 0
    again = {v["name"]: v for v in json.loads((copy / "results.json").read_text())["variants"]}
    assert all(again[n]["dense_run_seconds"] == 0 and again[n]["dense_points"] == by[n]["dense_points"]
               for n in by)
    # the report shows the dense figures and the clouds
    assert main(["report", str(copy)]) == 0
    html = (copy / "report.html").read_text()
    assert "<h2>Dense clouds</h2>" in html and "Dense points" in html
    from tiepoint.report.html import dense_figure

    assert dense_figure(doc)[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_dense_command_on_a_bare_model(truth_model, survey, tmp_path, capsys):
    from tiepoint.cli import main

    assert main(["dense", str(tmp_path / "nothing")]) == 2
    assert "no such folder (an experiment workspace or a COLMAP model)" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["dense", str(tmp_path / "empty")]) == 2
    assert "not an experiment workspace" in capsys.readouterr().err
    assert main(["dense", str(truth_model), "--images", str(survey.bright), "--out", str(tmp_path / "d"),
                 "--dense-max-image-size", "200", "--no-mesh", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["dense_points"] > 1000 and res["mesh_faces"] == 0 and "mesh" not in res["paths"]


@pytest.mark.slow
def test_cuda_patch_match_reads_the_variants_own_images_and_fusion_the_colours(truth_model, survey, tmp_path,
                                                                                monkeypatch):
    """COLMAP's PatchMatch reads its workspace's images/: it must get the
    variant's own (here: the dark) undistorted images, while fusion takes
    its colours from the colour images (here: the bright ones).  CUDA does
    not run here, so ``patch_match_stereo`` is replaced by a stand-in that
    records what it was given and writes the depth maps with Tiepoint's
    own CPU kernels from exactly those images."""
    import tiepoint.sfm.dense as D

    seen = {}

    def fake_patch_match(workspace, options=None):
        ws = Path(workspace)
        seen["images"] = (ws / "images").resolve()
        seen["cfg"] = (ws / "stereo" / "patch-match.cfg").read_text()
        seen["mean"] = float(np.mean([cv2.imread(str(p), cv2.IMREAD_GRAYSCALE).mean()
                                      for p in sorted((ws / "images").iterdir())]))
        rec = pycolmap.Reconstruction(ws / "sparse")
        opts = DenseOptions(max_image_size=240)
        src = D.select_sources(rec, opts.num_sources, opts.min_triangulation_angle, opts.min_shared_points)
        ids = [i for i in sorted(src) if src[i]]
        for i in ids:
            D._photometric_job((ws, ws / "images", i, src[i], opts))
        for i in ids:
            D._geometric_job((ws, i, src[i], opts))

    monkeypatch.setattr(pycolmap, "has_cuda", True)
    monkeypatch.setattr(pycolmap, "patch_match_stereo", fake_patch_match)
    out = tmp_path / "dense"
    res = dense_reconstruct(truth_model, survey.dark, survey.bright, out,
                            DenseOptions(max_image_size=240, backend="cuda", mesh=False))
    assert seen["images"] == (out / "match").resolve()  # the variant's own images, not the colour ones
    assert seen["mean"] < 60  # the dark renders
    assert seen["cfg"].count("\n") == 2 * res["dense_images"]
    assert res["backend"] == "cuda" and "depth_maps" in res["seconds_by_step"]
    assert res["dense_points"] > 1000
    _, rgb = load_points(res["paths"]["cloud"], colours=True)
    assert rgb.mean() > 80  # colours from the bright images
    assert not (out / "patch-match").exists()
    auto = DenseOptions(backend="auto")
    assert auto.uses_cuda()  # with CUDA, auto takes it; without, cpu is the default
    assert DenseOptions().backend == "cpu"
