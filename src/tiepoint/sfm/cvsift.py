"""SIFT by OpenCV, written into COLMAP's database: one detection serves a
whole threshold sweep.

OpenCV's SIFT (Lowe's difference-of-Gaussians detector and descriptor, the
detector COLMAP's VLFeat implements too) gives each keypoint its
``response``, the magnitude of its interpolated DoG extremum on the
image's [0, 1] scale, which is what a peak threshold cuts.  So the
keypoints of a peak threshold ``t`` are those of a lower one whose response
reaches ``t``: one detection at a sweep's lowest threshold, filtered, gives
each member exactly the keypoints a detection at its own threshold would
(:func:`keypoints_at`).  With a cap on the features (``max_features``, the
strongest kept) the members' sets are nested, so the descriptors of the
lowest threshold's serve them all.

Keypoints are written as COLMAP writes its own: pixel centres at +0.5, an
affine shape from the scale and orientation, descriptors as RootSIFT
quantised to bytes (L1-normalised, square-rooted, times 512, clamped to
255), into a database whose cameras and images (with their EXIF focal
length and GPS pose priors) COLMAP's own reader made
(``pycolmap.import_images``), so COLMAP's matchers and mappers take it as
their own.  The images are read at up to ``max_image_size`` (shrunk with
area averaging, never enlarged), as COLMAP reads them; OpenCV always starts
its pyramid at twice the image (COLMAP's first octave -1).

A threshold means about the same for both detectors: for the keypoint
count COLMAP finds at a peak threshold, OpenCV's responses reach 0.67 to
0.98 of that threshold (four images of lom, the demo survey and brighton),
so :data:`RESPONSE_PER_PEAK` relates them (docs/scale.md).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pycolmap

#: OpenCV's response for a keypoint at COLMAP's peak threshold ``t`` is about this times ``t`` (calibrated on
#: keypoint counts, module docstring)
RESPONSE_PER_PEAK = 0.85
#: OpenCV's contrastThreshold is compared with the response times its layers per octave
LAYERS = 3
#: the detection's own floor under the lowest threshold asked for (its keypoints must be a superset)
FLOOR = 0.999


@dataclass
class Detection:
    """The keypoints of one image, strongest first, with their descriptors:
    ``keypoints`` N x 6 in COLMAP's format (x, y, a11, a12, a21, a22, in the
    image's own pixels), ``response`` N, ``descriptors`` N x 128 bytes."""

    keypoints: np.ndarray
    response: np.ndarray
    descriptors: np.ndarray
    seconds: float = 0.0

    def save(self, path: Path) -> None:
        from ..io.files import save_arrays

        save_arrays(path, keypoints=self.keypoints, response=self.response, descriptors=self.descriptors,
                    seconds=np.float64(self.seconds))

    @classmethod
    def load(cls, path: Path) -> "Detection | None":
        """The detection kept at ``path``; None where it is missing or cannot be trusted."""
        from ..io.files import load_arrays

        z = load_arrays(path, ("keypoints", "response", "descriptors", "seconds"))
        if z is None:
            return None
        k, r, d, secs = z["keypoints"], z["response"], z["descriptors"], z["seconds"]
        if r.dtype != np.float32 or r.ndim != 1 or secs.dtype.kind != "f" or secs.shape != ():
            return None
        n = len(r)
        if k.dtype != np.float32 or k.shape != (n, 6) or d.dtype != np.uint8 or d.shape != (n, 128):
            return None
        return cls(k, r, d, float(secs))


