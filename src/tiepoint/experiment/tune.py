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
3. **Score.** Every candidate is reconstructed on the sample with the full
   run's own options (extraction, matching of the sample pairs, mapping),
   except that its features are taken at half the size the full run reads
   the images at (:func:`sample_image_size`), through
   the experiment's stages, in parallel, resumable.  A candidate
   that registers less than half the images the best one registers in
   the sample loses (:func:`rank`); the rest are ranked by the features
   they detect in the sample images (keypoints per image), which predicted
   the full run's 3D points better, and far more steadily from seed to
   seed, than anything the sample's small models give (docs/tune.md).
   Only that gate needs the matching and mapping, so they are run only
   for the candidates that could change the places that matter
   (:func:`to_map`, :class:`SampleRuns`): on 70 stored tunes of the
   validation, 4 or 5 of 11 to 13, with the same places as mapping all.
4. **Refine.** The best two enhancements are tried again with the best
   lowered threshold of the sweep and with their parameter neighbours
   (CLAHE's clip, the proposed method without its bilateral filter, AMCE's
   other order), and everything is ranked together.

What the score predicts is the sparse result of the full run with the same
options: registered images and 3D points.  It does not predict dense
points (on the built-in survey the enhancements lose dense points while
they win sparse ones), nor georeferencing accuracy.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pycolmap

from .. import __version__
from ..io.files import fingerprint, room_problem, write_json
from ..methods.registry import Range
from ..options import option
from ..io.images import long_side
from ..methods import METHODS, resolve
from ..runtime import pool_size, process_pool
from ..sfm import pairs as P
from ..sfm import reconstruct as R
from ..sfm.ledger import StageError
from . import look
from . import stages as S
from .compare import Experiment, check_cameras
from .context import StageContext, log as default_log, refuse_overlap
from .options import PROCESS_DIED, ExperimentError, ExperimentOptions, VariantSpec, WorkFailed, reserved
from .results import TUNE_GATE
from .workspace import Workspace

SWEEP = (0.004, 0.002, 0.001)
#: the mapping seeds of compare --auto's finalists (the choice, the control, the original) unless --repeats says
AUTO_REPEATS = 3
#: the least free room a tune or a compare starts with (their databases and models alone take tens of MB)
MIN_FREE = 256 << 20
TUNE_VERSION = 6  # bump when the sample or the score would change
#: the smallest size (longest side, px) the sample's features are taken at by default
SAMPLE_IMAGE_FLOOR = 256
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


