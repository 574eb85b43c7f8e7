"""The experiment's stages as tasks on a Dask cluster give the local run's
results (issue 14)."""

import pycolmap
import pytest

pytest.importorskip("distributed")
pycolmap.logging.minloglevel = 2


@pytest.mark.slow
def test_stages_on_a_local_cluster_give_the_local_results(survey, tmp_path, experiment):
    from distributed import Client, LocalCluster

    from tiepoint.experiment.compare import Experiment
    from tiepoint.experiment.options import ExperimentOptions

    ws_local, doc, v = experiment
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        opts = ExperimentOptions(methods=["clahe"], thresholds=[0.002], reference_images=survey.bright,
                                 reference_model=survey.truth, gcp=survey.root / "gcp_list.txt", scheduler=client)
        got = Experiment(survey.dark, tmp_path / "ws", opts).run(command="pytest dask")
    assert [x["name"] for x in got["variants"]] == [x["name"] for x in doc["variants"]]
    for a in got["variants"]:
        b = v[a["name"]]
        for key in ("images", "matches", "registered", "points3D", "observations", "reprojection_error"):
            assert a[key] == b[key], (a["name"], key)
        assert a["accuracy"]["rmse_xy"] == b["accuracy"]["rmse_xy"]
        assert a["run_colmap_seconds"] > 0
        mine = tmp_path / "ws" / "variants" / a["name"] / "sparse" / "0" / "0" / "points3D.bin"
        theirs = ws_local / "variants" / a["name"] / "sparse" / "0" / "0" / "points3D.bin"
        assert mine.read_bytes() == theirs.read_bytes()
    assert got["control"] == doc["control"]
