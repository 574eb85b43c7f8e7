"""The reconstruction experiment on the built-in synthetic survey (known
truth) and, where ../shared/data is present, on a real lom scene.  These run
real COLMAP: about a minute in all on two cores."""

import json

import numpy as np
import pycolmap
import pytest

from tiepoint.experiment.compare import Experiment
from tiepoint.experiment.options import ExperimentError, ExperimentOptions
from tiepoint.sfm.reconstruct import choose_matcher

pytestmark = pytest.mark.slow
pycolmap.logging.minloglevel = 2


def test_survey_truth(survey):
    assert len(list(survey.bright.iterdir())) == 12 and len(list(survey.dark.iterdir())) == 12
    truth = pycolmap.Reconstruction(survey.truth)
    assert truth.num_reg_images() == 12
    lines = (survey.root / "gcp_list.txt").read_text().splitlines()
    assert lines[0].startswith("+proj=") and len(lines) > 10
    # every target observation projects the known target with the true camera
    x, y, z, px, py, name, _ = lines[1].split("\t")
    img = truth.find_image_with_name(name)
    uv = truth.camera(img.camera_id).img_from_cam(img.cam_from_world() * np.array([float(x), float(y), float(z)]))
    assert np.allclose(uv, [float(px), float(py)], atol=1e-3)


def test_results_json_interface(experiment):
    ws, doc, v = experiment
    on_disk = json.loads((ws / "results.json").read_text())
    assert [x["name"] for x in on_disk["variants"]] == ["original", "clahe", "sift-0.002", "reference"]
    for x in on_disk["variants"]:
        for key in ("name", "images", "keypoints", "models", "registered", "points3D", "observations",
                    "track_length", "reprojection_error", "unregistered", "seconds"):
            assert key in x, key
    assert on_disk["control"] == "sift-0.002" and v["sift-0.002"]["kind"] == "control"
    for x in on_disk["variants"]:  # the georeferencing interface
        a = x["accuracy"]
        for key in ("rmse_xy", "rmse_z", "control_rmse_xy", "control_rmse_z", "check", "untriangulated",
                    "dsm", "orthophoto", "dsm_resolution_cm"):
            assert key in a, key
        assert {"name", "e_xy", "e_z"} <= set(a["check"][0])
        assert a["rmse_xy"] < 0.1  # metres, on a survey with a GSD of 0.11 m
    assert on_disk["gcp"]["check"] and on_disk["gcp"]["split"] == "corners"
    assert "Table 4" in (ws / "tables.md").read_text()


def test_bright_renders_reconstruct_fully_and_accurately(experiment):
    _, _, v = experiment
    ref = v["reference"]
    assert ref["registered"] == 12 and ref["models"] == 1
    assert ref["reprojection_error"] < 0.5  # sub-pixel
    # camera centres after a similarity alignment to the true poses (metres; GSD is 0.11 m)
    assert ref["pose"]["position_median"] < 0.10
    assert ref["pose"]["rotation_median_deg"] < 0.2


def test_darkness_costs_points_and_enhancement_recovers_some(experiment):
    _, _, v = experiment
    dark, clahe, bright = v["original"], v["clahe"], v["reference"]
    assert dark["points3D"] < 0.5 * bright["points3D"]
    assert dark["keypoints"] < 0.6 * bright["keypoints"]
    assert clahe["points3D"] > 1.2 * dark["points3D"]
    assert clahe["keypoints"] > 1.5 * dark["keypoints"]
    # cameras recovered from the dark and the enhanced images still match the truth
    for name in ("original", "clahe"):
        assert v[name]["registered"] >= 10
        assert v[name]["pose"]["position_median"] < 0.5


def test_enhanced_geometry_takes_colours_from_originals(experiment, survey):
    _, _, v = experiment
    rec = pycolmap.Reconstruction(v["clahe"]["paths"]["models"][0] + "/0")
    colours = np.array([p.color for p in rec.points3D.values()], float)
    # the dark originals: points coloured from them are dark; the CLAHE images are not
    assert colours.mean() < 60
    assert v["clahe"]["paths"]["ply"] and v["clahe"]["paths"]["ply"][0].endswith(".ply")


