"""``tiepoint tune``: choose how to prepare a survey's images for
Structure-from-Motion (an enhancement and a SIFT peak threshold) from a
sample, instead of reconstructing every candidate in full.

1. **Look.** Features of every original image at low resolution (640 px,
   1,024 per image) give what the sample needs: GPS positions from EXIF
   where the images have them, else an appearance index (a bag of visual
   words trained on the set, :mod:`tiepoint.sfm.pairs`).
2. **Sample.** A few *patches* of overlapping images, spread over the
   block: GPS neighbours around seeds chosen farthest apart; for video
   frames (the sequential matcher) windows of consecutive frames; else
   each seed (evenly spaced in name order) with its most similar images;
   the last patch cut short so that the sample holds its size
   (:func:`_trim`).  The pairs to match are the pairs inside each patch.
3. **Score.** Every candidate is run on the sample with the full run's own
   options, through the experiment's stages, in parallel, resumable: its
   enhancement of the whole images, its SIFT features and the matching of
   the sample pairs with geometric verification.  The images are read at
   the size the full run reads them, so the sample sees their noise as the
   full run will; the features are taken in a centred window of half
   their width and height, with the feature cap scaled by its area
   (:func:`~tiepoint.sfm.reconstruct.extract_window`), which costs a
   quarter.  A candidate whose verified matches join less than half the
   images the best one's join (per patch) loses; the rest are ranked by
   the tracks their verified matches chain per sample image, features
   matched across images (:func:`rank`).  Nothing is mapped: a sample's
   small models vary from seed to seed, its verified matches much less.
4. **Refine.** The best two enhancements are tried again with the best
   lowered threshold of the sweep and with their parameter neighbours
   (CLAHE's clip, the proposed method without its bilateral filter, AMCE's
   other order) (:func:`second_round`); then DSP-SIFT for the best two
   candidates and for the best without an enhancement, and for images read
   at 1,000 px or more the leader read at half size
   (:func:`detector_round`); everything is ranked together.

What the score predicts is the sparse result of the full run with the same
options: registered images and 3D points.  It does not predict dense
points (on the built-in survey the enhancements lose dense points while
they win sparse ones), nor georeferencing accuracy.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pycolmap

from .. import __version__
from ..io.files import fingerprint, remove_stale_parts, room_problem, write_json
from ..methods.registry import Range
from ..options import option
from ..io.images import long_side
from ..methods import METHODS, resolve
from ..runtime import pool_size, process_pool
from ..sfm import pairs as P
from ..sfm import reconstruct as R
from ..sfm.ledger import StageError, is_time, recorded_seconds
from . import look
from . import stages as S
from .compare import Experiment, check_cameras
from .context import StageContext, log as default_log, refuse_overlap
from .options import DEFAULT_SWEEP, PROCESS_DIED, ExperimentError, ExperimentOptions, VariantSpec, WorkFailed, reserved
from .results import TUNE_GATE, TUNE_RANKED_BY
from .workspace import Workspace
from ..text import duration

SWEEP = DEFAULT_SWEEP  # the candidates' sweep is compare's
#: the mapping seeds of compare --auto's finalists (the choice, the control, the original) unless --repeats says
AUTO_REPEATS = 3
#: the least free room a tune or a compare starts with (their databases and models alone take tens of MB)
MIN_FREE = 256 << 20
TUNE_VERSION = 7  # bump when the sample or the score would change
#: the smallest --sample-image-size accepted: below it SIFT finds next to nothing
SAMPLE_IMAGE_MIN = 64
#: keypoints per sample image, as a share of --max-features, from which the score is near the
#: extraction's limit and separates the candidates little (docs/tune.md, "What keypoints cannot see")
NEAR_LIMIT = 0.75

#: parameter neighbours of each registry method, tried in the refine round
NEIGHBOURS: dict[str, list[tuple[str, str]]] = {
    "clahe": [("clahe-clip2", "clahe clip=2 tiles=8"), ("clahe-tiles16", "clahe clip=4 tiles=16")],
    "proposed": [("proposed-nobilateral", "sigmoid, clahe clip_matlab=0.01 tiles=8, autocontrast")],
    "amce": [("amce-clahe-first", "clahe clip=4 tiles=8, sigmoid, autocontrast")],
    "he": [],
}
#: the wide set's extra first-round candidates
WIDE: list[tuple[str, str]] = [
    ("clahe-clip2", "clahe clip=2 tiles=8"), ("clahe-clip3", "clahe clip=3 tiles=8"),
    ("clahe-tiles16", "clahe clip=4 tiles=16"), ("clahe-clip2-tiles16", "clahe clip=2 tiles=16"),
    ("clahe-stretch", "clahe clip=4 tiles=8 stretch=true"),
    ("proposed-nobilateral", "sigmoid, clahe clip_matlab=0.01 tiles=8, autocontrast"),
    ("proposed-luma", "sigmoid, clahe clip_matlab=0.01 tiles=8, autocontrast, bilateral on=luma"),
    ("proposed-logit", "sigmoid form=logit k=2, clahe clip_matlab=0.01 tiles=8, autocontrast, bilateral"),
    ("amce-clahe-first", "clahe clip=4 tiles=8, sigmoid, autocontrast"),
    ("gamma-0.5", "gamma g=0.5"),
]


class TuneError(ExperimentError):
    pass


class NoAnswer(TuneError, WorkFailed):
    """The sample runs finished, and none of them reconstructed anything."""


@dataclass(frozen=True)
class Candidate:
    """One way to prepare the images: a pipeline (empty: as they are) and
    the SIFT peak threshold to extract them with."""

    name: str
    pipeline: str = ""
    peak_threshold: float = R.COLMAP_PEAK_THRESHOLD
    #: the detector's own options (:data:`SfmOptions.DETECTOR <tiepoint.sfm.reconstruct.SfmOptions>`), as sorted
    #: pairs; empty: the run's
    detector: tuple[tuple[str, Any], ...] = ()

    def todict(self) -> dict[str, Any]:
        return {"name": self.name, "pipeline": self.pipeline, "peak_threshold": self.peak_threshold,
                "detector": dict(self.detector)}

    @property
    def key(self) -> tuple:
        """What makes its images and features: two candidates with one key are the same."""
        return (self.pipeline, self.peak_threshold, self.detector)

    @property
    def kind(self) -> str:
        """Its kind of variant in the experiment's stages (as :func:`plan_variants` gives it)."""
        return "enhanced" if self.pipeline else ("original" if self.name == "original" else "sweep")


