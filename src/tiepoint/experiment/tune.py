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
   each seed (evenly spaced in name order) with its most similar images.
   The pairs to match are the pairs inside each patch.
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
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pycolmap

from .. import __version__
from ..io.images import list_images, long_side
from ..methods import METHODS, resolve
from ..sfm import pairs as P
from ..sfm import reconstruct as R
from ..sfm.workspace import Workspace, fingerprint, write_json
from . import stages as S
from .compare import Experiment, ExperimentError, ExperimentOptions, WorkFailed, _log
from .results import TUNE_GATE

SWEEP = (0.004, 0.002, 0.001)
TUNE_VERSION = 5  # bump when the sample or the score would change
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

    def todict(self) -> dict[str, Any]:
        return asdict(self)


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
        if any(c.name == name for c in out):
            raise ValueError(f"pipeline name {name!r} is taken")
        out.append(Candidate(name, str(resolve(text)), base))
    return _unique(out)


def _unique(cands: list[Candidate]) -> list[Candidate]:
    """The first of candidates that would give the same images and features."""
    seen, out = set(), []
    for c in cands:
        if (c.pipeline, c.peak_threshold) not in seen:
            seen.add((c.pipeline, c.peak_threshold))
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
    known = {(c.pipeline, c.peak_threshold) for c in have}
    names = {c.name for c in have}
    return [c for c in _unique(out) if (c.pipeline, c.peak_threshold) not in known and c.name not in names]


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


def choose_sample(names: list[str], size: int, patch: int, positions: dict[str, np.ndarray] | None = None,
                  neighbours: dict[tuple[str, str], int] | None = None, frames: bool = False) -> Sample:
    """Patches of ``patch`` overlapping images until the sample holds
    ``size`` images (see the module docstring); deterministic."""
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
        return Sample("gps", patches, _patch_pairs(patches))
    if frames or neighbours is None:
        order = P.frame_order(names)
        starts = np.linspace(0, len(order) - patch, count).round().astype(int) if len(order) > patch else [0]
        patches = [order[s:s + patch] for s in sorted(set(starts))]
        return Sample("frames", patches, _patch_pairs(patches))
    k = 0
    while not full() and k < len(names):
        seed = names[int(round((k + 0.5) * len(names) / count)) % len(names)] if k < count else \
            next(n for n in names if all(n not in p for p in patches))
        patches.append([seed] + [m for m, _ in P.ranked_neighbours(neighbours, seed, patch - 1)])
        k += 1
    return Sample("appearance", patches, _patch_pairs(patches))


# ------------------------------------------------------------------- score


def measure(exp: Experiment, name: str, seed: int, sample: Sample) -> dict[str, Any]:
    """A candidate's measures on the sample: distinct images registered in
    any model, 3D points and tie points of all models, the share of sample
    pairs with a verified geometry, inliers per verified pair, keypoints
    per sample image (:func:`sample_keypoints`)."""
    v = exp.ws.variant(name)
    models = R.load_models(v.sparse(seed))
    registered = {m.image(i).name for m in models for i in m.reg_image_ids()}
    points = sum(m.num_points3D() for m in models)
    obs = sum(m.compute_num_observations() for m in models)
    f = R.feature_stats(v.database)
    return {"registered": len(registered), "points3D": int(points), "observations": int(obs),
            "models": len(models), "verified_pairs": f.verified_pairs,
            "verified_share": f.verified_pairs / max(len(sample.pairs), 1),
            "inliers_per_pair": f.matches / max(f.verified_pairs, 1),
            "keypoints": sample_keypoints(f.keypoints_per_image, sample.images)}


def sample_keypoints(per_image: dict[str, int], images: list[str]) -> float:
    """The score's measure: keypoints per sample image, over every image of
    the sample, so that an image a candidate lost (not enhanced, not
    extracted) counts as none found rather than leaving the mean to the
    images that worked."""
    return sum(per_image.get(n, 0) for n in images) / max(len(images), 1)


GATE = TUNE_GATE  # a candidate must register this share of the images the best one registers in the sample