def opencv_grey(path: Path, max_image_size: int) -> tuple[np.ndarray, float, float]:
    """The image as OpenCV's SIFT reads it (COLMAP's reader is
    :func:`tiepoint.sfm.reconstruct.read_grey`): 8-bit grey in its stored
    layout (the EXIF orientation not applied, as COLMAP reads it), shrunk
    to ``max_image_size`` on its longest side; and the factors from its
    pixels to the original's."""
    grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION | cv2.IMREAD_ANYDEPTH)
    if grey is None:
        raise ValueError(f"{path}: OpenCV cannot read it")
    if grey.dtype != np.uint8:
        grey = np.round(grey.astype(np.float32) * (255.0 / 65535.0)).astype(np.uint8)
    h, w = grey.shape
    s = min(1.0, max_image_size / max(h, w))
    if s < 1.0:
        grey = cv2.resize(grey, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    return grey, w / grey.shape[1], h / grey.shape[0]


def rootsift_bytes(d: np.ndarray) -> np.ndarray:
    """SIFT descriptors as COLMAP stores them: L1-normalised, square-rooted
    (RootSIFT), times 512, rounded and clamped to a byte."""
    d = np.asarray(d, np.float32).reshape(-1, 128)
    d = d / np.maximum(np.abs(d).sum(1, keepdims=True), 1e-12)
    return np.minimum(np.round(512.0 * np.sqrt(d)), 255).astype(np.uint8)


def detect(path: Path, max_image_size: int, lowest_peak: float, max_features: int) -> Detection:
    """One image's keypoints down to ``lowest_peak`` (COLMAP's scale), the
    ``max_features`` strongest, with their descriptors."""
    t = time.perf_counter()
    grey, sx, sy = opencv_grey(path, max_image_size)
    floor = FLOOR * RESPONSE_PER_PEAK * lowest_peak
    sift = cv2.SIFT_create(nfeatures=0, contrastThreshold=LAYERS * floor, edgeThreshold=10, sigma=1.6)
    kps = [k for k in sift.detect(grey, None) if k.response >= floor]
    order = sorted(range(len(kps)), key=lambda i: (-kps[i].response, kps[i].pt[1], kps[i].pt[0], kps[i].angle))
    kps = [kps[i] for i in order[:max_features]]
    kps, desc = sift.compute(grey, kps) if kps else ([], np.zeros((0, 128), np.float32))
    xy = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
    scale = np.array([k.size / 2.0 for k in kps], np.float32) * np.float32(sx)
    angle = -np.deg2rad(np.array([k.angle for k in kps], np.float32))
    c, s = np.cos(angle) * scale, np.sin(angle) * scale
    keypoints = np.stack([(xy[:, 0] + 0.5) * sx, (xy[:, 1] + 0.5) * sy, c, -s, s, c], 1).astype(np.float32)
    return Detection(keypoints, np.array([k.response for k in kps], np.float32), rootsift_bytes(desc),
                     time.perf_counter() - t)


def keypoints_at(det: Detection, peak: float, max_features: int) -> tuple[np.ndarray, np.ndarray]:
    """The keypoints and descriptors a detection at ``peak`` would give:
    those whose response reaches it, the ``max_features`` strongest."""
    n = min(int(np.count_nonzero(det.response >= RESPONSE_PER_PEAK * peak)), max_features)
    return det.keypoints[:n], det.descriptors[:n]


def write_database(database: Path, image_dir: Path, names: list[str], camera_mode, reader: pycolmap.ImageReaderOptions,
                   features: Callable[[str], tuple[np.ndarray, np.ndarray]]) -> None:
    """A new COLMAP database at ``database``: the cameras and images COLMAP's
    reader makes of ``names`` (their EXIF focal length, GPS pose priors),
    and each image's keypoints and descriptors from ``features(name)``."""
    pycolmap.Database.open(database).close()
    pycolmap.import_images(database, image_dir, camera_mode, image_names=names, options=reader)
    db = pycolmap.Database.open(database)
    try:
        for im in sorted(db.read_all_images(), key=lambda im: im.image_id):
            k, d = features(im.name)
            db.write_keypoints(im.image_id, np.ascontiguousarray(k, np.float32))
            db.write_descriptors(im.image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT,
                                                                          np.ascontiguousarray(d, np.uint8)))
    finally:
        db.close()


def _try_lock(path: Path) -> int | None:
    """An exclusive lock on ``path`` if no other process holds it, else
    None; -1 where no lock file can be made there (a link in its place is
    never followed: the work is done without one)."""
    import fcntl

    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o666)
    except OSError:
        return -1
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return fd
    except OSError:
        os.close(fd)
        return None


def detections(image_dir: Path, names: list[str], cache: Path, keys: dict[str, str], max_image_size: int,
               lowest_peak: float, max_features: int, threads: int = 1,
               progress: Callable[[int, int, float], None] | None = None) -> dict[str, Detection]:
    """Every image's :class:`Detection`, from the ``cache`` folder where one
    is there (``keys[name]`` names it: the image's content and the
    detector's options), else detected and saved there.  Runs in other
    processes on the same images share the cache and split the work: an
    image another is detecting (its lock held) is left to it and taken from
    the cache later, so each is detected once.  ``threads`` detect at once,
    each image alone, so the keypoints are the same whatever their number;
    ``progress(done, total, seconds)`` as images are done."""
    from concurrent.futures import ThreadPoolExecutor

    cache.mkdir(parents=True, exist_ok=True)
    out: dict[str, Detection] = {}
    t0 = time.perf_counter()
    cv2.setNumThreads(1)

    def one(name: str) -> Detection | None:
        path = cache / f"{keys[name]}.npz"
        det = Detection.load(path)  # None where missing or damaged: a damaged file costs a detection
        if det is not None:
            return det
        fd = _try_lock(cache / f".{keys[name]}.lock")
        if fd is None:
            return None  # another process detects it
        try:
            det = Detection.load(path)  # it may have finished it just before
            if det is None:
                det = detect(image_dir / name, max_image_size, lowest_peak, max_features)
                det.save(path)
            return det
        finally:
            if fd >= 0:
                os.close(fd)

    pending = list(names)
    with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
        while pending:
            left = []
            for name, det in zip(pending, pool.map(one, pending)):
                if det is None:
                    left.append(name)
                    continue
                out[name] = det
                if progress is not None:
                    progress(len(out), len(names), time.perf_counter() - t0)
            if left == pending:
                time.sleep(0.05)
            pending = left
    return {n: out[n] for n in names}
