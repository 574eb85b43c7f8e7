"""What an experiment is asked to do: its options, its errors, and the
variants it reconstructs (:func:`plan_variants`): the original, each
enhancement, the threshold sweep whose best member is the control, the
reference set, or an explicit list of candidates (``compare --auto``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from ..geo.georeference import MODES as GCP_MODES
from ..methods import METHODS, resolve
from ..methods.registry import Range
from ..options import option
from ..runtime import scheduler_address
from ..sfm import reconstruct as R
from ..sfm.dense import DenseOptions

DEFAULT_SWEEP = (0.004, 0.002, 0.001)


class ExperimentError(Exception):
    """An experiment that cannot run as asked (bad inputs or options)."""

    exit_status = 2  # the command line's: it cannot run as given


#: what a run says where one of its processes was killed (by hand, or by the kernel for memory)
PROCESS_DIED = ("a process running the variants died (killed by a signal, or by the system for memory); the "
                "stages it finished are kept: run the same command again to resume")


class WorkFailed(ExperimentError):
    """An experiment that ran and failed (a stage's work, not its inputs)."""

    exit_status = 1  # the work failed


@dataclass
class ExperimentOptions:
    methods: list[str] = field(default_factory=lambda: ["clahe", "proposed"])
    pipelines: dict[str, str] = field(default_factory=dict)
    thresholds: list[float] = field(default_factory=lambda: list(DEFAULT_SWEEP))
    reference_images: Path | None = option(None, "a reference set with the same file names (e.g. normal-light twins)",
                                           kind=Path)
    reference_model: Path | None = option(None, "a COLMAP model to measure camera pose errors against", kind=Path)
    repeats: int = option(1, "mapping runs per variant with seeds seed..seed+N-1 (default 1; with --auto 3, so that "
                          "the verdict has its spread)", valid=Range(1, 1000))
    colours: str = option("original", "point colours of enhanced variants: from the original images or the enhanced "
                          "ones", choices=("original", "enhanced"))
    jpeg_quality: int = 95
    jobs: int = 0  # processes the variants' steps run on at once (0: one per core)
    gcp: Path | None = None  # OpenDroneMap gcp_list.txt: georeference every variant, measure check points
    check: list[str] | None = None  # explicit check point names
    check_auto: str = "corners"  # or "spread"
    geo_max_error: float | None = None  # robust fit threshold in the file's units (metres for GPS)
    gcp_mode: str = "bundle"  # control in the bundle adjustment, or "similarity": one similarity fit
    #: prior standard deviations of the surveyed coordinates (bundle mode), held fixed; None: estimated from the data
    gcp_std_xy: float | None = None
    gcp_std_z: float | None = None
    crs: str | None = None  # GPS georeferencing: the frame (default: the images' UTM zone)
    sfm: R.SfmOptions = field(default_factory=R.SfmOptions)
    dense: DenseOptions | None = None  # a dense cloud and mesh of each variant's first model
    # explicit variants instead of methods/pipelines/thresholds: [{"name", "pipeline", "peak_threshold", "detector"}]
    candidates: list[dict[str, Any]] | None = None
    names: list[str] | None = None  # reconstruct only these images of the folder (relative names)
    pairs: Path | None = None  # match exactly the image pairs of this file (COLMAP's match-list format)
    quality: bool = True  # the image quality metrics of every variant
    scheduler: str | None = option(None, "run every variant's stages as tasks on a Dask distributed cluster "
                                   "(tcp://host:8786; the workers must see the same file system paths); the results "
                                   "are those of a local run", parse=scheduler_address, metavar="ADDRESS")
    georeference: bool = True  # to the control points, or else to the images' EXIF GPS where they have it
    #: tune's sample: its patches of overlapping images, registration is counted per patch (what the log says)
    patches: list[list[str]] | None = None
    #: read back from a workspace saved from 23 to 24 December 2026, whose default first octave followed the size
    #: the images were read at (:func:`~tiepoint.experiment.stages.octave_then`), so that ``dense`` on it reuses
    #: its features; never set otherwise
    octave_by_size: bool = False

    @classmethod
    def fromdict(cls, d: dict[str, Any]) -> "ExperimentOptions":
        """The inverse of :meth:`todict` (an ``experiment.json``'s options)."""
        d = dict(d)
        if "octave_side" in d:  # saved from 23 to 24 December 2026: the first octave followed the images' size
            del d["octave_side"]
            d["octave_by_size"] = True
        # options saved before the global mapper's track limit existed were mapped on every track
        d["sfm"] = R.SfmOptions(**{"global_tracks": 0, **d["sfm"]})
        if d.get("dense"):
            d["dense"] = DenseOptions(**d["dense"])
        for k in ("reference_images", "reference_model", "gcp", "pairs"):
            if d.get(k):
                d[k] = Path(d[k])
        return cls(**d)

    def __post_init__(self) -> None:
        if not isinstance(self.octave_by_size, bool):  # only ever read from a record, which may be tampered with
            raise ValueError(f"octave_by_size must be true or false, not {self.octave_by_size!r}")
        if self.repeats < 1:
            raise ValueError("repeats must be at least 1")
        if self.sfm.seed + self.repeats - 1 > 2**32 - 1:
            raise ValueError(f"--seed {self.sfm.seed} with --repeats {self.repeats}: the mapping seeds would pass "
                             f"{2**32 - 1}, the largest COLMAP takes")
        if self.check_auto not in ("corners", "spread"):
            raise ValueError("check_auto must be 'corners' or 'spread'")
        if self.gcp_mode not in GCP_MODES:
            raise ValueError(f"gcp_mode must be one of {', '.join(GCP_MODES)}")
        if any(s is not None and not (1e-6 <= s <= 1e6) for s in (self.gcp_std_xy, self.gcp_std_z)):
            raise ValueError("the control standard deviations must be from 1e-6 to 1e6 in the file's units")
        if self.crs:
            from ..geo.gcp import projected_crs

            projected_crs(self.crs)
        bad = [t for t in self.thresholds if not (isinstance(t, (int, float)) and 0 < t < 1)]
        if bad:
            raise ValueError(f"SIFT thresholds of the sweep must be between 0 and 1, not {bad[0]!r}")
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"--methods names {next(m for m in self.methods if self.methods.count(m) > 1)} twice")
        if self.colours not in ("original", "enhanced"):
            raise ValueError("colours must be 'original' or 'enhanced'")
        for m in self.methods:
            if m not in METHODS:
                raise ValueError(f"unknown method {m!r} (known: {', '.join(METHODS)}); "
                                 "give a pipeline as NAME=PIPELINE instead")
        for name, text in self.pipelines.items():
            resolve(text)  # parse now: a typo fails before hours of work
            taken = reserved(name)
            if taken:
                raise ValueError(f"--pipeline name {name!r} is taken: {taken}")
        if self.candidates is not None:
            names = [c["name"] for c in self.candidates]
            if len(set(names)) != len(names) or not names or names[0] != "original":
                raise ValueError("candidates must have distinct names, the first being 'original'")
            for c in self.candidates:
                if c.get("pipeline"):
                    resolve(c["pipeline"])
                detector_options(c.get("detector"))

    def todict(self) -> dict[str, Any]:
        d = asdict(replace(self, scheduler=None))  # where it runs is not what it computes
        d.pop("scheduler")
        d["sfm"] = self.sfm.todict()
        d["dense"] = self.dense.todict() if self.dense else None
        return d