def rank(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows best first: the candidates that register at least :data:`GATE`
    of the most images any candidate registers in the sample, by
    ``keypoints`` (the mean features detected per sample image), then the
    rest the same way; equal keypoints go by ``observations`` (tie points
    of the sample models), then the candidates' order.  Each row gets
    ``passes`` (the gate) and its ``score``, ``(passes + strength) / 2``
    with ``strength`` its keypoints over the most any candidate detects,
    which orders the same way in one number in [0, 1].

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
    best = max((r["registered"] for r in rows), default=0)
    strength = [float(r["keypoints"]) for r in rows]
    top = max(strength, default=0)
    for r, x in zip(rows, strength):
        r["passes"] = bool(r["registered"] >= GATE * best)
        r["score"] = (int(r["passes"]) + (x / top if top else 0.0)) / 2
    order = sorted(range(len(rows)), key=lambda i: (not rows[i]["passes"], -strength[i],
                                                    -rows[i].get("observations", 0), i))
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
    """Refuse a ranking that says nothing: where no candidate reconstructed
    even three images of the sample, every score is zero and the order is
    only the candidates' order, so there is no choice to report."""
    best = max((r["registered"] for r in ranked), default=0)
    if best < 3:
        raise NoAnswer(f"no candidate reconstructed the sample (at best {best} of its {len(sample.images)} images "
                        f"registered), so the ranking would mean nothing; check that the images overlap, or try "
                        f"a larger --sample or --sample-image-size (the sample runs are kept and resume)")


# -------------------------------------------------------------------- tune


@dataclass
class TuneOptions:
    candidates: str = "default"  # or "wide"
    methods: list[str] | None = None  # None: every registry method
    pipelines: dict[str, str] = field(default_factory=dict)
    sample: int = 0  # images in the sample (0: a quarter of the set, 12 to 24)
    patch: int = 8  # images per patch
    image_size: int = 0  # longest side (px) of the sample's features; 0: sample_image_size(...)
    refine: bool = True  # the second round
    jobs: int = 0
    jpeg_quality: int = 95
    sfm: R.SfmOptions = field(default_factory=R.SfmOptions)

    def todict(self) -> dict[str, Any]:
        d = asdict(self)
        d["sfm"] = self.sfm.todict()
        return d


def tune(images: str | Path, workspace: str | Path, opts: TuneOptions | None = None,
         log: Callable[[str], None] = _log, seed: int | None = None) -> dict[str, Any]:
    """Rank the candidates on a sample and write ``WORKSPACE/tune.json``
    (see the module docstring); returns its content."""
    opts = opts or TuneOptions()
    if seed is not None:
        opts = replace(opts, sfm=replace(opts.sfm, seed=seed))
    images, ws = Path(images), Workspace(workspace)
    t0 = time.perf_counter()
    ws.root.mkdir(parents=True, exist_ok=True)
    with ws.lock():
        probe = Experiment(images, ws.tune, ExperimentOptions(methods=[], thresholds=[], sfm=opts.sfm), log)
        names = probe.names
        base = opts.sfm.peak_threshold
        size = opts.sample or sample_size(len(names))
        if size < 3 or opts.patch < 3:
            raise TuneError("the sample needs at least 3 images and patches of at least 3")
        if opts.image_size and not SAMPLE_IMAGE_MIN <= opts.image_size <= opts.sfm.max_image_size:
            raise TuneError(f"the sample image size must be 0 (automatic) or from {SAMPLE_IMAGE_MIN} px to the "
                            f"full run's --max-image-size ({opts.sfm.max_image_size}), not {opts.image_size}")
        # tune.json is the answer of the last tune that finished: not of this one until it does
        ws.tune_json.unlink(missing_ok=True)
        positions: dict[str, np.ndarray] = {}
        neighbours = None
        frames = R.choose_matcher(names, False, opts.sfm.matcher) == "sequential"
        if len(names) > size:
            from ..geo.gps import image_fixes, projected

            positions = projected(image_fixes(images, names)[0])[0]
            if len(positions) != len(names) and not frames:
                neighbours = S.neighbours(ws, images, names, opts.sfm, max(opts.patch, 10), log)
        sample = choose_sample(names, size, opts.patch, positions, neighbours, frames)
        px = opts.image_size or sample_image_size(opts.sfm.max_image_size, long_side(images, sample.images))
        pairs_file = ws.pairs(f"tune-{fingerprint(sample.pairs)}")
        if not pairs_file.exists():
            P.write_pairs(pairs_file, sample.pairs)
        log(f"tune: sample of {len(sample.images)} of {len(names)} images ({sample.how}, {len(sample.patches)} "
            f"patches, {len(sample.pairs)} pairs), features at up to {px} px")
        scoring = replace(opts, sfm=replace(opts.sfm, max_image_size=px))
        cands = first_round(opts.candidates, opts.methods, opts.pipelines, base)
        rounds = [[c.name for c in cands]]
        ranked = _score(images, ws, scoring, sample, pairs_file, cands, log)
        answered(ranked, sample)  # before a refine round built on an order that means nothing (more
        # candidates can only raise the best registration, so once is enough)
        if opts.refine:
            extra = second_round(ranked, cands, base)
            if extra:
                cands = cands + extra
                rounds.append([c.name for c in extra])
                ranked = _score(images, ws, scoring, sample, pairs_file, cands, log)
        best = ranked[0]
        warning = near_limit(ranked, opts.sfm.max_features)
        if warning:
            log(f"tune: warning: {warning}")
        doc = {
            "tiepoint": __version__, "images": str(images), "version": TUNE_VERSION,
            "choice": {k: best[k] for k in ("name", "pipeline", "peak_threshold")},
            "ranking": ranked,
            "sample": {**sample.todict(), "of": len(names), "image_size": px},
            "rounds": rounds, "seed": opts.sfm.seed, "options": opts.todict(),
            "warnings": [warning] if warning else [],
            "predicts": "registered images and sparse 3D points of a full run with the same options; "
                        "not dense points or georeferencing accuracy",
            "seconds": time.perf_counter() - t0,
        }
        write_json(ws.tune_json, doc)
    return doc


def _score(images: Path, ws: Workspace, opts: TuneOptions, sample: Sample, pairs_file: Path,
           cands: list[Candidate], log: Callable[[str], None]) -> list[dict[str, Any]]:
    eo = ExperimentOptions(candidates=[c.todict() for c in cands], names=sample.images, pairs=pairs_file,
                           quality=False, georeference=False, jobs=opts.jobs, jpeg_quality=opts.jpeg_quality,
                           sfm=opts.sfm, methods=[], thresholds=[])
    exp = Experiment(images, ws.tune, eo, log)
    exp.run(command="tiepoint tune")
    rows = []
    for c in cands:
        rows.append({**c.todict(), **measure(exp, c.name, opts.sfm.seed, sample)})
    return rank(rows)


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
    return [{k: by[n][k] for k in ("name", "pipeline", "peak_threshold")} for n in chosen]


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
                 top: int = 2, command: str = "", log: Callable[[str], None] = _log) -> dict[str, Any]:
    """``compare --auto``: ``tune``, then the full experiment of the original,
    the ``top`` candidates and the control only; ``results.json`` gains the
    tune's document (``"tune"``) and how the full runs bore it out
    (``"tune_check"``)."""
    ws = Workspace(workspace)
    ws.root.mkdir(parents=True, exist_ok=True)
    with ws.lock():
        tuned = tune(images, ws.root, tune_opts, log)
        full = replace(opts, candidates=full_candidates(tuned, top), methods=[], pipelines={}, thresholds=[])
        log(f"tune chose {tuned['choice']['name']}; full runs: {', '.join(c['name'] for c in full.candidates)}")

        def annotate(doc: dict[str, Any]) -> None:
            doc["tune"] = tuned
            doc["tune_check"] = bore_out(tuned, doc)

        return Experiment(images, ws.root, full, log).run(command=command, annotate=annotate)
