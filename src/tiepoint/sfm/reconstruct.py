"""The reconstruction stage: feature extraction, matching and incremental
mapping with pycolmap, and the measures both papers report.

Each call is seeded (``pycolmap.set_random_seed`` and the mapper's own
``random_seed``), so the same images and options give the same model.
"""

from __future__ import annotations

import math
import re
import shutil
import time
import uuid
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from ..io.colmap_arrays import model_problem
from ..io.files import fingerprint, load_arrays, replace_folder, save_arrays
from ..methods.registry import POSITIVE, Range
from ..options import option

COLMAP_PEAK_THRESHOLD = 0.02 / 3  # COLMAP's SIFT default, 0.00667
CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "OPENCV_FISHEYE",
                 "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "FULL_OPENCV")
#: the camera model of every reconstruction unless ``--camera-model`` says otherwise.  RADIAL (f, cx, cy,
#: k1, k2) rather than COLMAP's SIMPLE_RADIAL (k1 only): on the rendered survey through a two-term lens
#: the check points' height error fell from 69 cm to 3-5 cm, on copr the check accuracy was the same,
#: and on the five lom scenes it registered as many images with as many points (within 0.9 %)
#: (docs/georeferencing.md#choosing-the-camera-model).  Survey software models k2 too: OpenSfM's
#: perspective camera has k1 and k2, and OpenDroneMap's automatic lens prefers Brown's model.
DEFAULT_CAMERA_MODEL = "RADIAL"
MATCHERS = ("auto", "exhaustive", "sequential", "spatial", "retrieval")
EXTRACTORS = ("colmap", "opencv")
MAPPERS = ("auto", "incremental", "global", "hierarchical")
#: ``mapper="auto"`` maps this many images or more with the global mapper: the two cost the same up to
#: 208 images and the global one was faster and closer to the true cameras at 414 (docs/scale.md)
GLOBAL_FROM = 200


#: the global mapper's tracks per image for positioning and bundle adjustment (every match is triangulated
#: afterwards): on 165 renders of 11,400 features, 237 s against 600 s (one call, the machine otherwise idle) for
#: the same points and camera errors (docs/scale.md); sets of fewer features per image use every track anyway
GLOBAL_TRACKS = 1000