def second_round(ranked: list[dict[str, Any]], have: list[Candidate], base: float) -> list[Candidate]:
    """The best two enhancements with the best lowered threshold of the
    sweep (where a lowered threshold beat the original), and their
    parameter neighbours."""
    enhanced = [r for r in ranked if r["pipeline"] and r["peak_threshold"] == base][:2]
    sweep = [r for r in ranked if not r["pipeline"]]
    best_t = sweep[0]["peak_threshold"] if sweep and sweep[0]["peak_threshold"] < base else None
    out = []
    for r in enhanced:
        if best_t is not None:
            out.append(Candidate(f"{r['name']}+sift-{best_t:g}", r["pipeline"], best_t))
        for name, text in NEIGHBOURS.get(r["name"], []):
            out.append(Candidate(name, str(resolve(text)), base))
    known = {c.key for c in have}
    names = {c.name for c in have}
    return [c for c in _unique(out) if c.key not in known and c.name not in names]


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
    """The longest side (px) the sample's features are taken at by default:
    half the size the full run reads the images at (``max_image_size``, or
    the images' own longest ``side`` where that is smaller: COLMAP only ever
    shrinks), but not below :data:`SAMPLE_IMAGE_FLOOR` nor above the full
    run's own size.  Measured on nine sets (docs/tune.md, "Goals"): copr
    (4272 px images, 800 px runs) at 400 px, lom (500 px) at 256 px and the
    demo survey (640 px) at 320 px, where it cut the cost of ``tune`` to
    0.3 to 0.7 of a sample at the full run's size, with the same
    registration and about the same share of the best full variant's
    points."""
    full = min(max_image_size, side) if side else max_image_size
    return min(full, max(SAMPLE_IMAGE_FLOOR, full // 2))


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


def measure(ws: Workspace, name: str, seed: int, sample: Sample, mapped: bool = True) -> dict[str, Any]:
    """A candidate's measures on the sample: keypoints per sample image
    (:func:`sample_keypoints`), and where its sample was ``mapped``,
    distinct images registered in any model, 3D points and tie points of
    all models, the share of sample pairs with a verified geometry and the
    inliers per verified pair (None where it was not)."""
    v = ws.variant(name)
    f = R.feature_stats(v.database)
    out: dict[str, Any] = {"keypoints": sample_keypoints(f.keypoints_per_image, sample.images), "mapped": mapped}
    if not mapped:
        return {**dict.fromkeys(UNMAPPED), **out}
    models = R.load_models(v.sparse(seed))
    registered = {m.image(i).name for m in models for i in m.reg_image_ids()}
    points = sum(m.num_points3D() for m in models)
    obs = sum(m.compute_num_observations() for m in models)
    return {"registered": len(registered), "points3D": int(points), "observations": int(obs),
            "models": len(models), "verified_pairs": f.verified_pairs,
            "verified_share": f.verified_pairs / max(len(sample.pairs), 1),
            "inliers_per_pair": f.matches / max(f.verified_pairs, 1), **out}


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


#: the measures only a mapping of the sample gives (None in the row of a candidate not mapped)
UNMAPPED = ("registered", "points3D", "observations", "models", "verified_pairs", "verified_share",
            "inliers_per_pair")


def sample_keypoints(per_image: dict[str, int], images: list[str]) -> float:
    """The score's measure: keypoints per sample image, over every image of
    the sample, so that an image a candidate lost (not enhanced, not
    extracted) counts as none found rather than leaving the mean to the
    images that worked."""
    return sum(per_image.get(n, 0) for n in images) / max(len(images), 1)


GATE = TUNE_GATE  # a candidate must register this share of the images the best one registers in the sample


def rank(rows: list[dict[str, Any]], images: int | None = None) -> list[dict[str, Any]]:
    """Rows best first: the candidates that register at least :data:`GATE`
    of the most images any candidate registers in the sample, by
    ``keypoints`` (the mean features detected per sample image), then the
    rest the same way; equal keypoints go by ``observations`` (tie points
    of the sample models), then the candidates' order.  Each row gets
    ``passes`` (the gate) and its ``score``, ``(passes + strength) / 2``
    with ``strength`` its keypoints over the most any candidate detects,
    which orders the same way in one number in [0, 1].  A row whose sample
    was not mapped (``registered`` None: :func:`to_map` found it could not
    change the places that matter) has neither, and is ranked as if it
    passed: by its keypoints, among those that do.  So has, given the
    sample's ``images``, a mapped row whose pass would hang on what the
    rows not mapped register (:func:`gate_status`).

    Why keypoints, behind a gate of half (docs/tune.md, "Why this score"):
    a sample's models are noisy (the same 14 images gave one candidate
    4,641 tie points with one mapping seed and 3,663 with another, and a
    candidate that registered 10 of 14 sample images with one seed
    registered 14 with another and every image in full), while the
    features a preparation finds are a property of the images, the same
    for every seed where the sample is, and they carry over to the full
    block.  Every candidate run of the validation that registered half
    the sample images the best one did registered at least 97 % of what
    the best full variant registered.  With keypoints times tie points
    behind 80 % (TUNE_VERSION 2 to 4) the seeds agreed on 3 of 9 sets;
    with this rule on all 9 and on two held out, the pick within 95 % of
    the best full variant's points on 8 of the 9 and on one of the two
    (where features near the extraction's limit, :func:`near_limit`,
    separate the candidates little)."""
    best = max((r["registered"] for r in rows if r.get("registered") is not None), default=0)
    strength = [float(r["keypoints"]) for r in rows]
    top = max(strength, default=0)
    for r, x in zip(rows, strength):
        if r.get("registered") is None:
            r["passes"] = r["score"] = None
            continue
        r["passes"] = bool(r["registered"] >= GATE * best)
        r["score"] = (int(r["passes"]) + (x / top if top else 0.0)) / 2
    if images is not None:
        for r, status in zip(rows, gate_status(rows, images)):
            if status is None and r.get("registered") is not None:
                r["passes"] = r["score"] = None
    order = sorted(range(len(rows)), key=lambda i: (rows[i]["passes"] is False, -strength[i],
                                                    -(rows[i].get("observations") or 0), i))
    return [rows[i] for i in order]


# --------------------------------------------------- what must be mapped

#: a need of the ranking: its first ``k`` places among the rows ``accepts`` admits
Need = tuple[Callable[[dict[str, Any]], bool], int]


def gate_status(rows: list[dict[str, Any]], images: int) -> list[bool | None]:
    """Whether each row passes :func:`rank`'s gate whatever the rows not
    yet mapped (``registered`` None) will register: True where it registers
    at least :data:`GATE` of the sample's ``images`` (no row can register
    more) and at least 3 (:func:`answered`), False where it registers less
    than :data:`GATE` of the most a mapped row registers, None where that
    is not known yet, and for every row not mapped.  With every row mapped
    each is True or False, as :func:`rank` decides."""
    done = [r["registered"] for r in rows if r.get("registered") is not None]
    known = max(done, default=0)
    complete = len(done) == len(rows)
    upper = known if complete else images
    out: list[bool | None] = []
    for r in rows:
        reg = r.get("registered")
        if reg is None:
            out.append(None)
        elif reg >= GATE * upper and (complete or reg >= 3):
            out.append(True)
        elif reg < GATE * known:
            out.append(False)
        else:
            out.append(None)
    return out


def to_map(rows: list[dict[str, Any]], images: int, needs: list[Need]) -> list[int]:
    """The rows (their indices, by keypoints) whose sample must be mapped
    before the places ``needs`` name are those :func:`rank` would give with
    every row mapped; empty once they are.

    :func:`rank` orders the rows that pass its gate by keypoints, which
    every row has from its features alone; only the gate needs a mapping.
    So each need walks its rows by keypoints: a row that surely passes
    (:func:`gate_status`) takes the next place, one that surely fails is
    passed over, and at the first whose fate is open the walk stops: that
    row is to be mapped, or where it was mapped and its fate hangs on what
    the others register, the next unmapped row by keypoints.  Rows with
    equal keypoints are decided together (:func:`rank` breaks their tie by
    tie points).  So a row is mapped only when a place waits on its fate,
    or on what the rows not yet mapped register."""
    status = gate_status(rows, images)
    order = sorted(range(len(rows)), key=lambda i: (-float(rows[i]["keypoints"]), i))
    unmapped = [i for i in order if rows[i].get("registered") is None]
    want: list[int] = []
    for accepts, k in needs:
        walk = [i for i in order if accepts(rows[i])]
        found = 0
        for i in walk:
            if found >= k:
                break
            tied = [j for j in walk if float(rows[j]["keypoints"]) == float(rows[i]["keypoints"])]
            open_ = [j for j in tied if status[j] is None]
            if open_:
                nxt = open_[0] if rows[open_[0]].get("registered") is None else unmapped[0]
                if nxt not in want:
                    want.append(nxt)
                break
            found += int(bool(status[i]))
    return sorted(want, key=order.index)


def needs(top: int) -> list[Need]:
    """The places of the final ranking that matter: the first (the
    choice), the first ``top`` besides the original and the best lowered
    threshold (what ``compare --auto`` runs in full, :func:`full_candidates`)."""
    return [(lambda r: True, 1), (lambda r: r["name"] != "original", top),
            (lambda r: not r["pipeline"] and r["name"] != "original", 1)]


def refine_needs(base: float) -> list[Need]:
    """The places of the first round that the refine round is built on
    (:func:`second_round`): the best two enhancements at the ``base``
    threshold and the best of the sweep (the original's threshold
    included), and the first place (:func:`answered`)."""
    return [(lambda r: True, 1), (lambda r: bool(r["pipeline"]) and r["peak_threshold"] == base, 2),
            (lambda r: not r["pipeline"], 1)]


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
    """Refuse a ranking that says nothing: where no candidate reconstructed
    even three images of the sample, every score is zero and the order is
    only the candidates' order, so there is no choice to report."""
    best = max((r["registered"] for r in ranked if r.get("registered") is not None), default=0)
    if best < 3:
        raise NoAnswer(f"no candidate reconstructed the sample (at best {best} of its {len(sample.images)} images "
                        f"registered), so the ranking would mean nothing; check that the images overlap, or try "
                        f"a larger --sample or --sample-image-size (the sample runs are kept and resume)")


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
    #: longest side (px) of the sample's features; 0: sample_image_size(...)
    image_size: int = option(0, "longest side of the sample's features, 0: half the size the full run reads the "
                             "images at (the smaller of --max-image-size and their own), at least 256 or that size",
                             flag="--sample-image-size", metavar="PX", valid=Range(0))
    refine: bool = option(True, "skip the second round (the best enhancements with a lowered threshold and their "
                          "parameter neighbours)", off="--no-refine")  # the second round
    #: places of the ranking besides the original settled exactly (compare --auto: its --top)
    top: int = option(2, "candidates besides the original whose places are settled exactly (compare --auto: "
                      "reconstructed in full): the sample is mapped only for the candidates that could change them, "
                      "the choice or the best lowered threshold", valid=Range(1, 1000))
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
    if opts.image_size and not SAMPLE_IMAGE_MIN <= opts.image_size <= opts.sfm.max_image_size:
        raise TuneError(f"the sample image size must be 0 (automatic) or from {SAMPLE_IMAGE_MIN} px to the "
                        f"full run's --max-image-size ({opts.sfm.max_image_size}), not {opts.image_size}")


@dataclass
class Drawn:
    """The sample a tune drew: the images and pairs, the size its features
    are taken at (``px``), the pairs file, whether the appearance
    neighbours chose it, and the sample images' longest side."""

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
    side = long_side(images, sample.images)
    px = opts.image_size or sample_image_size(opts.sfm.max_image_size, side)
    pairs_file = ws.pairs(f"tune-{fingerprint(sample.pairs)}")
    if not pairs_file.exists():
        P.write_pairs(pairs_file, sample.pairs)
    log(f"tune: sample of {len(sample.images)} of {len(names)} images ({sample.how}, {len(sample.patches)} "
        f"patches, {len(sample.pairs)} pairs), features at up to {px} px")
    return Drawn(sample, px, pairs_file, neighbours is not None, side)


def _rounds(runs: "SampleRuns", opts: TuneOptions, sample: Sample) -> tuple[list[dict[str, Any]], list[list[str]]]:
    """The first round, then the refine round built on its order; the
    ranking of every candidate and the names of each round's."""
    base = opts.sfm.peak_threshold
    cands = first_round(opts.candidates, opts.methods, opts.pipelines, base)
    for c in cands:  # a folder of the sample's workspace that is a link is refused now, before any work
        runs.runs.variant(c.name).images
    rounds = [[c.name for c in cands]]
    runs.add(cands)
    # the refine round as it will be if the first round's best pass the gate: its features are extracted
    # on any process the mappings leave free
    ahead = second_round(rank(runs.rows()), cands, base) if opts.refine else []
    ranked = runs.settle(refine_needs(base) if opts.refine else needs(opts.top), ahead)
    answered(ranked, sample)  # before a refine round built on an order that means nothing (more
    # candidates can only raise the best registration, so once is enough)
    if opts.refine:
        extra = second_round(ranked, cands, base)
        if extra:
            rounds.append([c.name for c in extra])
            runs.add(extra)
        ranked = runs.settle(needs(opts.top))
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
        probe = StageContext.open(images, ws.tune, ExperimentOptions(methods=[], thresholds=[], sfm=opts.sfm), log)
        before = _earlier_answer(ws)
        # tune.json is the answer of the last tune that finished: not of this one until it does
        ws.tune_json.unlink(missing_ok=True)
        drawn = draw_sample(probe, ws, opts, log)
        runs.use(replace(opts, sfm=replace(opts.sfm, max_image_size=drawn.px)), drawn.sample, drawn.pairs_file)
        ranked, rounds = _rounds(runs, opts, drawn.sample)
        unmapped = [r["name"] for r in ranked if not r["mapped"]]
        log(f"tune: {len(ranked) - len(unmapped)} of {len(ranked)} candidates mapped on the sample"
            + (f"; not {', '.join(unmapped)}: they could not change the choice, the next {opts.top} or the "
               "control" if unmapped else ""))
        warning = near_limit(ranked, opts.sfm.max_features)
        if warning:
            log(f"tune: warning: {warning}")
        doc = {
            "tiepoint": __version__, "images": str(images), "version": TUNE_VERSION,
            "choice": {k: ranked[0][k] for k in ("name", "pipeline", "peak_threshold", "detector")},
            "ranking": ranked,
            "sample": {**drawn.sample.todict(), "of": len(probe.names), "image_size": drawn.px},
            "rounds": rounds, "seed": opts.sfm.seed, "options": opts.todict(),
            "stage_seconds": {**{k: float(ws.stages().get(k, {}).get("seconds", 0.0)) for k in ("look", "neighbours")
                                 if drawn.by_appearance}, **runs.seconds},
            "warnings": [warning] if warning else [],
            "predicts": "registered images and sparse 3D points of a full run with the same options; "
                        "not dense points or georeferencing accuracy",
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
    except (OSError, ValueError):
        return None


def _kept_time(doc: dict[str, Any], before: dict[str, Any] | None, ran: float) -> None:
    """A tune that computed nothing (every sample stage up to date) answers
    with the time of the run that did: its ``seconds`` and ``stage_seconds``
    where it was the same tune (version, options, sample), this run's time
    as ``resume_seconds``."""
    import json

    from ..io.files import strict_json

    now = json.loads(json.dumps(strict_json({k: doc[k] for k in ("version", "options", "rounds", "sample")})))
    same = before is not None and all(before.get(k) == now[k] for k in now)
    if ran == 0.0 and same and isinstance(before.get("seconds"), (int, float)):
        doc["resume_seconds"] = doc["seconds"]
        doc["seconds"] = float(before["seconds"])
        if isinstance(before.get("stage_seconds"), dict):
            doc["stage_seconds"] = before["stage_seconds"]
        doc["resumed"] = True


class SampleRuns:
    """The candidates' runs on the sample, through the experiment's own
    stages (resumable, seeded, in parallel processes): the features of
    every candidate (its enhancement, then extraction), and the matching
    and mapping only of those :func:`to_map` asks for.

    Mappings are taken as if one at a time, in the order :func:`to_map`
    asks for them, so the ranking depends neither on how many processes
    run nor on which finishes first: the first candidate asked for is
    waited for, and the processes it leaves free map the next ones asked
    for or extract the features of the refine round expected (``spare``
    work, started only on a free process).  A mapping done ahead counts
    once that order reaches it, never before; one it never reaches cost
    time, not a different answer."""

    def __init__(self, images: Path, ws: Workspace, opts: TuneOptions, log: Callable[[str], None]):
        self.images, self.ws, self.opts, self.log = images, ws, opts, log
        self.runs = Workspace(ws.tune)  # the sample's own workspace
        self.sample: Sample | None = None
        self.pairs_file: Path | None = None
        self.cands: list[Candidate] = []
        self.features: dict[str, dict[str, Any]] = {}  # every candidate's row before any mapping
        self.mapped: list[str] = []  # the candidates the ranking has taken a mapping of, in that order
        self.measured: dict[str, dict[str, Any]] = {}  # their measures
        self.done: dict[tuple[str, str], float] = {}  # (candidate, "features" or "mapping"): its stage seconds
        self.flight: dict[tuple[str, str], Any] = {}  # the same, running
        self.failed: dict[tuple[str, str], StageError] = {}  # the same, failed (spare work: kept until needed)
        self.known: dict[str, Candidate] = {}  # every candidate work was started for
        self.jobs = pool_size(opts.jobs, SAMPLE_TASKS, SAMPLE_MEMORY)
        self.ran = 0.0  # seconds the sample's stages took in this run (0: every one was up to date)
        self.pool: ProcessPoolExecutor | None = None
        self.ctx: StageContext | None = None  # the sample's, once it is known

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
        """Stage seconds of the features and of the mappings this tune ran
        or took from disk (as recorded where resumed)."""
        return {what: sum(v for (_, w), v in self.done.items() if w == what) for what in ("features", "mapping")}

    def use(self, opts: TuneOptions, sample: Sample, pairs_file: Path) -> None:
        """The sample, its pairs and the options its runs take."""
        self.opts, self.sample, self.pairs_file = opts, sample, pairs_file
        eo = ExperimentOptions(names=sample.images, pairs=pairs_file, patches=sample.patches, quality=False,
                               georeference=False, jobs=1, jpeg_quality=opts.jpeg_quality, sfm=opts.sfm, methods=[],
                               thresholds=[])
        self.ctx = StageContext.open(self.images, self.ws.tune, eo, self.log, inside=self.ws.root)

    def _work(self, task: tuple[str, str]) -> tuple:
        assert self.ctx is not None
        c = self.known[task[0]]
        spec = VariantSpec(c.name, c.kind, self.images, c.pipeline, c.peak_threshold, dict(c.detector))
        return self.ctx, spec, FEATURES if task[1] == "features" else MAPPING

    def _ensure(self, needed: list[tuple[str, str]], spare: list[tuple[str, str]] = ()) -> None:
        """Until every ``needed`` task is done: start the needed ones, then
        ``spare`` ones, on the free processes (a mapping once its features
        are done; without processes, the needed ones one by one here)."""
        while True:
            missing = [t for t in needed if t not in self.done]
            if not missing:
                return
            for t in missing:
                if t in self.failed:
                    raise WorkFailed(str(self.failed[t]))
            ready = [t for t in missing + (list(spare) if self.pool is not None else [])
                     if t not in self.done and t not in self.flight and t not in self.failed
                     and (t[1] == "features" or (t[0], "features") in self.done)]
            if self.pool is None:
                if not ready:
                    raise RuntimeError(f"tune: {missing[0]} cannot start")  # a mapping asked before its features
                self.done[ready[0]], ran = self._finish(lambda: _sample_stages(*self._work(ready[0])))
                self.ran += ran
                continue
            try:
                for t in ready[:self.jobs - len(self.flight)]:
                    self.flight[t] = self.pool.submit(_sample_stages, *self._work(t))
                if not self.flight:
                    raise RuntimeError(f"tune: {missing[0]} cannot start")
                finished, _ = wait(list(self.flight.values()), return_when=FIRST_COMPLETED)
                for t, f in list(self.flight.items()):
                    if f in finished:
                        del self.flight[t]
                        try:
                            self.done[t], ran = f.result()
                            self.ran += ran
                        except StageError as e:  # raised when, and only if, the ranking needs the task
                            self.failed[t] = e
            except BrokenProcessPool:
                raise WorkFailed(PROCESS_DIED.replace("the variants", "the sample")) from None

    @staticmethod
    def _finish(result: Callable[[], float]) -> float:
        try:
            return result()
        except StageError as e:
            raise WorkFailed(str(e)) from None

    def add(self, cands: list[Candidate]) -> None:
        """The features of ``cands`` on the sample (each once)."""
        assert self.sample is not None
        new = [c for c in cands if c.name not in self.features]
        for c in new:
            if self.known.get(c.name, c) != c:  # ahead under this name, but another candidate: done again
                self.done.pop((c.name, "features"), None)
            self.known[c.name] = c
        self.cands += new
        self.log(f"tune: features of {len(new)} candidate(s) on the sample")
        self._ensure([(c.name, "features") for c in new])
        for c in new:
            self.features[c.name] = {**c.todict(), **measure(self.runs, c.name, self.opts.sfm.seed, self.sample,
                                                             mapped=False)}
        # an enhancement that lost the images' metadata would be compared with another camera: refused
        check_cameras([{"name": c.name, "kind": c.kind,
                        "cameras": R.feature_stats(self.runs.variant(c.name).database).cameras}
                       for c in self.cands])

    def rows(self) -> list[dict[str, Any]]:
        """Every candidate's row, with the measures of the mappings taken."""
        assert self.sample is not None
        for n in self.mapped:
            if n not in self.measured:
                self.measured[n] = measure(self.runs, n, self.opts.sfm.seed, self.sample)
        return [{**self.features[c.name], **self.measured.get(c.name, {})} for c in self.cands]

    def settle(self, wanted: list[Need], ahead: list[Candidate] = ()) -> list[dict[str, Any]]:
        """Map what the places ``wanted`` need (:func:`to_map`), with the
        features of the candidates ``ahead`` as spare work; the ranking."""
        assert self.sample is not None
        images = len(self.sample.images)
        self.known.update({c.name: c for c in ahead if c.name not in self.known})
        while True:
            rows = self.rows()
            ask = [self.cands[i].name for i in to_map(rows, images, wanted)]
            if not ask:
                return rank(rows, images)
            if (ask[0], "mapping") not in self.done:
                self.log(f"tune: mapping the sample of {ask[0]}")
                self._ensure([(ask[0], "mapping")], [(n, "mapping") for n in ask[1:]]
                             + [(c.name, "features") for c in ahead])
            self.mapped.append(ask[0])


def _ready() -> None:
    """Nothing: a process of the pool that runs it has started."""


#: the stages of a candidate's features on the sample, and of its mapping (its extraction only read back)
FEATURES, MAPPING = ("enhance", "extract"), ("extract", "match", "map")
#: the most sample tasks at once (a pool is not started larger), and the memory one may take
SAMPLE_TASKS, SAMPLE_MEMORY = 16, 1 << 30


def _sample_stages(ctx: StageContext, spec: VariantSpec, stages: tuple[str, ...]) -> tuple[float, float]:
    """Stages of one candidate on the sample (:func:`~tiepoint.experiment.stages.plan`'s
    steps of ``stages``: an enhance stage only for an enhancement), each
    after the one before; their stage seconds (the extraction's counted
    only where it is not just the record that matching starts from), and
    the seconds spent on them now (0 where all were up to date)."""
    runs = S.run_steps(ctx, spec, S.plan(ctx, spec, only=stages))
    return (sum(r.seconds for k, r in runs.items() if not (k == "extract" and "match" in stages)),
            sum(r.ran for r in runs.values()))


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

        def annotate(doc: dict[str, Any]) -> None:
            doc["tune"] = tuned
            doc["tune_check"] = bore_out(tuned, doc)

        return Experiment(images, ws.root, full, log).run(command=command, annotate=annotate)