def control_thresholds(sweep: str | None = None, threshold: float | None = None, off: bool = False) -> list[float]:
    """The SIFT thresholds of the control: none (``off``), one fixed
    ``threshold``, or the comma-separated ``sweep`` (default
    :data:`DEFAULT_SWEEP`)."""
    if off:
        return []
    if threshold is not None:
        return [threshold]
    try:
        return [float(x) for x in sweep.split(",") if x.strip()] if sweep else list(DEFAULT_SWEEP)
    except ValueError:
        raise ValueError(f"expected comma-separated numbers, got {sweep!r}") from None


@dataclass
class VariantSpec:
    name: str
    kind: str  # original | enhanced | sweep | reference
    source: Path
    pipeline: str = ""
    peak_threshold: float = R.COLMAP_PEAK_THRESHOLD
    #: the detector's own options (:data:`SfmOptions.DETECTOR <tiepoint.sfm.reconstruct.SfmOptions>`) where the
    #: variant sets them; empty: the run's
    detector: dict[str, Any] = field(default_factory=dict)


#: the names of the variants Tiepoint makes itself besides the registry's methods: tune's parameter neighbours
GENERATED = ("clahe-clip2", "clahe-clip3", "clahe-tiles16", "clahe-clip2-tiles16", "clahe-stretch",
             "proposed-nobilateral", "proposed-luma", "proposed-logit", "amce-clahe-first", "gamma-0.5")