@dataclass
class SfmOptions:
    """What a photogrammetrist sets for one reconstruction.

    ``camera_params`` fixes known intrinsics (COLMAP's comma list for the
    model, for example ``"f,cx,cy,k1,k2"`` for RADIAL); empty lets COLMAP
    start from EXIF or 1.2 x the longer side.

    ``threads`` is per COLMAP call.  One thread (the default) gives
    bit-identical databases and models for the same seed; COLMAP's
    multi-threaded matching and bundle adjustment do not (measured on the
    synthetic survey: a few matches and points differ between runs).  The
    experiment runs variants in parallel processes instead.
    """

    camera_model: str = option(DEFAULT_CAMERA_MODEL, "COLMAP camera model (RADIAL: focal length, principal point, k1 "
                               "and k2); SIMPLE_RADIAL (k1 only) was the default before 17 December 2026, and the "
                               "figures measured before then used it; SIMPLE_RADIAL_FISHEYE for wide action cameras",
                               choices=CAMERA_MODELS)
    single_camera: bool = option(True, "one camera per image instead of one for all", off="--camera-per-image")
    camera_params: str = option("", "known intrinsics as COLMAP's list for the camera model, e.g. 'f,cx,cy,k1,k2' "
                                "for RADIAL (default: estimated)")
    max_image_size: int = option(3200, "longest side for feature extraction", valid=Range(1))
    max_features: int = option(8192, "SIFT features per image", valid=Range(1))
    peak_threshold: float = option(COLMAP_PEAK_THRESHOLD, "SIFT peak threshold of every variant but the sweep "
                                   "(COLMAP's default %(default).5f)", valid=POSITIVE)
    matcher: str = option("auto", "auto: exhaustive up to 100 images, else spatial with GPS, sequential for numbered "
                          "frames, else retrieval (appearance neighbours from a vocabulary tree trained on the "
                          "images; the pairs are chosen once and shared by every variant)", choices=MATCHERS)
    sequential_overlap: int = option(10, "sequential matcher: neighbours per image", flag="--overlap", valid=Range(1))
    #: spatial and retrieval matching: each image's nearest by GPS, or its most alike, matched with it
    neighbours: int = option(20, "spatial and retrieval matchers (above 100 images): each image is matched with this "
                             "many neighbours, by GPS or by appearance", valid=Range(1, 1000))
    threads: int = option(1, "threads per COLMAP call: 1 gives bit-identical results; more is faster for one "
                          "variant, but COLMAP's multi-threaded matching and bundle adjustment are not deterministic",
                          valid=Range(1, 1024))
    seed: int = option(0, "random seed of every COLMAP stage", valid=Range(0, 2**32 - 1))
    min_model_size: int = 3
    mapper: str = option("incremental", "incremental (COLMAP's, one image at a time), global (COLMAP 4's global "
                         f"mapper, GLOMAP), hierarchical (clusters mapped apart, then merged), or auto (global from "
                         f"{GLOBAL_FROM} images)", choices=MAPPERS)
    #: the global mapper positions the cameras and adjusts the bundle on the longest tracks until every image
    #: has this many (COLMAP's ``track_required_tracks_per_view``), then triangulates every match; 0: every track
    global_tracks: int = option(GLOBAL_TRACKS, "global mapper: position the cameras and adjust the bundle on the "
                                "longest tracks until every image has this many, then triangulate every match "
                                "(0: every track, 2.5 times slower on 165 images of 11,400 features: docs/scale.md)",
                                valid=Range(0, 2**31 - 1))
    #: sequential matching: frames that look alike far apart in time are matched too
    loop_detection: bool = option(True, "sequential matcher: match only the next frames, not the frames that look "
                                  "alike far apart in time", off="--no-loop-detection")
    #: SIFT's first octave: COLMAP's -1 doubles the image before the pyramid (four times the pixels); 0 starts at
    #: the image's own size
    first_octave: int | None = option(None, "SIFT's first octave: -1 (COLMAP's, the default) doubles the image "
                                      "before the pyramid, 0 starts at its own size (a quarter of the pixels: "
                                      "faster, and on real photographs fewer points; docs/scale.md)",
                                      kind=int, valid=Range(-1, 1))
    #: DSP-SIFT: descriptors pooled over several scales (COLMAP's ``domain_size_pooling``)
    dsp: bool = option(False, "DSP-SIFT: descriptors pooled over several scales (COLMAP's domain_size_pooling; "
                       "slower, and more matches on dark and noisy images)")
    #: who detects the SIFT features: COLMAP's own (VLFeat), or OpenCV's, whose one detection serves a whole
    #: threshold sweep (:mod:`tiepoint.sfm.cvsift`)
    extractor: str = option("colmap", "SIFT by COLMAP (its VLFeat detector) or by OpenCV (one detection serves every "
                            "threshold of the sweep; first octave -1, no DSP-SIFT)", choices=EXTRACTORS)
    #: the share of each image's width and height its features are taken in, centred (tune's sample: the
    #: images at the full run's scale and noise, in a quarter of the frame at 0.5; :func:`extract_window`)
    window: float = 1.0

    def __post_init__(self) -> None:
        if self.camera_model not in CAMERA_MODELS:
            raise ValueError(f"camera model {self.camera_model!r} is not one of {', '.join(CAMERA_MODELS)}")
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher {self.matcher!r} is not one of {', '.join(MATCHERS)}")
        if self.mapper not in MAPPERS:
            raise ValueError(f"mapper {self.mapper!r} is not one of {', '.join(MAPPERS)}")
        if not self.peak_threshold > 0:
            raise ValueError("SIFT peak threshold must be positive")
        if self.first_octave is not None and self.first_octave not in (-1, 0, 1):
            raise ValueError(f"SIFT first octave must be -1, 0 or 1, not {self.first_octave!r}")
        for name, low, high in (("max_image_size", 1, None), ("max_features", 1, None), ("threads", 1, 1024),
                                ("sequential_overlap", 1, None), ("seed", 0, 2**32 - 1), ("min_model_size", 2, None),
                                ("global_tracks", 0, 2**31 - 1)):
            v = getattr(self, name)
            if type(v) is not int or v < low or (high is not None and v > high):
                raise ValueError(f"{name} must be a whole number from {low}" + (f" to {high}" if high else "")
                                 + f", not {v!r}")
        if self.camera_params:
            camera_params(self.camera_model, self.camera_params)
        if self.extractor not in EXTRACTORS:
            raise ValueError(f"extractor {self.extractor!r} is not one of {', '.join(EXTRACTORS)}")
        if self.extractor == "opencv" and (self.dsp or self.first_octave not in (None, -1)):
            raise ValueError("OpenCV's SIFT starts at the first octave -1 and has no DSP-SIFT: use --extractor colmap")
        if not (isinstance(self.window, (int, float)) and 0.1 <= self.window <= 1):
            raise ValueError(f"the window of the features must be from 0.1 to 1 of the image, not {self.window!r}")
        if self.window < 1 and self.extractor != "colmap":
            raise ValueError("features in a window are COLMAP's own")

    def todict(self) -> dict[str, Any]:
        return asdict(self)

    def resolved(self) -> "SfmOptions":
        """These options with the first octave set: the one given, else
        COLMAP's -1.  From 23 to 24 December 2026 the default was 0 for
        images read at 1,000 px or more, chosen on rendered surveys whose
        texture fills the feature cap at either octave; on real photographs
        it lost a third to a half of the points (copr at 2,000 px, the
        original: 39,520 against 61,036; brighton at 1,600 x 900: 3,104
        against 6,520; docs/scale.md), so it is asked for, not assumed."""
        return self if self.first_octave is not None else replace(self, first_octave=-1)

    #: the options each stage's result depends on (its fingerprint fields)
    STAGE_FIELDS = {
        "extract": ("camera_model", "single_camera", "camera_params", "max_image_size", "max_features",
                    "peak_threshold", "seed"),
        "match": ("matcher", "sequential_overlap", "loop_detection"),
        "map": ("min_model_size", "mapper"),
    }

    #: options added later, in a fingerprint only where they differ from these defaults (so the stages of a
    #: workspace made before they existed stay up to date)
    LATER_FIELDS = {"extract": {"first_octave": -1, "dsp": False, "extractor": "colmap", "window": 1.0}}

    def fields(self, stage: str) -> dict[str, Any]:
        """The options ``stage`` depends on, for its fingerprint."""
        out = {k: getattr(self, k) for k in self.STAGE_FIELDS[stage]}
        out.update({k: getattr(self, k) for k, default in self.LATER_FIELDS.get(stage, {}).items()
                    if getattr(self, k) != default})
        return out

    def map_fields(self, mapper: str) -> dict[str, Any]:
        """The options the mapping by ``mapper`` (as resolved: :func:`mapper_for`)
        depends on, for its fingerprint: :meth:`fields` of ``map``, and the
        global mapper's tracks where it runs with a limit (a model mapped
        before the limit existed, with every track, stays up to date)."""
        out = self.fields("map")
        if mapper == "global" and self.global_tracks:
            out["global_tracks"] = self.global_tracks
        return out

    #: the detector's options a candidate may set for itself (tune's candidates, compare's variants)
    DETECTOR = ("first_octave", "dsp", "max_image_size")


