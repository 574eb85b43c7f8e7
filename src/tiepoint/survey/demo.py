"""``tiepoint demo``: render the built-in survey (or keep the one rendered
before, where it checks out against its ``survey.json``), then run the
experiment on its dark images (the original, CLAHE, the proposed method
and the threshold control; the bright renders as the reference, the true
cameras as the reference model, the targets as ground control) and write
the report.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..experiment.compare import Experiment
from ..experiment.context import log as default_log
from ..experiment.options import ExperimentOptions
from ..sfm.dense import DenseOptions
from ..sfm.reconstruct import SfmOptions
from ..methods.registry import Range
from ..options import option
from .render import DRONE_LENS, Survey, SurveySpec, foreign_image, make_survey, open_survey, survey_problem


def image_size(text: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` as pixels: whole numbers from 16 to 20,000 (a bigger
    image than that would not fit in memory here)."""
    width, _, height = text.lower().partition("x")
    if not (width.isdigit() and height.isdigit()):
        raise ValueError(f"--image-size expects WIDTHxHEIGHT, got {text!r}")
    w, h = int(width), int(height)
    if not (16 <= w <= 20_000 and 16 <= h <= 20_000):
        raise ValueError(f"--image-size {w}x{h}: each side must be 16 to 20,000 pixels")
    return w, h


@dataclass
class DemoOptions:
    """What ``tiepoint demo`` is asked for: the survey it renders and how the
    experiment runs on it."""

    images: int = option(20, "at least this many images (a block about 4:3)", valid=Range(4, 100_000))
    image_size: str = option("640x480", "pixels of each image", metavar="WxH")
    terrain: str = option("auto", "raster: the block as one ground grid (small blocks); procedural: evaluated per "
                          "ray, memory of one image at any size; auto: raster up to about 20 images",
                          choices=("auto", "raster", "procedural"))
    crs: str = option("EPSG:32632", "projected CRS the block lies in (UTM 32N, 47.8 N 9.0 E): GPS in the EXIF, "
                      "gcp_list.txt in it")
    gps_noise: float = option(2.0, "GPS error, standard deviation per axis in metres (seeded)", valid=Range(0, 1000),
                              metavar="M")
    no_gps: bool = option(False, "no GPS, the survey in a local frame (the images of earlier versions)")
    lens: bool = option(False, "radial distortion of a consumer drone lens (COLMAP RADIAL, about 3 %% barrel in the "
                        "corners; k1, k2 in survey.json)")
    k1: float | None = option(None, "radial distortion k1 (COLMAP's RADIAL model)", kind=float, valid=Range(-1, 1))
    k2: float | None = option(None, "radial distortion k2", kind=float, valid=Range(-1, 1))
    seed: int = option(0, "seed of the rendering and of COLMAP", valid=Range(0, 2**32 - 1))
    render_only: bool = option(False, "render the survey into WORKSPACE/survey and stop (for tiepoint compare with "
                               "options of your own)")
    jobs: int = option(0, "processes the variants' stages run on (and images rendered at once on the procedural "
                       "terrain), 0: one per core", valid=Range(0))
    dense: bool = option(False, "also dense clouds and Poisson meshes for every variant (DSMs from the dense "
                         "clouds)")

    def spec(self) -> SurveySpec:
        """The survey these options render (ValueError for one that cannot be)."""
        k1, k2 = DRONE_LENS if self.lens else (0.0, 0.0)
        width, height = image_size(self.image_size)
        return SurveySpec.for_images(self.images, width=width, height=height,
                                     seed=self.seed, terrain=self.terrain, crs="" if self.no_gps else self.crs,
                                     gps_noise_m=0.0 if self.no_gps else self.gps_noise,
                                     k1=k1 if self.k1 is None else self.k1, k2=k2 if self.k2 is None else self.k2)


class DemoError(ValueError):
    """A demo that cannot run as asked (a file of the user's in its survey
    folders); one line."""


@dataclass
class Demo:
    """Where the demo wrote: its ``survey``, and with the experiment its
    workspace and ``report``."""

    survey: Survey
    experiment: Path | None = None
    report: Path | None = None

    @property
    def text(self) -> str:
        """What the demo says when it is done."""
        if self.experiment is None:
            return (f"survey: {self.survey.root} ({len(self.survey.centres)} images; survey.json holds the frame, the "
                    "cameras and the GPS fixes)")
        root = self.experiment.parent
        return ((self.experiment / "tables.md").read_text() + "\n"
                "The 'dark' images are the survey darkened, vignetted and made noisy; 'reference' is the same flight "
                "in\ngood light; camera errors are against the true poses the survey was rendered with.\n"
                f"Everything is in {root}: survey/ (images, truth, gcp_list.txt), experiment/ (models, PLY, "
                f"results.json).\nOpen the report in a browser: {self.report}")


def survey_for(root: Path, spec: SurveySpec, log: Callable[[str], None] = default_log, jobs: int = 0,
               progress: Callable[[int, int], None] | None = None) -> Survey:
    """The survey of ``spec`` in ``root/survey``: kept where it is the one
    asked for, else rendered; a file of the user's in its folders is never
    deleted (:class:`DemoError`)."""
    where, n = root / "survey", spec.cols * spec.rows
    problem = survey_problem(where, spec)
    foreign = problem and foreign_image(where)
    if foreign:
        raise DemoError(foreign)
    if problem is None:
        log(f"[1/3] survey: the {n} images in {where} are the ones asked for (survey.json): kept")
        return open_survey(where)
    log(f"[1/3] survey: rendering {n} images ({spec.cols} x {spec.rows}) into {where} ({problem})")
    t0 = time.perf_counter()

    def said(done: int, total: int) -> None:
        if progress is not None:
            progress(done, total)
        elif done == total or done % max(1, total // 10) == 0:
            log(f"  rendered {done}/{total} images ({time.perf_counter() - t0:.0f} s)")

    return make_survey(where, spec, progress=said, jobs=jobs)


def run_demo(root: str | Path, opts: DemoOptions, camera_model: str | None = None, command: str = "",
             log: Callable[[str], None] = default_log, progress: Callable[[int, int], None] | None = None) -> Demo:
    """The demo in ``root``: the survey (:func:`survey_for`), then, unless
    ``render_only``, the experiment in ``root/experiment`` and its report;
    DemoError for options that make no survey, ExperimentError (WorkFailed)
    for an experiment that cannot run (that failed)."""
    from ..report.html import build_report

    try:
        spec = opts.spec()
    except ValueError as e:
        raise DemoError(str(e)) from None
    root = Path(root)
    survey = survey_for(root, spec, log, opts.jobs, progress)
    if opts.render_only:
        return Demo(survey)
    sfm = SfmOptions(seed=spec.seed) if camera_model is None else SfmOptions(seed=spec.seed, camera_model=camera_model)
    eo = ExperimentOptions(methods=["clahe", "proposed"], reference_images=survey.bright,
                           reference_model=survey.truth, gcp=survey.root / "gcp_list.txt", jobs=opts.jobs,
                           # the renders are 640 x 480: Poisson depth 9 resolves their cells
                           dense=DenseOptions(poisson_depth=9) if opts.dense else None, sfm=sfm)
    log(f"[2/3] experiment in {root / 'experiment'} (finished stages are kept)")
    Experiment(survey.dark, root / "experiment", eo).run(command=command)
    log("[3/3] report")
    return Demo(survey, root / "experiment", build_report(root / "experiment"))
