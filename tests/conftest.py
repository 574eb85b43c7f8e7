from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def shared_path(*parts: str) -> Path:
    """A path in ../shared/data, or skip the test with the reason."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not available: {p} is missing (tests read ../shared/data beside the checkout)")
    return p


@pytest.fixture
def shared():
    return shared_path


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def natural(rng):
    """A 96x128 RGB uint8 test image with smooth structure, edges and noise."""
    yy, xx = np.mgrid[0:96, 0:128].astype(np.float32)
    r = 0.4 + 0.3 * np.sin(xx / 9.0) * np.cos(yy / 13.0)
    g = 0.35 + 0.25 * np.cos(xx / 17.0 + yy / 11.0)
    b = 0.3 + 0.2 * (xx > 64)
    img = np.stack([r, g, b], -1) + rng.normal(0, 0.02, (96, 128, 3))
    return (np.clip(img, 0, 1) * 200).astype(np.uint8)


@pytest.fixture(scope="session")
def survey(tmp_path_factory):
    """The built-in synthetic survey, 4 x 3 images (rendered once per session)."""
    from tiepoint.survey.render import SurveySpec, make_survey

    return make_survey(tmp_path_factory.mktemp("survey"), SurveySpec(cols=4, rows=3, seed=7))


@pytest.fixture(scope="session")
def experiment(survey, tmp_path_factory):
    """One real experiment on the survey: original, CLAHE, one threshold
    control and the bright renders as reference, against the true poses,
    georeferenced on the survey's targets."""
    import pycolmap

    from tiepoint.experiment.compare import Experiment
    from tiepoint.experiment.options import ExperimentOptions

    pycolmap.logging.minloglevel = 2
    ws = tmp_path_factory.mktemp("ws")
    opts = ExperimentOptions(methods=["clahe"], thresholds=[0.002], reference_images=survey.bright,
                             reference_model=survey.truth, gcp=survey.root / "gcp_list.txt", jobs=2)
    doc = Experiment(survey.dark, ws, opts).run(command="pytest")
    return ws, doc, {v["name"]: v for v in doc["variants"]}


#: fixtures that render the built-in survey or run COLMAP on it: a test that uses one is slow
SLOW_FIXTURES = {"survey", "experiment", "truth_model", "bright_model"}


def pytest_collection_modifyitems(config, items):
    """``-m "not slow"`` stays fast: a test that needs a slow fixture is
    marked slow whether or not its author did."""
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())) and item.get_closest_marker("slow") is None:
            item.add_marker(pytest.mark.slow)