#: the parameters of each camera model, in COLMAP's order
CAMERA_PARAMS = {"SIMPLE_PINHOLE": "f, cx, cy", "PINHOLE": "fx, fy, cx, cy", "SIMPLE_RADIAL": "f, cx, cy, k",
                 "RADIAL": "f, cx, cy, k1, k2", "OPENCV": "fx, fy, cx, cy, k1, k2, p1, p2",
                 "OPENCV_FISHEYE": "fx, fy, cx, cy, k1, k2, k3, k4", "SIMPLE_RADIAL_FISHEYE": "f, cx, cy, k",
                 "RADIAL_FISHEYE": "f, cx, cy, k1, k2",
                 "FULL_OPENCV": "fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6"}


def camera_params(model: str, text: str) -> list[float]:
    """Known intrinsics as COLMAP's comma list for ``model``: as many finite
    numbers as the model has parameters, focal lengths positive; ValueError
    says which."""
    want = CAMERA_PARAMS[model].split(", ")
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"--camera-params {text!r}: not numbers ({model}: {CAMERA_PARAMS[model]})") from None
    if len(values) != len(want) or not all(math.isfinite(v) for v in values):
        raise ValueError(f"--camera-params {text!r}: {model} takes {len(want)} finite numbers "
                         f"({CAMERA_PARAMS[model]})")
    if any(v <= 0 for k, v in zip(want, values) if k.startswith("f")):
        raise ValueError(f"--camera-params {text!r}: the focal length must be positive")
    return values


@dataclass
class SharedDetections:
    """Where :mod:`.cvsift` keeps each image's detection for every variant
    that reads it (``cache``, with ``keys`` per name), and the lowest peak
    threshold a detection serves."""

    cache: Path
    keys: dict[str, str]
    lowest_peak: float
    progress: Any = None


def extract(database: Path, image_dir: Path, names: list[str], opts: SfmOptions,
            shared: SharedDetections | None = None, reads: "ReadCache | None" = None) -> None:
    """SIFT features of ``names`` (relative to ``image_dir``) into a new
    database, written under a temporary name and renamed when complete,
    with any journal of the database it replaces removed; by COLMAP, or
    (``opts.extractor == "opencv"``) by OpenCV from the ``shared``
    detections (:mod:`.cvsift`).  Features in a window (``opts.window`` <
    1, ``tune``'s sample) read each image through ``reads`` where given
    (:class:`ReadCache`)."""
    database = Path(database)
    opts = opts.resolved()
    database.parent.mkdir(parents=True, exist_ok=True)
    part = database.with_name(database.stem + ".part" + database.suffix)
    for stale in (part, _renumbered(part)):  # left by a run killed while it extracted
        stale.unlink(missing_ok=True)
        _remove_journals(stale)
    if opts.extractor == "opencv":
        _extract_opencv(part, image_dir, names, opts, shared)
        _remove_journals(database)
        part.replace(database)
        return
    pycolmap.set_random_seed(opts.seed)
    eo = _extraction_options(opts)
    mode, ro = _reader(opts)
    if opts.window < 1:
        from . import cvsift

        cvsift.write_database(part, image_dir, sorted(names), mode, ro,
                              lambda n: extract_window(image_dir / n, opts, reads, n))
    else:
        pycolmap.extract_features(part, image_dir, image_names=names, camera_mode=mode, reader_options=ro,
                                  extraction_options=eo, device=pycolmap.Device.cpu)
        _in_name_order(part, image_dir, mode, ro)
    # the old database's write-ahead log (left by a run killed while it matched) would be replayed onto the
    # new file by SQLite, which cannot tell they belong to different databases: it goes first
    _remove_journals(database)
    part.replace(database)


def _in_name_order(database: Path, image_dir: Path, camera_mode, reader: pycolmap.ImageReaderOptions) -> None:
    """Renumber a database's images (and their cameras) in the order of
    their names.  COLMAP's extraction numbers an image when one of its
    threads has finished with it, so with more than one thread the numbers
    change from run to run; the matcher takes each pair in the order of
    their numbers, and the vocabulary tree and the mapper see the images in
    that order, so the same images gave different models.  The features are
    copied as they are; a database already in name order is left alone."""
    from . import cvsift

    ordered = _renumbered(database)
    src = pycolmap.Database.open(database)
    try:
        ids = {im.name: im.image_id for im in sorted(src.read_all_images(), key=lambda im: im.image_id)}
        if list(ids) == sorted(ids):
            return
        ordered.unlink(missing_ok=True)
        _remove_journals(ordered)
        cvsift.write_database(ordered, image_dir, sorted(ids), camera_mode, reader,
                              lambda n: (src.read_keypoints(ids[n]), src.read_descriptors(ids[n]).data))
    finally:
        src.close()
    _remove_journals(database)
    ordered.replace(database)


def _renumbered(database: Path) -> Path:
    """Where :func:`_in_name_order` builds the renumbered copy of ``database``."""
    return database.with_name(database.stem + ".ordered" + database.suffix)