def first_round(kind: str = "default", methods: list[str] | None = None, pipelines: dict[str, str] | None = None,
                base: float = R.COLMAP_PEAK_THRESHOLD) -> list[Candidate]:
    """The original at ``base``, the threshold sweep, every registry method
    (or ``methods``), the user's ``pipelines``, and for ``wide`` a grid of
    the methods' main parameters."""
    if kind not in ("default", "wide"):
        raise ValueError(f"candidates must be 'default' or 'wide', not {kind!r}")
    out = [Candidate("original", "", base)]
    out += [Candidate(f"sift-{t:g}", "", t) for t in SWEEP if t < base]
    for m in methods if methods is not None else list(METHODS):
        if m not in METHODS:
            raise ValueError(f"unknown method {m!r} (known: {', '.join(METHODS)})")
        out.append(Candidate(m, str(resolve(m)), base))
    if kind == "wide":
        out += [Candidate(n, str(resolve(p)), base) for n, p in WIDE]
    for name, text in (pipelines or {}).items():
        taken = reserved(name)
        if taken or any(c.name == name for c in out):
            raise ValueError(f"--pipeline name {name!r} is taken" + (f": {taken}" if taken else ""))
        out.append(Candidate(name, str(resolve(text)), base))
    return _unique(out)


def _unique(cands: list[Candidate]) -> list[Candidate]:
    """The first of candidates that would give the same images and features."""
    seen, out = set(), []
    for c in cands:
        if c.key not in seen:
            seen.add(c.key)
            out.append(c)
    return out


#: DSP-SIFT (COLMAP's domain_size_pooling) as a candidate's detector option
DSP = (("dsp", True),)
#: from this size (longest side, px, as the full run reads the images) the refine round also tries the leader
#: read at half size: the detector study (docs/tune.md) found it lost 15 to 45 % of the points on night sets read
#: at 500 to 640 px, and won on one read at 1,536 px (issue 26)
LARGE = 1000


def second_round(ranked: list[dict[str, Any]], have: list[Candidate], base: float) -> list[Candidate]:
    """The refine round: the best two enhancements with the best lowered
    threshold of the sweep (where a lowered threshold beat the original),
    and their parameter neighbours."""
    plain = [r for r in ranked if not r.get("detector")]
    enhanced = [r for r in plain if r["pipeline"] and r["peak_threshold"] == base][:2]
    sweep = [r for r in plain if not r["pipeline"]]
    best_t = sweep[0]["peak_threshold"] if sweep and sweep[0]["peak_threshold"] < base else None
    out = []
    for r in enhanced:
        if best_t is not None:
            out.append(Candidate(f"{r['name']}+sift-{best_t:g}", r["pipeline"], best_t))
        for name, text in NEIGHBOURS.get(r["name"], []):
            out.append(Candidate(name, str(resolve(text)), base))
    return _new(out, have)