def test_same_seed_same_numbers_and_resume(experiment, survey):
    ws, doc, v = experiment
    again = Experiment(survey.dark, ws, ExperimentOptions(methods=["clahe"], thresholds=[0.002],
                                                          reference_images=survey.bright,
                                                          reference_model=survey.truth,
                                                          gcp=survey.root / "gcp_list.txt", jobs=1)).run()
    for a, b in zip(doc["variants"], again["variants"]):
        for key in ("matches", "registered", "points3D", "observations", "reprojection_error"):
            assert a[key] == b[key]
        assert b["run_colmap_seconds"] == 0.0 and b["geo_run_seconds"] == 0.0  # every stage was up to date
        assert a["accuracy"]["rmse_xy"] == b["accuracy"]["rmse_xy"]
    assert again["timing"]["resumed"] is True  # nothing was computed: the timing of the run that did it


def test_resume_that_redoes_georeferencing_reports_its_own_time(experiment, survey, tmp_path):
    """Regression: a resumed run that redid only the georeferencing (another
    check point split) kept the earlier run's timing, whose georeferencing
    time was someone else's."""
    import shutil

    ws, doc, _ = experiment
    copy = tmp_path / "ws"
    shutil.copytree(ws, copy)
    check = doc["gcp"]["control"][:1]
    again = Experiment(survey.dark, copy, ExperimentOptions(methods=["clahe"], thresholds=[0.002],
                                                            reference_images=survey.bright,
                                                            reference_model=survey.truth, check=check,
                                                            gcp=survey.root / "gcp_list.txt", jobs=1)).run()
    assert again["gcp"]["check"] == check
    t = again["timing"]
    assert "resumed" not in t and t["colmap_seconds"] == 0.0 and t["georeference_seconds"] > 0
    assert t["georeference_seconds"] == pytest.approx(sum(v["geo_run_seconds"] for v in again["variants"]))


def test_fresh_run_is_bit_identical(survey, tmp_path, experiment):
    _, _, v = experiment
    doc = Experiment(survey.dark, tmp_path, ExperimentOptions(methods=[], thresholds=[], jobs=1)).run()
    fresh = doc["variants"][0]
    assert fresh["points3D"] == v["original"]["points3D"]
    assert fresh["reprojection_error"] == v["original"]["reprojection_error"]
    old = v["original"]["paths"]["models"][0]
    assert (tmp_path / "variants/original/sparse/0/0/points3D.bin").read_bytes() == \
        open(old + "/0/points3D.bin", "rb").read()


def test_metadata_check_fails_loudly(survey, tmp_path):
    from tiepoint.experiment.compare import check_cameras

    base = {"kind": "original", "name": "original",
            "cameras": [{"model": "SIMPLE_RADIAL", "width": 640, "height": 480, "params": [554.6, 320, 240, 0],
                         "prior_focal_length": True}]}
    lost = {**base, "kind": "enhanced", "name": "clahe",
            "cameras": [{**base["cameras"][0], "params": [768.0, 320, 240, 0], "prior_focal_length": False}]}
    with pytest.raises(ExperimentError, match="metadata lost"):
        check_cameras([base, lost])


def test_bad_inputs(tmp_path):
    with pytest.raises(ExperimentError, match="not a folder"):
        Experiment(tmp_path / "missing", tmp_path / "ws", ExperimentOptions())
    with pytest.raises(ValueError, match="unknown method"):
        ExperimentOptions(methods=["sharpen"])
    with pytest.raises(ValueError, match="taken"):
        ExperimentOptions(pipelines={"clahe": "clahe clip=2"})


def test_matcher_choice():
    assert choose_matcher([f"{i}.jpg" for i in range(40)], False) == "exhaustive"
    assert choose_matcher([f"frame_{i:05d}.jpg" for i in range(400)], False) == "sequential"
    assert choose_matcher([f"IMG_{i}.jpg" for i in range(400)], True) == "spatial"
    assert choose_matcher(["a.jpg"], True, "sequential") == "sequential"


def test_lom_sofa_dark_fails_clahe_registers(tmp_path, shared):
    low = shared("lom", "sofa", "low")
    opts = ExperimentOptions(methods=["clahe"], thresholds=[0.001], jobs=2)
    doc = Experiment(low, tmp_path, opts).run()
    v = {x["name"]: x for x in doc["variants"]}
    assert v["original"]["models"] == 0 and v["original"]["registered"] == 0
    assert v["clahe"]["registered"] == 33
    assert v["sift-0.001"]["registered"] == 33
    # the control beats CLAHE on points here, as the field notes warn (about 940 against 600)
    assert v["sift-0.001"]["points3D"] > v["clahe"]["points3D"]
    assert "control" in doc["summary"]["text"]