def _extraction_options(opts: SfmOptions, max_features: int | None = None) -> pycolmap.FeatureExtractionOptions:
    eo = pycolmap.FeatureExtractionOptions()
    eo.num_threads = opts.threads
    eo.max_image_size = opts.max_image_size
    eo.sift.max_num_features = opts.max_features if max_features is None else max_features
    eo.sift.peak_threshold = opts.peak_threshold
    eo.sift.first_octave = opts.first_octave
    eo.sift.domain_size_pooling = opts.dsp
    return eo


#: bump when the grey of an image that :func:`read_grey` keeps would change (how it reads or shrinks)
GREY_VERSION = 1


@dataclass
class ReadCache:
    """Where each image is kept as COLMAP's extraction reads it (its grey,
    shrunk to the read size) for every candidate of ``tune``'s sample that
    reads the same bytes at the same size: the ``folder``, and each image's
    content digest (``digests``, by name).  The candidates of one
    enhancement, and the original's threshold and detector candidates,
    read the same files, and on large photographs the read and its shrink
    cost more than the features in the window (on copr's 4272 px images
    read at 1,600 px, 0.65 s against 0.1 to 0.3 s an image).  Only shrunk
    reads are kept: read at its own size an image decodes in milliseconds
    and its grey takes more room than the file.  ``read_seconds`` and
    ``kept_seconds`` add up what this extraction's reads took and what
    the kept ones it used had taken when made (``tune``'s estimate of the
    full run counts both)."""

    folder: Path
    digests: dict[str, str]
    read_seconds: float = 0.0
    kept_seconds: float = 0.0

    def file(self, name: str, max_image_size: int) -> Path:
        key = fingerprint(["grey", GREY_VERSION, pycolmap.__version__, self.digests[name], max_image_size])
        return self.folder / f"grey-{key}.npz"

    def read(self, path: Path, name: str, max_image_size: int) -> tuple[np.ndarray, int, int]:
        """:func:`read_grey` of ``path`` (the file of ``name``), from the
        kept copy where a whole, matching one is (its SHA-256 and shape
        checked: a damaged one is read again), else read and, where
        shrunk, kept (a copy that cannot be written is not kept)."""
        kept = self.file(name, max_image_size)
        got = load_arrays(kept, ("grey", "size", "seconds"))
        if got is not None:
            grey, size, secs = got["grey"], got["size"], got["seconds"]
            if (grey.dtype == np.uint8 and grey.ndim == 2 and size.dtype.kind in "iu" and size.shape == (2,)
                    and int(size.min()) > 0 and secs.dtype.kind == "f" and secs.shape == ()):
                w, h = int(size[0]), int(size[1])
                if grey.shape == _read_shape(w, h, max_image_size):
                    self.kept_seconds += max(0.0, float(secs))
                    return grey, w, h
        t = time.perf_counter()
        grey, w, h = read_grey(path, max_image_size)
        took = time.perf_counter() - t
        self.read_seconds += took
        if grey.shape != (h, w):
            try:
                save_arrays(kept, grey=grey, size=np.array([w, h], np.int64), seconds=np.float64(took))
            except OSError:
                pass
        return grey, w, h


def read_grey(path: Path, max_image_size: int) -> tuple[np.ndarray, int, int]:
    """An image as COLMAP's extraction reads it: 8-bit grey by COLMAP's
    own reader, shrunk by its own ``Bitmap.rescale`` where its longest
    side is above ``max_image_size``; and the image's own width and
    height."""
    bitmap = pycolmap.Bitmap.read(str(path), False)
    if bitmap is None:
        raise ValueError(f"{path}: COLMAP cannot read it")
    w, h = bitmap.width, bitmap.height
    gh, gw = _read_shape(w, h, max_image_size)
    if (gh, gw) != (h, w):  # as COLMAP's reader shrinks it
        bitmap.rescale(gw, gh)
    return np.asarray(bitmap.to_array()), w, h


def _read_shape(w: int, h: int, max_image_size: int) -> tuple[int, int]:
    """Height and width of a ``w`` x ``h`` image read at ``max_image_size``."""
    if max(w, h) <= max_image_size:
        return h, w
    s = max_image_size / max(w, h)
    return max(1, round(h * s)), max(1, round(w * s))