def detector_round(ranked: list[dict[str, Any]], have: list[Candidate], size: int = 0) -> list[Candidate]:
    """The detector round: DSP-SIFT for the best two candidates so far and
    for the best without an enhancement (so that the control stays the best
    the originals can do), each with its own threshold; and where the
    images are read at :data:`LARGE` px or more, the leader read at half
    the ``size``.  DSP-SIFT costs several times a plain extraction (its
    descriptors pooled over ten scales), so it is tried where it can win,
    not on every candidate: on the night sets the enhancement and threshold
    it is given matter less than DSP-SIFT itself (docs/tune.md)."""
    passing = [r for r in ranked if r.get("passes") is not False and not r.get("detector")]
    control = next((r for r in passing if not r["pipeline"]), None)
    out = []
    for r in passing[:2] + ([control] if control is not None else []):
        out.append(Candidate(f"{r['name']}+dsp", r["pipeline"], r["peak_threshold"], DSP))
    if size >= LARGE and ranked:
        lead = ranked[0]
        det = dict(lead.get("detector") or {})
        out.append(Candidate(f"{lead['name']}+half", lead["pipeline"], lead["peak_threshold"],
                             tuple(sorted({**det, "max_image_size": size // 2}.items()))))
    return _new(out, have)


def _new(cands: list[Candidate], have: list[Candidate]) -> list[Candidate]:
    """``cands`` once each, without those already run (by what they make, or by name)."""
    known = {c.key for c in have}
    names = {c.name for c in have}
    return [c for c in _unique(cands) if c.key not in known and c.name not in names]


# ------------------------------------------------------------------ sample


@dataclass
class Sample:
    how: str  # all | gps | frames | appearance
    patches: list[list[str]]
    pairs: list[tuple[str, str]]

    @property
    def images(self) -> list[str]:
        return sorted({n for p in self.patches for n in p})

    def todict(self) -> dict[str, Any]:
        return {"how": self.how, "images": self.images, "patches": self.patches, "pairs": len(self.pairs)}


def sample_size(n: int) -> int:
    """Images in the default sample: a quarter of the set, 12 to 24."""
    return min(n, max(12, min(24, round(n / 4))))


def sample_image_size(max_image_size: int, side: int | None = None) -> int:
    """The longest side (px) the sample's images are read at by default:
    as the full run reads them (``max_image_size``, or the images' own
    longest ``side`` where that is smaller: COLMAP only ever shrinks), so
    that the sample sees their noise as the full run will (halving a noisy
    image averages away much of its noise).  The cost is cut by a window
    instead (:attr:`TuneOptions.window`)."""
    return min(max_image_size, side) if side else max_image_size


def _patch_pairs(patches: list[list[str]]) -> list[tuple[str, str]]:
    return sorted({pr for p in patches for pr in P.exhaustive(p)})


def _trim(patches: list[list[str]], size: int) -> list[list[str]]:
    """The patches, in order, holding ``size`` distinct images: a patch
    keeps its images already in the sample (they add pairs, not images)
    and its new ones while the sample has room, and at least 3 images
    (which can take the sample up to 2 past ``size``)."""
    seen: set[str] = set()
    out = []
    for p in patches:
        if len(seen) >= size:
            break
        keep = []
        for n in p:
            if n in seen or len(seen) < size:
                keep.append(n)
                seen.add(n)
        for n in p:  # two images are one pair, not a patch
            if len(keep) >= 3:
                break
            if n not in keep:
                keep.append(n)
                seen.add(n)
        out.append(sorted(keep, key=p.index))
    return out


def choose_sample(names: list[str], size: int, patch: int, positions: dict[str, np.ndarray] | None = None,
                  neighbours: dict[tuple[str, str], int] | None = None, frames: bool = False) -> Sample:
    """Patches of ``patch`` overlapping images until the sample holds
    ``size`` images, the last cut short to hold no more (but at least 3
    in a patch; see the module docstring); deterministic."""
    names = sorted(names)
    if len(names) <= size:
        return Sample("all", [names], P.exhaustive(names))
    count = math.ceil(size / patch)
    patches: list[list[str]] = []

    def full() -> bool:
        return len({n for p in patches for n in p}) >= size

    if positions and len(positions) == len(names):
        xy = np.array([positions[n][:2] for n in names], float)
        seeds = [int(np.argmin(np.linalg.norm(xy - xy.mean(0), axis=1)))]
        while not full() and len(seeds) <= len(names):
            i = seeds[-1]
            order = np.argsort(np.linalg.norm(xy - xy[i], axis=1), kind="stable")
            patches.append([names[j] for j in order[:patch]])
            d = np.min(np.linalg.norm(xy[:, None] - xy[seeds][None], axis=2), axis=1)
            seeds.append(int(np.argmax(d)))  # the image farthest from every seed so far
        patches = _trim(patches, size)
        return Sample("gps", patches, _patch_pairs(patches))
    if frames or neighbours is None:
        order = P.frame_order(names)
        starts = np.linspace(0, len(order) - patch, count).round().astype(int) if len(order) > patch else [0]
        patches = _trim([order[s:s + patch] for s in sorted(set(starts))], size)
        return Sample("frames", patches, _patch_pairs(patches))
    k = 0
    while not full() and k < len(names):
        seed = names[int(round((k + 0.5) * len(names) / count)) % len(names)] if k < count else \
            next(n for n in names if all(n not in p for p in patches))
        patches.append([seed] + [m for m, _ in P.ranked_neighbours(neighbours, seed, patch - 1)])
        k += 1
    patches = _trim(patches, size)
    return Sample("appearance", patches, _patch_pairs(patches))


# ------------------------------------------------------------------- score


def measure(ws: Workspace, name: str, sample: Sample) -> dict[str, Any]:
    """A candidate's measures on the sample, from its features and verified
    matches alone (no mapping: the same for every seed): per sample image
    the keypoints (:func:`sample_keypoints`), the *tracks* its verified
    matches chain, features joined by verified matches across two images or
    more (``tracks``, the score: the candidates for 3D points), across three
    or more (``tracks3``), the inlier matches and the features matched;
    the verified pairs; and ``connected``, the images its verified pairs
    join into one piece in each patch (:func:`~tiepoint.sfm.reconstruct.match_stats`),
    at most what a mapping of the patch could register."""
    v = ws.variant(name)
    f = R.feature_stats(v.database)
    m = R.match_stats(v.database, sample.images, sample.patches)
    n = max(len(sample.images), 1)
    return {"keypoints": sample_keypoints(f.keypoints_per_image, sample.images), "tracks3": m["tracks3"] / n,
            "tracks": m["tracks"] / n, "inliers": m["inliers"] / n, "matched": m["matched"] / n,
            "verified_pairs": m["verified_pairs"], "connected": m["connected"]}


def sample_measures(ws: Workspace, name: str, seed: int, sample: Sample) -> dict[str, Any]:
    """Every measure a sample's run of a candidate gives, for studying the
    score (benchmarks/tune_study.py): per sample image its keypoints and,
    from the verified matches, inliers, matched features and tracks
    (:func:`~tiepoint.sfm.reconstruct.match_stats`); from the models, the
    images registered in any model and per patch (:func:`patch_registration`),
    with their 3D points and observations."""
    v = ws.variant(name)
    f = R.feature_stats(v.database)
    n = max(len(sample.images), 1)
    m = R.match_stats(v.database, sample.images, sample.patches)
    models = R.load_models(v.sparse(seed)) if v.sparse(seed).is_dir() else []
    reg, pts, obs = R.patch_registration(models, sample.patches)
    anyreg = {mm.image(i).name for mm in models for i in mm.reg_image_ids()}
    return {"keypoints": sample_keypoints(f.keypoints_per_image, sample.images),
            "inliers": m["inliers"] / n, "matched": m["matched"] / n, "tracks": m["tracks"] / n,
            "tracks3": m["tracks3"] / n, "verified_pairs": m["verified_pairs"], "pairs": len(sample.pairs),
            "connected": m["connected"],
            "registered": len(reg), "registered_any": len(anyreg), "models": len(models),
            "real_models": sum(R.is_model(mm) for mm in models), "points3D": pts, "observations": obs,
            "points3D_all": sum(mm.num_points3D() for mm in models),
            "observations_all": sum(mm.compute_num_observations() for mm in models)}


def sample_keypoints(per_image: dict[str, int], images: list[str]) -> float:
    """The score's measure: keypoints per sample image, over every image of
    the sample, so that an image a candidate lost (not enhanced, not
    extracted) counts as none found rather than leaving the mean to the
    images that worked."""
    return sum(per_image.get(n, 0) for n in images) / max(len(images), 1)


GATE = TUNE_GATE  # a candidate's verified matches must join this share of the images the best one's join


def rank(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows best first: the candidates whose verified matches join at least
    :data:`GATE` of the sample images the best one's join (``connected``,
    per patch) and at least 3, by ``tracks`` (the features their verified
    matches chain across images, per sample image: the candidates for 3D
    points), then the rest the same way; equal tracks go by keypoints, then
    the candidates' order.  Each row gets ``passes`` (the gate) and its
    ``score``, ``(passes + strength) / 2`` with ``strength`` its tracks over
    the most any candidate has, which orders the same way in one number in
    [0, 1].

    Why tracks behind a view-graph gate (docs/tune.md, "A score that sees
    noise"): on noisy images every detector finds keypoints on the noise,
    and they match nothing, so a count of keypoints rewards the candidate
    that amplifies noise most; a track has survived geometric verification
    and is what a mapper triangulates.  They come from the features and
    verified matches alone, not from a mapping, while a sample's small
    models are seed-noisy (on a night scene a candidate registered 4 of 12
    sample images and every image of the 25 in full).  Tracks of three
    images or more (``tracks3``), the first choice, ranked as well at the
    sample's full frames but not in its window, where fewer triples of
    images share the window than pairs."""
    best = max((int(r["connected"]) for r in rows), default=0)
    strength = [float(r["tracks"]) for r in rows]
    top = max(strength, default=0)
    for r, x in zip(rows, strength):
        r["passes"] = bool(r["connected"] >= GATE * best and r["connected"] >= 3)
        r["score"] = (int(r["passes"]) + (x / top if top else 0.0)) / 2
    order = sorted(range(len(rows)), key=lambda i: (not rows[i]["passes"], -strength[i],
                                                    -float(rows[i]["keypoints"]), i))
    return [rows[i] for i in order]


def near_limit(ranked: list[dict[str, Any]], max_features: int) -> str | None:
    """Where the most keypoints any candidate found per sample image reach
    :data:`NEAR_LIMIT` of the extraction's limit, a warning: the counts are
    then bounded by ``max_features`` more than by the images, and the
    ranking says little.  On the nine validation sets the most was 3,807
    (46 % of 8,192, a sample at full size); on brighton, held out, 8,045
    darkened and 8,815 as it is (SIFT's second orientations pass the
    limit), where the picks had 96 and 89 % of the best full variant's
    points and the rankings did not follow the full runs' order."""
    most = max((float(r["keypoints"]) for r in ranked), default=0.0)
    if max_features <= 0 or most < NEAR_LIMIT * max_features:
        return None
    return (f"the sample's features are near the extraction's limit ({most:,.0f} keypoints per image, "
            f"--max-features {max_features:,}), so they separate the candidates little: a check in full "
            "(compare --auto) tells more than this ranking")


def answered(ranked: list[dict[str, Any]], sample: Sample) -> None:
    """Refuse a ranking that says nothing: where no candidate's verified
    matches join even three images of the sample, every score is zero and
    the order is only the candidates' order, so there is no choice to
    report."""
    best = max((int(r["connected"]) for r in ranked), default=0)
    if best < 3:
        raise NoAnswer(f"no candidate's verified matches joined the sample (at best {best} of its "
                       f"{len(sample.images)} images), so the ranking would mean nothing; check that the images "
                       "overlap, or try a larger --sample or --sample-window (the sample runs are kept and resume)")


# -------------------------------------------------------------------- tune


@dataclass
class TuneOptions:
    candidates: str = option("default", "the candidate set: the usual one, or wide (adds a grid of the methods' main "
                             "parameters)", choices=("default", "wide"))
    methods: list[str] | None = None  # None: every registry method
    pipelines: dict[str, str] = field(default_factory=dict)
    #: images in the sample (0: a quarter of the set, 12 to 24)
    sample: int = option(0, "images in the sample, 0: a quarter of the set, 12 to 24", valid=Range(0, 10_000))
    patch: int = option(8, "images per patch of overlapping images in the sample", valid=Range(3, 1000))
    #: longest side (px) the sample's images are read at; 0: the full run's (:func:`sample_image_size`)
    image_size: int = option(0, "longest side the sample's images are read at, 0: as the full run reads them (the "
                             "smaller of --max-image-size and their own)", flag="--sample-image-size", metavar="PX",
                             valid=Range(0))
    #: the share of each sample image's width and height its features are taken in (centred)
    window: float = option(0.5, "share of each sample image's width and height its features are taken in, centred, "
                           "with the feature cap scaled by its area: the images at the full run's scale and noise "
                           "at a quarter of the cost (1: the whole image)", flag="--sample-window", kind=float,
                           valid=Range(0.1, 1.0))
    refine: bool = option(True, "skip the refine rounds (the best enhancements with a lowered threshold and their "
                          "parameter neighbours, then DSP-SIFT for the best)", off="--no-refine")
    #: candidates besides the original that compare --auto runs in full (its --top)
    top: int = option(2, "candidates besides the original that compare --auto reconstructs in full",
                      valid=Range(1, 1000))
    jobs: int = 0
    jpeg_quality: int = 95
    sfm: R.SfmOptions = field(default_factory=R.SfmOptions)

    def todict(self) -> dict[str, Any]:
        d = asdict(self)
        d["sfm"] = self.sfm.todict()
        return d


def check_options(opts: TuneOptions) -> None:
    """Refuse options that cannot give an answer, before any work (a
    pipeline that does not parse or takes a name Tiepoint gives, too)."""
    first_round(opts.candidates, opts.methods, opts.pipelines, opts.sfm.peak_threshold)
    if (opts.sample and opts.sample < 3) or opts.patch < 3:
        raise TuneError("the sample needs at least 3 images and patches of at least 3")
    if opts.top < 1:
        raise TuneError(f"the places to settle (--top) must be at least 1, not {opts.top}")
    if not 0.1 <= opts.window <= 1:
        raise TuneError(f"the sample window must be from 0.1 to 1 of the image, not {opts.window}")
    if opts.window < 1 and opts.sfm.extractor != "colmap":
        raise TuneError("--extractor opencv takes the sample's features from the whole images: give --sample-window 1")
    if opts.image_size and not SAMPLE_IMAGE_MIN <= opts.image_size <= opts.sfm.max_image_size:
        raise TuneError(f"the sample image size must be 0 (automatic) or from {SAMPLE_IMAGE_MIN} px to the "
                        f"full run's --max-image-size ({opts.sfm.max_image_size}), not {opts.image_size}")


@dataclass
class Drawn:
    """The sample a tune drew: the images and pairs, the size its features
    are taken at (``px``), the pairs file, whether the appearance
    neighbours chose it, and the set's longest side (None: unreadable headers)."""

    sample: Sample
    px: int
    pairs_file: Path
    by_appearance: bool
    side: int | None = None


def draw_sample(probe: StageContext, ws: Workspace, opts: TuneOptions, log: Callable[[str], None]) -> Drawn:
    """The sample of the images ``probe`` lists (:func:`choose_sample`):
    by the GPS of their EXIF (read once, by the probe) where every image
    has a fix, as consecutive frames, else by appearance
    (:func:`~tiepoint.experiment.look.neighbours`); its pairs written
    into the workspace."""
    names, images = probe.names, probe.images
    size = opts.sample or sample_size(len(names))
    if size < 3:
        raise TuneError("the sample needs at least 3 images and patches of at least 3")
    positions: dict[str, np.ndarray] = {}
    neighbours = None
    frames = R.choose_matcher(names, False, opts.sfm.matcher) == "sequential"
    if len(names) > size:
        from ..geo.gps import ONE_PLACE, projected, spread_out

        positions = projected(probe.control.fixes)[0]
        if positions and not spread_out(positions):
            log(f"tune: every image's GPS is within {ONE_PLACE:g} m of one place: the sample is chosen by the "
                "images, not by their GPS")
            positions = {}
        if len(positions) != len(names) and not frames:
            neighbours = look.neighbours(ws, images, names, opts.sfm, max(opts.patch, 10), log)
    sample = choose_sample(names, size, opts.patch, positions, neighbours, frames)
    side = long_side(images, names)  # the set's: what the full run reads
    px = min(opts.image_size, side) if opts.image_size and side else (
        opts.image_size or sample_image_size(opts.sfm.max_image_size, side))
    pairs_file = ws.pairs(f"tune-{fingerprint(sample.pairs)}")
    if not pairs_file.exists():
        P.write_pairs(pairs_file, sample.pairs)
    window = (f", features in a centred window of {100 * opts.window:.0f} % of their width and height"
              if opts.window < 1 else "")
    log(f"tune: sample of {len(sample.images)} of {len(names)} images ({sample.how}, {len(sample.patches)} "
        f"patches, {len(sample.pairs)} pairs), read at up to {px} px{window}")
    return Drawn(sample, px, pairs_file, neighbours is not None, side)


def _rounds(runs: "SampleRuns", opts: TuneOptions, sample: Sample,
            size: int) -> tuple[list[dict[str, Any]], list[list[str]]]:
    """The first round, then the refine and detector rounds, each built on
    the order before it; the ranking of every candidate and the names of
    each round's."""
    base = opts.sfm.peak_threshold
    cands = first_round(opts.candidates, opts.methods, opts.pipelines, base)
    for c in cands:  # a folder of the sample's workspace that is a link is refused now, before any work
        runs.runs.variant(c.name).images
    rounds = [[c.name for c in cands]]
    ranked = runs.add(cands)
    answered(ranked, sample)  # before a refine round built on an order that means nothing
    if opts.refine:
        for make in (lambda: second_round(ranked, runs.cands, base), lambda: detector_round(ranked, runs.cands, size)):
            extra = make()
            if extra:
                rounds.append([c.name for c in extra])
                ranked = runs.add(extra)
    return ranked, rounds


def tune(images: str | Path, workspace: str | Path, opts: TuneOptions | None = None,
         log: Callable[[str], None] = default_log, seed: int | None = None) -> dict[str, Any]:
    """Rank the candidates on a sample and write ``WORKSPACE/tune.json``
    (see the module docstring); returns its content."""
    opts = opts or TuneOptions()
    if seed is not None:
        opts = replace(opts, sfm=replace(opts.sfm, seed=seed))
    check_options(opts)
    images, ws = Path(images), Workspace(workspace)
    t0 = time.perf_counter()
    if not images.is_dir():
        raise ExperimentError(f"{images}: not a folder of images")
    refuse_overlap(images, ws.root)  # before the workspace (and its lock) is made
    ws.root.mkdir(parents=True, exist_ok=True)
    full = room_problem(ws.root, MIN_FREE)
    if full:
        raise WorkFailed(f"{ws.root}: {full}")
    try:
        return _tune(images, ws, opts, log, t0)
    except StageError as e:  # a stage of the workspace (the look) that failed
        raise WorkFailed(str(e)) from None


def _tune(images: Path, ws: Workspace, opts: TuneOptions, log: Callable[[str], None], t0: float) -> dict[str, Any]:
    with ws.lock(), SampleRuns(images, ws, opts, log) as runs:  # its processes start while the sample is chosen
        ws.claim()
        # where the sample's reads are kept: a link refused before any work, a killed run's half files removed
        remove_stale_parts(ws.features)
        probe = StageContext.open(images, ws.tune, ExperimentOptions(methods=[], thresholds=[], sfm=opts.sfm), log)
        before = _earlier_answer(ws)
        # tune.json is the answer of the last tune that finished: not of this one until it does
        ws.tune_json.unlink(missing_ok=True)
        drawn = draw_sample(probe, ws, opts, log)
        runs.use(replace(opts, sfm=replace(opts.sfm, max_image_size=drawn.px, window=opts.window)), drawn.sample,
                 drawn.pairs_file)
        ranked, rounds = _rounds(runs, opts, drawn.sample, sample_image_size(opts.sfm.max_image_size, drawn.side))
        warning = near_limit(ranked, round(opts.sfm.max_features * opts.window ** 2))
        if warning:
            log(f"tune: warning: {warning}")
        doc = {
            "tiepoint": __version__, "images": str(images), "version": TUNE_VERSION,
            "choice": {k: ranked[0][k] for k in ("name", "pipeline", "peak_threshold", "detector")},
            "ranking": ranked,
            "sample": {**drawn.sample.todict(), "of": len(probe.names), "image_size": drawn.px,
                       "window": opts.window},
            "rounds": rounds, "seed": opts.sfm.seed, "options": opts.todict(),
            "stage_seconds": {**{k: recorded_seconds(ws.stages().get(k)) for k in ("look", "neighbours")
                                 if drawn.by_appearance}, **runs.seconds},
            "warnings": [warning] if warning else [],
            "predicts": "registered images and sparse 3D points of a full run with the same options; "
                        "not dense points or georeferencing accuracy",
            "ranked_by": TUNE_RANKED_BY,
            "seconds": time.perf_counter() - t0,
        }
        _kept_time(doc, before, runs.ran)
        write_json(ws.tune_json, doc)
    return doc


def _earlier_answer(ws: Workspace) -> dict[str, Any] | None:
    """The tune.json an earlier tune left (None where there is none that reads)."""
    import json

    try:
        doc = json.loads(ws.tune_json.read_text())
        return doc if isinstance(doc, dict) else None
    except (OSError, ValueError, RecursionError):
        return None


def _kept_time(doc: dict[str, Any], before: dict[str, Any] | None, ran: float) -> None:
    """A tune that computed nothing (every sample stage up to date) answers
    with the time of the run that did: its ``seconds`` and ``stage_seconds``
    where it was the same tune (version, options, sample), this run's time
    as ``resume_seconds``."""
    import json

    from ..io.files import strict_json

    now = json.loads(json.dumps(strict_json({k: doc[k] for k in ("version", "options", "rounds", "sample")})))
    same = before is not None and all(_result_options(before.get(k)) == _result_options(now[k]) for k in now)
    time_ = lambda v: is_time(v) and v < 1e9  # a time, not an edit
    if ran == 0.0 and same and time_(before.get("seconds")):
        doc["resume_seconds"] = doc["seconds"]
        doc["seconds"] = float(before["seconds"])
        kept = before.get("stage_seconds")
        if isinstance(kept, dict) and all(isinstance(k, str) and time_(v) for k, v in kept.items()):
            doc["stage_seconds"] = kept
        doc["resumed"] = True


def _result_options(value: Any) -> Any:
    """``value`` without the options that change how fast a tune runs and
    not what it finds (``jobs``, COLMAP's ``threads``: the measures do not
    depend on them), so that ``compare --auto --jobs 1`` after ``tune
    --jobs 2`` keeps the first run's time."""
    if not isinstance(value, dict):
        return value
    out = {k: v for k, v in value.items() if k != "jobs"}
    if isinstance(out.get("sfm"), dict):
        out["sfm"] = {k: v for k, v in out["sfm"].items() if k != "threads"}
    return out


class SampleRuns:
    """The candidates' runs on the sample, through the experiment's own
    stages (resumable, seeded, in parallel processes): each candidate's
    enhancement, its features in the window (:func:`~tiepoint.sfm.reconstruct.extract_window`)
    and the matching of the sample pairs, then its measures
    (:func:`measure`).  No mapping: the measures are the same whichever
    process finishes first, and for every mapping seed."""

    def __init__(self, images: Path, ws: Workspace, opts: TuneOptions, log: Callable[[str], None]):
        self.images, self.ws, self.opts, self.log = images, ws, opts, log
        self.runs = Workspace(ws.tune)  # the sample's own workspace
        self.sample: Sample | None = None
        self.pairs_file: Path | None = None
        self.cands: list[Candidate] = []
        self.rows_: dict[str, dict[str, Any]] = {}  # every candidate's row
        self.done: dict[str, float] = {}  # candidate: its stage seconds
        self.jobs = pool_size(opts.jobs, SAMPLE_TASKS, SAMPLE_MEMORY)
        self.ran = 0.0  # seconds the sample's stages took in this run (0: every one was up to date)
        self.pool: ProcessPoolExecutor | None = None
        self.ctx: StageContext | None = None  # the sample's, once it is known
        #: each enhancement's images on the sample, by the candidate of an earlier round that made them
        self.made: dict[str, str] = {}

    def __enter__(self) -> "SampleRuns":
        if self.jobs > 1:
            self.pool = process_pool(self.jobs, colmap_log=int(pycolmap.logging.minloglevel))
            for _ in range(self.jobs):  # start the processes now (their imports), not when the sample is known
                self.pool.submit(_ready)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)

    @property
    def seconds(self) -> dict[str, float]:
        """Stage seconds of the candidates' runs on the sample (as recorded where resumed)."""
        return {"sample": sum(self.done.values())}

    def use(self, opts: TuneOptions, sample: Sample, pairs_file: Path) -> None:
        """The sample, its pairs and the options its runs take."""
        self.opts, self.sample, self.pairs_file = opts, sample, pairs_file
        eo = ExperimentOptions(names=sample.images, pairs=pairs_file, patches=sample.patches, quality=False,
                               georeference=False, jobs=1, jpeg_quality=opts.jpeg_quality, sfm=opts.sfm, methods=[],
                               thresholds=[])
        self.ctx = StageContext.open(self.images, self.ws.tune, eo, self.log, inside=self.ws.root)

    def _work(self, c: Candidate) -> tuple:
        """A candidate's stages; one whose enhancement an earlier round's
        candidate made reads that one's images (the same bytes: the
        enhancement depends on the pipeline and the JPEG quality alone)
        instead of making them again, and its features are those it would
        have had (tests/test_read_cache.py)."""
        assert self.ctx is not None
        kind, source = c.kind, self.images
        if c.pipeline in self.made:
            kind, source = "sweep", self.runs.variant(self.made[c.pipeline]).images
        return self.ctx, VariantSpec(c.name, kind, source, c.pipeline, c.peak_threshold, dict(c.detector)), \
            SAMPLE_STAGES

    def add(self, cands: list[Candidate]) -> list[dict[str, Any]]:
        """Run ``cands`` on the sample (each once); the ranking of every
        candidate so far (:func:`rank`)."""
        assert self.sample is not None
        new = [c for c in cands if c.name not in self.rows_]
        self.cands += new
        self.log(f"tune: {len(new)} candidate(s) on the sample")
        try:
            if self.pool is None:
                for c in new:
                    self.done[c.name], ran = _sample_stages(*self._work(c))
                    self.ran += ran
            else:
                futures = {c.name: self.pool.submit(_sample_stages, *self._work(c)) for c in new}
                for name, f in futures.items():  # in the candidates' order: the first failure is said
                    self.done[name], ran = f.result()
                    self.ran += ran
        except StageError as e:
            raise WorkFailed(str(e)) from None
        except BrokenProcessPool:
            raise WorkFailed(PROCESS_DIED.replace("the variants", "the sample")) from None
        for c in new:
            self.rows_[c.name] = {**c.todict(), **measure(self.runs, c.name, self.sample)}
            if c.pipeline:
                self.made.setdefault(c.pipeline, c.name)
        # an enhancement that lost the images' metadata would be compared with another camera: refused
        check_cameras([{"name": c.name, "kind": c.kind,
                        "cameras": R.feature_stats(self.runs.variant(c.name).database).cameras}
                       for c in self.cands])
        return rank([dict(self.rows_[c.name]) for c in self.cands])


def _ready() -> None:
    """Nothing: a process of the pool that runs it has started."""


#: the stages of a candidate on the sample
SAMPLE_STAGES = ("enhance", "extract", "match")
#: the most sample tasks at once (a pool is not started larger), and the memory one may take
SAMPLE_TASKS, SAMPLE_MEMORY = 16, 1 << 30


def _sample_stages(ctx: StageContext, spec: VariantSpec, stages: tuple[str, ...]) -> tuple[float, float]:
    """Stages of one candidate on the sample (:func:`~tiepoint.experiment.stages.plan`'s
    steps of ``stages``: an enhance stage only for an enhancement), each
    after the one before; their stage seconds, and the seconds spent on
    them now (0 where all were up to date)."""
    runs = S.run_steps(ctx, spec, S.plan(ctx, spec, only=stages))
    return sum(r.seconds for r in runs.values()), sum(r.ran for r in runs.values())


def full_candidates(doc: dict[str, Any], top: int = 2) -> list[dict[str, Any]]:
    """The full run of ``compare --auto``: the original, the ``top`` best
    candidates, and the best threshold-only candidate as the control (each
    once, by its tune name)."""
    ranked = doc["ranking"]
    by = {r["name"]: r for r in ranked}
    chosen = ["original"] + [r["name"] for r in ranked if r["name"] != "original"][:top]
    control = next((r["name"] for r in ranked if not r["pipeline"] and r["name"] != "original"), None)
    if control and control not in chosen:
        chosen.append(control)
    return [{"name": n, "pipeline": by[n]["pipeline"], "peak_threshold": by[n]["peak_threshold"],
             "detector": by[n].get("detector") or {}} for n in chosen]


def spearman(a: list[str], b: list[str]) -> float:
    """Spearman's rank correlation of two orders of the same names."""
    common = [n for n in a if n in b]
    n = len(common)
    if n < 2:
        return math.nan
    ra = {x: i for i, x in enumerate([x for x in a if x in common])}
    rb = {x: i for i, x in enumerate([x for x in b if x in common])}
    d2 = sum((ra[x] - rb[x]) ** 2 for x in common)
    return 1.0 - 6.0 * d2 / (n * (n * n - 1))


def bore_out(tuned: dict[str, Any], results: dict[str, Any]) -> dict[str, Any]:
    """How a full run bore the tune's ranking out: the variants it ran in
    the tune's order and in the full run's, their rank correlation, and
    where the tune's choice came in the full run."""
    from .results import rank_key

    full = {v["name"]: v for v in results["variants"] if v["kind"] != "reference"}
    tune_order = [r["name"] for r in tuned["ranking"] if r["name"] in full]
    full_order = [v["name"] for v in sorted(full.values(), key=rank_key, reverse=True)]
    choice = tuned["choice"]["name"]
    best = full[full_order[0]]
    out = {"tune_order": tune_order, "full_order": full_order, "spearman": spearman(tune_order, full_order),
           "choice": choice, "best": best["name"], "best_registered": best["registered"],
           "best_points3D": best["points3D"]}
    if choice in full:
        out.update(choice_full_rank=full_order.index(choice) + 1, choice_registered=full[choice]["registered"],
                   choice_points3D=full[choice]["points3D"])
    return out


def full_estimate(ws: Workspace, tuned: dict[str, Any], names: int, cands: list[dict[str, Any]],
                  opts: ExperimentOptions) -> float | None:
    """About how long the full runs of ``cands`` over ``names`` images take
    to enhance, extract and match, at the pace their samples took: the
    enhancement per image as on the sample (it enhanced the whole images),
    the extraction per image over the window's share of the pixels, the
    matching per pair over the window's share of the features (COLMAP's
    CPU matcher searches an index, about linear in the features), for the
    pairs the full run matches; shared by ``opts.jobs`` processes.
    Mapping is not in it (the sample is not mapped).  None where a
    candidate's sample record is missing."""
    s = tuned["sample"]
    w = float(s.get("window", 1.0)) ** 2
    k, pairs = max(len(s["images"]), 1), max(s["pairs"], 1)
    sfm = opts.sfm
    if sfm.matcher == "exhaustive" or (sfm.matcher == "auto" and names <= R.EXHAUSTIVE_UP_TO):
        full_pairs = names * (names - 1) / 2
    else:
        full_pairs = names * (sfm.sequential_overlap if sfm.matcher == "sequential" else sfm.neighbours)
    runs = Workspace(ws.tune)
    made = {}  # each enhancement's seconds on the sample, by the candidate that made its images
    for r in tuned.get("ranking", []):
        if isinstance(r, dict) and isinstance(r.get("pipeline"), str) and r["pipeline"] not in made:
            enh = runs.variant(str(r.get("name"))).stages().get("enhance")
            if isinstance(enh, dict):
                made[r["pipeline"]] = recorded_seconds(enh)
    total = 0.0
    for c in cands:
        st = runs.variant(c["name"]).stages()
        if not all(isinstance(st.get(k_), dict) and recorded_seconds(st[k_]) == st[k_].get("seconds")
                   for k_ in ("extract", "match")):
            return None  # a record edited by hand, or of another kind: no estimate rather than a wrong one
        secs = {k_: recorded_seconds(st.get(k_)) for k_ in ("enhance", "extract", "match")}
        if "enhance" not in st and c.get("pipeline"):  # it read the images an earlier candidate made
            secs["enhance"] = made.get(c["pipeline"], 0.0)
        # the whole images are read and shrunk whatever the window: the reads it made, and those it took
        # kept, at what they cost when made (:class:`~tiepoint.sfm.reconstruct.ReadCache`)
        reads = min(_seconds(st["extract"].get("reads")), secs["extract"])
        kept = _seconds(st["extract"].get("kept_reads"))
        total += (secs["enhance"] / k * names + (secs["extract"] - reads) / k / w * names
                  + (reads + kept) / k * names + secs["match"] / pairs / w * full_pairs)
    return total / pool_size(opts.jobs, len(cands))


def _seconds(x: Any) -> float:
    """A recorded number of seconds, 0 where it is missing or not one."""
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and 0 <= x < 1e9 else 0.0


def auto_compare(images: str | Path, workspace: str | Path, opts: ExperimentOptions, tune_opts: TuneOptions,
                 top: int = 2, command: str = "", log: Callable[[str], None] = default_log) -> dict[str, Any]:
    """``compare --auto``: ``tune``, then the full experiment of the original,
    the ``top`` candidates and the control only; ``results.json`` gains the
    tune's document (``"tune"``) and how the full runs bore it out
    (``"tune_check"``)."""
    ws = Workspace(workspace)
    ws.root.mkdir(parents=True, exist_ok=True)
    with ws.lock():
        tuned = tune(images, ws.root, replace(tune_opts, top=top), log)
        full = replace(opts, candidates=full_candidates(tuned, top), methods=[], pipelines={}, thresholds=[])
        log(f"tune chose {tuned['choice']['name']}; full runs: {', '.join(c['name'] for c in full.candidates)}")
        eta = full_estimate(ws, tuned, tuned["sample"]["of"], full.candidates, full)
        if eta is not None:
            log(f"compare --auto: tune took {duration(tuned['seconds'])}; the full runs of {len(full.candidates)} "
                f"variants over {tuned['sample']['of']} images: about {duration(eta)} to enhance, extract and match "
                f"at the sample's pace, then {full.repeats} mapping(s) each")

        def annotate(doc: dict[str, Any]) -> None:
            doc["tune"] = tuned
            doc["tune_check"] = bore_out(tuned, doc)

        return Experiment(images, ws.root, full, log).run(command=command, annotate=annotate)