def reserved(name: str) -> str | None:
    """Why a user's pipeline may not take ``name`` (a variant Tiepoint names
    itself would replace it, or it would replace that one), else None."""
    if not name or not name.strip() or "/" in name or name.startswith("."):
        return "a variant's name is a folder's: no slash, not empty, not hidden"
    if name in METHODS or name in ("original", "reference"):
        return "the name of a registry method or of a variant Tiepoint makes"
    if name.startswith("sift-") or "+" in name or name in GENERATED:
        return "Tiepoint names its threshold sweep (sift-...), its combinations (...+...) and tune's neighbours so"
    return None


def detector_options(d: Any) -> dict[str, Any]:
    """A candidate's ``detector`` checked: a JSON object of the options
    :data:`~tiepoint.sfm.reconstruct.SfmOptions.DETECTOR` names, each valid."""
    if d is None:
        return {}
    if not isinstance(d, dict) or not set(d) <= set(R.SfmOptions.DETECTOR):
        raise ValueError(f"a candidate's detector must be an object of {', '.join(R.SfmOptions.DETECTOR)}, "
                         f"not {d!r}")
    R.SfmOptions(**d)  # each value checked as the options check it
    if "max_image_size" in d and not (type(d["max_image_size"]) is int and d["max_image_size"] >= 1):
        raise ValueError(f"a candidate's max_image_size must be a whole number of pixels, not {d['max_image_size']!r}")
    return dict(sorted(d.items()))


def plan_variants(images: Path, opts: ExperimentOptions) -> list[VariantSpec]:
    base = opts.sfm.peak_threshold
    if opts.candidates is not None:
        out = []
        for c in opts.candidates:
            t = float(c.get("peak_threshold", base))
            pipe = str(resolve(c["pipeline"])) if c.get("pipeline") else ""
            det = detector_options(c.get("detector"))
            kind = "enhanced" if pipe else ("original" if t == base and not det and not out else "sweep")
            out.append(VariantSpec(c["name"], kind, images, pipe, t, det))
        if opts.reference_images:
            out.append(VariantSpec("reference", "reference", Path(opts.reference_images), peak_threshold=base))
        return out
    out = [VariantSpec("original", "original", images, peak_threshold=base)]
    for m in opts.methods:
        out.append(VariantSpec(m, "enhanced", images, str(resolve(m)), base))
    for name, text in opts.pipelines.items():
        out.append(VariantSpec(name, "enhanced", images, str(resolve(text)), base))
    for t in opts.thresholds:
        out.append(VariantSpec(f"sift-{t:g}", "sweep", images, peak_threshold=float(t)))
    if opts.reference_images:
        out.append(VariantSpec("reference", "reference", Path(opts.reference_images), peak_threshold=base))
    return out