def extract_window(path: Path, opts: SfmOptions, reads: ReadCache | None = None,
                   name: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP's SIFT features of the centred window of an image that keeps
    ``opts.window`` of its width and height: the image read and shrunk as
    COLMAP's extraction reads it (its grey, to ``max_image_size``), COLMAP's
    detector and descriptor (``pycolmap.Sift``, with the same options) on
    the window, with the feature cap scaled by the window's area so that the
    features are as dense as in the whole image; keypoints in the image's
    own pixels, so the camera is the whole image's.  On the whole image
    (``window`` 1) it gives exactly what ``extract_features`` stores (tested).
    Keypoints N x 6 (COLMAP's affine form), descriptors N x 128 bytes."""
    grey, w, h = (read_grey(path, opts.max_image_size) if reads is None
                  else reads.read(path, name or path.name, opts.max_image_size))
    opts = opts.resolved()
    sx, sy = w / grey.shape[1], h / grey.shape[0]
    gh, gw = grey.shape
    ww, wh = min(gw, max(16, round(gw * opts.window))), min(gh, max(16, round(gh * opts.window)))
    x0, y0 = (gw - ww) // 2, (gh - wh) // 2
    cap = max(1, round(opts.max_features * (ww * wh) / (gw * gh)))
    sift = _window_sift(opts, cap)
    kp, desc = sift.extract(np.ascontiguousarray(grey[y0:y0 + wh, x0:x0 + ww]))
    kp, desc = np.asarray(kp, np.float32).reshape(-1, 4), np.asarray(desc, np.float32).reshape(-1, 128)
    scale, angle = kp[:, 2], kp[:, 3]
    c, s_ = np.cos(angle) * scale, np.sin(angle) * scale
    # COLMAP scales a shrunk image's keypoints back to the image's own pixels, its affine shape too
    # (FeatureKeypoint::Rescale: a11 and a21 by the x factor, a12 and a22 by the y factor)
    keypoints = np.stack([(kp[:, 0] + x0) * sx, (kp[:, 1] + y0) * sy, c * sx, -s_ * sy, s_ * sx, c * sy], 1)
    return keypoints.astype(np.float32), np.minimum(np.round(512.0 * desc), 255).astype(np.uint8)


_SIFTS: dict[tuple, Any] = {}


def _window_sift(opts: SfmOptions, cap: int) -> Any:
    """One ``pycolmap.Sift`` per set of options and cap in this process."""
    import warnings

    key = (opts.max_image_size, opts.peak_threshold, opts.first_octave, opts.dsp, cap)
    if key not in _SIFTS and len(_SIFTS) >= 16:  # a set of many sizes: not one extractor per size for ever
        _SIFTS.clear()
    if key not in _SIFTS:
        with warnings.catch_warnings():  # pycolmap 4.2 calls it deprecated; its replacement takes no arrays
            warnings.simplefilter("ignore", DeprecationWarning)
            _SIFTS[key] = pycolmap.Sift(_extraction_options(opts, cap), pycolmap.Device.cpu)
    return _SIFTS[key]


def _reader(opts: SfmOptions) -> tuple[Any, pycolmap.ImageReaderOptions]:
    ro = pycolmap.ImageReaderOptions()
    ro.camera_model = opts.camera_model
    if opts.camera_params:
        ro.camera_params = opts.camera_params
    return pycolmap.CameraMode.SINGLE if opts.single_camera else pycolmap.CameraMode.PER_IMAGE, ro


def _extract_opencv(part: Path, image_dir: Path, names: list[str], opts: SfmOptions,
                    shared: SharedDetections | None) -> None:
    from . import cvsift

    if shared is None:
        raise ValueError("OpenCV extraction needs the workspace's shared detections")
    dets = cvsift.detections(image_dir, names, shared.cache, shared.keys, opts.max_image_size,
                             min(shared.lowest_peak, opts.peak_threshold), opts.max_features, opts.threads,
                             shared.progress)
    mode, ro = _reader(opts)
    cvsift.write_database(part, image_dir, sorted(names), mode, ro,
                          lambda n: cvsift.keypoints_at(dets[n], opts.peak_threshold, opts.max_features))


def _remove_journals(database: Path) -> None:
    """SQLite's rollback journal, write-ahead log and its index beside ``database``."""
    for suffix in ("-journal", "-wal", "-shm"):
        database.with_name(database.name + suffix).unlink(missing_ok=True)


def database_images(database: Path) -> list[str]:
    """Names of the images a COLMAP database holds (empty where it is
    missing or unreadable)."""
    if not Path(database).is_file():
        return []
    try:
        db = pycolmap.Database.open(database)
    except Exception:
        return []
    try:
        return sorted(im.name for im in db.read_all_images())
    finally:
        db.close()


_FRAME = re.compile(r"(\d+)(?=\.[^.]+$)")


EXHAUSTIVE_UP_TO = 100


def choose_matcher(names: list[str], has_gps: bool, requested: str = "auto") -> str:
    """``exhaustive`` up to 100 images; above that ``spatial`` where the
    images carry GPS, ``sequential`` where the names are numbered frames,
    else ``retrieval`` (appearance neighbours, shared by every variant)."""
    if requested != "auto":
        return requested
    if len(names) <= EXHAUSTIVE_UP_TO:
        return "exhaustive"
    if has_gps:
        return "spatial"
    if all(_FRAME.search(n) for n in names):
        return "sequential"
    return "retrieval"


#: pairs matched in one call where a progress line is wanted (a call's pairs are matched and verified each on
#: its own, with its own seeded RANSAC, so the database is the same in one call or many)
MATCH_CHUNK = 1000


def match(database: Path, matcher: str, opts: SfmOptions, pairs: Path | None = None, progress=None) -> None:
    """Match and verify with COLMAP's ``matcher``, or (``matcher="pairs"``)
    exactly the image pairs listed in the file ``pairs``; there, with
    ``progress(done, total, seconds)``, in chunks of :data:`MATCH_CHUNK`
    pairs, reported after each."""
    if matcher == "pairs" and progress is not None:
        lines = [ln for ln in Path(pairs).read_text().splitlines() if ln.strip()]
        if len(lines) > MATCH_CHUNK:
            _match_in_chunks(database, opts, lines, Path(pairs), progress)
            return
    pycolmap.set_random_seed(opts.seed)
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = opts.threads
    vo = pycolmap.TwoViewGeometryOptions()
    vo.ransac.random_seed = opts.seed
    kw = dict(matching_options=mo, verification_options=vo, device=pycolmap.Device.cpu)
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(database, **kw)
    elif matcher == "sequential":
        po = pycolmap.SequentialPairingOptions()
        po.overlap = opts.sequential_overlap
        pycolmap.match_sequential(database, pairing_options=po, **kw)
    elif matcher == "spatial":
        pycolmap.match_spatial(database, **kw)
    elif matcher == "pairs":
        po = pycolmap.ImportedPairingOptions()
        po.match_list_path = str(pairs)
        pycolmap.match_image_pairs(database, pairing_options=po, **kw)
    else:
        raise ValueError(f"unknown matcher {matcher!r}")


def _match_in_chunks(database: Path, opts: SfmOptions, lines: list[str], pairs: Path, progress) -> None:
    t0 = time.perf_counter()
    chunk = pairs.with_name(f".{pairs.stem}-chunk-{uuid.uuid4().hex}.txt")
    try:
        for start in range(0, len(lines), MATCH_CHUNK):
            chunk.write_text("\n".join(lines[start:start + MATCH_CHUNK]) + "\n")
            match(database, "pairs", opts, chunk)
            progress(min(start + MATCH_CHUNK, len(lines)), len(lines), time.perf_counter() - t0)
    finally:
        chunk.unlink(missing_ok=True)


def has_gps(database: Path) -> bool:
    db = pycolmap.Database.open(database)
    try:
        return db.num_pose_priors() > 0
    finally:
        db.close()


def mapper_for(opts: SfmOptions, images: int) -> str:
    """The mapper that runs: ``opts.mapper``, or for ``auto`` the global
    mapper from :data:`GLOBAL_FROM` images up, else the incremental one."""
    if opts.mapper != "auto":
        return opts.mapper
    return "global" if images >= GLOBAL_FROM else "incremental"


def mapping(database: Path, image_dir: Path, out_dir: Path, opts: SfmOptions, seed: int,
            mapper: str = "incremental") -> list[pycolmap.Reconstruction]:
    """Mapping with ``mapper`` (``incremental``; ``global``: COLMAP 4's
    global mapper, GLOMAP, after calibrating the view graph where the
    cameras have no focal length prior; ``hierarchical``: incremental
    mapping of overlapping clusters, merged).  The models, largest first,
    are written to ``out_dir/0``, ``out_dir/1`` ... (all into a temporary
    folder first, which replaces ``out_dir`` when complete); the database
    is not modified."""
    final = Path(out_dir)
    out_dir = final.with_name(final.name + ".part")
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True)
    pycolmap.set_random_seed(seed)
    raw = out_dir / ".colmap"
    raw.mkdir()
    # a copy of its own: the global mapper's view-graph calibration rewrites the database, and the steps of a
    # variant that run at once (its other seeds, its track statistics) open the original; two SQLite
    # connections opening one database at once can fail ("No registered database factory succeeded")
    db = raw / "database.db"
    shutil.copyfile(database, db)
    if mapper == "global":
        recs = _global(db, image_dir, raw, opts, seed)
    elif mapper == "hierarchical":
        ho = pycolmap.HierarchicalPipelineOptions()
        ho.incremental_options.random_seed = seed
        ho.incremental_options.num_threads = opts.threads
        ho.incremental_options.min_model_size = opts.min_model_size
        ho.num_workers = 1
        recs = pycolmap.hierarchical_mapping(db, image_dir, raw, options=ho)
    else:
        mo = pycolmap.IncrementalPipelineOptions()
        mo.random_seed = seed
        mo.num_threads = opts.threads
        mo.min_model_size = opts.min_model_size
        recs = pycolmap.incremental_mapping(db, image_dir, raw, options=mo)
    models = largest_first(recs.values())
    shutil.rmtree(raw)
    for i, r in enumerate(models):
        d = out_dir / str(i)
        d.mkdir()
        r.write(d)
    replace_folder(out_dir, final)
    return models


def _global(db: Path, image_dir: Path, raw: Path, opts: SfmOptions, seed: int) -> dict:
    d = pycolmap.Database.open(db)
    try:
        calibrated = all(c.has_prior_focal_length for c in d.read_all_cameras())
    finally:
        d.close()
    if not calibrated:  # COLMAP's advice: no reliable intrinsics, so calibrate the view graph first
        vo = pycolmap.ViewGraphCalibrationOptions()
        if hasattr(vo, "random_seed"):
            vo.random_seed = seed
        pycolmap.calibrate_view_graph(db, vo)
    go = pycolmap.GlobalPipelineOptions()
    go.random_seed = go.mapper.random_seed = seed
    go.num_threads = go.mapper.num_threads = opts.threads
    go.min_model_size = opts.min_model_size
    go.mapper.global_positioning.use_gpu = False
    go.mapper.bundle_adjustment.ceres.use_gpu = False
    go.mapper.rotation_averaging.random_seed = seed
    go.mapper.global_positioning.random_seed = seed
    if opts.global_tracks:
        go.mapper.track_required_tracks_per_view = opts.global_tracks
    return pycolmap.global_mapping(db, image_dir, raw, options=go)


def incremental_mapping(database: Path, image_dir: Path, out_dir: Path, opts: SfmOptions,
                        seed: int) -> list[pycolmap.Reconstruction]:
    """Incremental mapping (:func:`mapping`)."""
    return mapping(database, image_dir, out_dir, opts, seed, "incremental")


def largest_first(recs) -> list[pycolmap.Reconstruction]:
    """The models among ``recs`` (degenerate fits left out: :func:`is_model`),
    largest first: by registered images, then 3D points."""
    return sorted((r for r in recs if is_model(r)), key=lambda r: (r.num_reg_images(), r.num_points3D()),
                  reverse=True)


def load_models(out_dir: Path) -> list[pycolmap.Reconstruction]:
    """The models under ``out_dir`` (:func:`read_model` each), largest
    first, a degenerate fit left by an earlier version left out
    (:func:`largest_first`)."""
    dirs = sorted((d for d in out_dir.iterdir() if d.is_dir() and d.name.isdigit()), key=lambda d: int(d.name))
    return largest_first(read_model(d) for d in dirs)


def read_model(folder: str | Path) -> pycolmap.Reconstruction:
    """One sparse model; a binary file cut short is a ``ValueError`` naming
    it (:func:`model_problem`), never handed to COLMAP, which trusts its
    counts."""
    why = model_problem(folder) if Path(folder).is_dir() else None
    if why:
        raise ValueError(why)
    return pycolmap.Reconstruction(folder)


@dataclass
class FeatureStats:
    images: int
    keypoints: float
    keypoints_per_image: dict[str, int]
    matches: int
    verified_pairs: int
    cameras: list[dict[str, Any]] = field(default_factory=list)

    def todict(self) -> dict[str, Any]:
        return asdict(self)


def feature_stats(database: Path) -> FeatureStats:
    """Keypoints per image, verified (inlier) matches and the cameras COLMAP
    inferred, from a database."""
    db = pycolmap.Database.open(database)
    try:
        images = db.read_all_images()
        per = {im.name: int(db.num_keypoints_for_image(im.image_id)) for im in images}
        cams = [{"camera_id": int(c.camera_id), "model": c.model_name, "width": int(c.width),
                 "height": int(c.height), "params": [float(p) for p in c.params],
                 "prior_focal_length": bool(c.has_prior_focal_length)} for c in db.read_all_cameras()]
        n = len(images)
        return FeatureStats(n, (sum(per.values()) / n) if n else 0.0, per, int(db.num_inlier_matches()),
                            int(db.num_verified_image_pairs()), cams)
    finally:
        db.close()


#: a model is a model where each registered image holds this many of its 3D points on average, and it has
#: at least MODEL_MIN_POINTS: below, a "registration" is a degenerate fit (4 images over 3 points, reprojection 0)
MODEL_POINTS_PER_IMAGE, MODEL_MIN_POINTS = 2, 10


def is_model(rec: pycolmap.Reconstruction) -> bool:
    """Whether a reconstruction is a model and not a degenerate fit: two
    images or more, at least :data:`MODEL_MIN_POINTS` 3D points and
    :data:`MODEL_POINTS_PER_IMAGE` per registered image."""
    n, pts = rec.num_reg_images(), rec.num_points3D()
    return n >= 2 and pts >= max(MODEL_MIN_POINTS, MODEL_POINTS_PER_IMAGE * n)


def patch_registration(models: list[pycolmap.Reconstruction], patches: list[list[str]]) -> tuple[set[str], int, int]:
    """What a sample's models register as a user counts it: in each patch,
    the images of the one model that holds most of them (most 3D points
    where two hold as many), models that are degenerate fits left out
    (:func:`is_model`); two models inside one
    patch are a split, not a registration.  The images so registered, and
    the 3D points and observations of the models that counted."""
    real = [m for m in models if is_model(m)]
    regs = [{m.image(i).name for i in m.reg_image_ids()} for m in real]
    registered: set[str] = set()
    counted: set[int] = set()
    for patch in patches:
        scored = [(len(regs[k] & set(patch)), real[k].num_points3D(), -k) for k in range(len(real))]
        if not scored or max(scored)[0] == 0:
            continue
        k = -max(scored)[2]
        registered |= regs[k] & set(patch)
        counted.add(k)
    return (registered, sum(real[k].num_points3D() for k in counted),
            sum(real[k].compute_num_observations() for k in counted))


def match_stats(database: Path, names: list[str] | None = None,
                patches: list[list[str]] | None = None) -> dict[str, Any]:
    """What the verified matches of a database hold, before any mapping
    (deterministic, unlike a model): the verified pairs and their inlier
    matches, and the *tracks* they chain: features joined by verified
    matches across images (connected components of the match graph), the
    candidates for 3D points.  ``tracks`` counts those seen in at least two
    images, ``tracks3`` in three or more, ``matched`` the features in at
    least one verified match; per image of ``names`` (all the database's
    where None) where ``per_image`` is wanted, divide by their number.
    Noise gives keypoints that match nothing, so it adds none of these.
    ``connected``: the images the verified pairs join into one piece (the
    largest connected component of the view graph; with ``patches``, in
    each patch, the images counted once), what a mapper could register
    at most."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    db = pycolmap.Database.open(database)
    try:
        images = {im.image_id: im.name for im in db.read_all_images()}
        keep = set(images) if names is None else {i for i, n in images.items() if n in set(names)}
        counts = {i: int(db.num_keypoints_for_image(i)) for i in keep}
        pair_ids, geos = db.read_two_view_geometries()
    finally:
        db.close()
    offset, start = {}, 0
    for i in sorted(keep):
        offset[i], start = start, start + counts[i]
    rows, cols, pairs, inliers, edges = [], [], 0, 0, []
    for pid, g in zip(pair_ids, geos):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        m = np.asarray(g.inlier_matches)
        if a not in keep or b not in keep or len(m) == 0:
            continue
        pairs += 1
        inliers += len(m)
        edges.append((images[a], images[b]))
        rows.append(m[:, 0].astype(np.int64) + offset[a])
        cols.append(m[:, 1].astype(np.int64) + offset[b])
    groups = patches if patches else [[images[i] for i in sorted(keep)]]
    out = {"verified_pairs": pairs, "inliers": inliers, "tracks": 0, "tracks3": 0, "matched": 0,
           "connected": len(set().union(*[_largest_piece(g, edges) for g in groups]))}
    if not rows or start == 0:
        return out
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(start, start))
    _, label = connected_components(graph, directed=False)
    node_image = np.repeat(np.array(sorted(keep)), [counts[i] for i in sorted(keep)])
    touched = np.zeros(start, bool)
    touched[r] = touched[c] = True
    lab, img = label[touched], node_image[touched]
    views = np.unique(np.stack([lab, img]), axis=1)[0]  # one (track, image) each
    per_track = np.bincount(views)
    out.update(tracks=int((per_track >= 2).sum()), tracks3=int((per_track >= 3).sum()), matched=int(touched.sum()))
    return out


def _largest_piece(names: list[str], edges: list[tuple[str, str]]) -> set[str]:
    """The images of ``names`` in the largest piece the ``edges`` (pairs)
    among them join (a single image where no pair joins any: none)."""
    inside = set(names)
    parent = {n: n for n in inside}

    def root(n: str) -> str:
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    for a, b in edges:
        if a in inside and b in inside:
            parent[root(a)] = root(b)
    pieces: dict[str, set[str]] = {}
    for n in sorted(inside):
        pieces.setdefault(root(n), set()).add(n)
    best = max(pieces.values(), key=lambda p: (len(p), sorted(p)), default=set())
    return best if len(best) >= 2 else set()


def model_stats(models: list[pycolmap.Reconstruction], names: list[str]) -> dict[str, Any]:
    """The measures of the papers' tables for a list of models (largest
    first): per model registered images, 3D points, observations (tie
    points), mean track length and reprojection error; and the images the
    largest model did not register."""
    per_model = []
    for r in models:
        per_model.append({
            "registered": int(r.num_reg_images()),
            "points3D": int(r.num_points3D()),
            "observations": int(r.compute_num_observations()),
            "track_length": float(r.compute_mean_track_length()) if r.num_points3D() else 0.0,
            "reprojection_error": float(r.compute_mean_reprojection_error()) if r.num_points3D() else math.nan,
        })
    best = per_model[0] if per_model else {"registered": 0, "points3D": 0, "observations": 0,
                                           "track_length": 0.0, "reprojection_error": math.nan}
    registered = set()
    if models:
        registered = {models[0].image(i).name for i in models[0].reg_image_ids()}
    return {"models": len(models), **best, "unregistered": sorted(n for n in names if n not in registered),
            "per_model": per_model}


# ------------------------------------------------------------- pose errors


def camera_centres(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    return {rec.image(i).name: np.asarray(rec.image(i).projection_center(), dtype=np.float64)
            for i in rec.reg_image_ids()}


def _rotations(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    return {rec.image(i).name: np.asarray(rec.image(i).cam_from_world().rotation.matrix(), dtype=np.float64)
            for i in rec.reg_image_ids()}


def pose_errors(rec: pycolmap.Reconstruction, reference: pycolmap.Reconstruction) -> dict[str, Any] | None:
    """Camera position and rotation errors against a reference model (common
    image names, at least three).  Positions: after a robust similarity
    alignment of the camera centres, in reference units and as a percentage
    of the reference cameras' spread (RMS distance to their centroid).
    Rotations: after the best rotation of the model's orientations onto the
    reference's, in degrees."""
    src, ref = camera_centres(rec), camera_centres(reference)
    common = sorted(set(src) & set(ref))
    if len(common) < 3:
        return None
    a = np.array([src[n] for n in common])
    b = np.array([ref[n] for n in common])
    spread = float(np.sqrt(((b - b.mean(0)) ** 2).sum(1).mean()))
    # rotations: the world rotation that best maps the model's camera orientations onto the
    # reference's (chordal L2 mean of R_ref^T R_src), then each camera's residual angle.  The
    # centres alone leave the rotation about a line of cameras poorly fixed.
    rs, rr = _rotations(rec), _rotations(reference)
    u, _, vt = np.linalg.svd(sum(rr[n].T @ rs[n] for n in common))
    r_align = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    rot = []
    for n in common:
        c = (np.trace(rr[n].T @ rs[n] @ r_align.T) - 1.0) / 2.0
        rot.append(math.degrees(math.acos(min(1.0, max(-1.0, c)))))
    # positions: a robust similarity from the centres; where the centres are degenerate (on a
    # line), the rotation above with the least-squares scale and shift
    ro = pycolmap.RANSACOptions()
    ro.max_error = max(0.05 * spread, 1e-9)
    ro.random_seed = 0
    sim = None
    if len(common) >= 4:
        found = pycolmap.estimate_sim3d_robust(a, b, ro)
        sim = found.get("tgt_from_src") if isinstance(found, dict) else found
    if sim is None:
        sim = pycolmap.estimate_sim3d(a, b)
    if sim is not None:
        m = np.asarray(sim.matrix())
        moved = (m[:, :3] @ a.T).T + m[:, 3]
    else:
        ar = a @ r_align.T
        da, db = ar - ar.mean(0), b - b.mean(0)
        scale = float((da * db).sum() / max((da * da).sum(), 1e-300))
        moved = scale * da + b.mean(0)
    pos = np.linalg.norm(moved - b, axis=1)
    return {"images": len(common), "position_median": float(np.median(pos)), "position_mean": float(pos.mean()),
            "position_max": float(pos.max()), "position_median_pct": 100.0 * float(np.median(pos)) / spread,
            "rotation_median_deg": float(np.median(rot)), "rotation_max_deg": float(max(rot)),
            "reference_spread": spread}


def export_ply(rec: pycolmap.Reconstruction, path: Path) -> None:
    tmp = path.with_name(path.name + ".part")
    rec.export_PLY(tmp)
    tmp.replace(path)


def timed(func, *args, **kwargs):
    t = time.perf_counter()
    out = func(*args, **kwargs)
    return out, time.perf_counter() - t
