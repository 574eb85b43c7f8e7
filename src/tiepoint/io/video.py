"""Video frames for Structure-from-Motion (the second paper filmed at 60 fps).

Frames are read with OpenCV's video reader, kept every N frames or at a
target rate, optionally thinned of blurred frames (variance of the
Laplacian, against the median of the neighbouring kept frames), and written
as JPEGs named ``PREFIX_NNNNNN.jpg`` by frame number, so that they sort in
time order.  Each file is written atomically.  FFmpeg's own log is off
(set ``OPENCV_FFMPEG_LOGLEVEL`` to see it): a file that is not a video gets
one line of error, not the demuxer's complaints before it.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..methods.registry import POSITIVE, Range
from ..options import option
from .files import write_atomic


class VideoError(Exception):
    exit_status = 2  # the command line's: it cannot run as given


def sharpness(frame_bgr: np.ndarray) -> float:
    """Variance of the Laplacian of the grey frame (at most 640 px wide)."""
    g = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2GRAY)
    if g.shape[1] > 640:
        g = cv2.resize(g, (640, round(g.shape[0] * 640 / g.shape[1])), interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(g, cv2.CV_32F).var())


def _open(video: Path) -> cv2.VideoCapture:
    if not video.is_file():
        raise VideoError(f"{video}: no such file")
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET; read when OpenCV first starts FFmpeg
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)  # OpenCV's own backend warnings
    try:
        cap = cv2.VideoCapture(str(video))
    finally:
        cv2.utils.logging.setLogLevel(level)
    if not cap.isOpened():
        raise VideoError(f"{video}: cannot be opened as a video")
    return cap


def frame_prefix(text: str) -> str:
    """A prefix of frame names that keeps them in the output folder: a
    plain name, not hidden (ValueError otherwise)."""
    if not text or "/" in text or "\\" in text or text.startswith(".") or any(ord(c) < 32 for c in text):
        raise ValueError(f"a frame prefix must be a plain name (no folder, not hidden), not {text!r}")
    return text


@dataclass
class FrameOptions:
    """Which frames of a video ``tiepoint frames`` writes, and how."""

    every: int | None = option(None, "keep every Nth frame (default: every frame)", kind=int, valid=Range(1))
    fps: float | None = option(None, "keep frames at about this rate", kind=float, valid=POSITIVE)
    drop_blurred: bool = option(False, "drop frames much less sharp than their neighbours (variance of the "
                                "Laplacian)")
    blur_ratio: float = option(0.5, "drop a frame below this fraction of its neighbours' median sharpness",
                               valid=POSITIVE)
    quality: int = option(95, "JPEG quality, 1-100", valid=Range(1, 100))
    prefix: str = option("frame", "file name prefix (a plain name: no folder, not hidden)", parse=frame_prefix)
    overwrite: bool = option(False, "replace files in the output folder that Tiepoint did not write (without it "
                             "such a file is never replaced: the run is refused, naming it)")


#: the record of the frames written into a folder (their names and contents), so that only they are replaced
FRAMES_RECORD = ".tiepoint-frames.json"


def _written(out_dir: Path) -> dict[str, str | None]:
    """The frames an earlier run recorded in ``out_dir``: name to SHA-256
    (None: announced, its writing not confirmed)."""
    import json

    try:
        doc = json.loads((out_dir / FRAMES_RECORD).read_text())
        frames = doc.get("frames") if isinstance(doc, dict) else None
        return {k: v for k, v in frames.items() if isinstance(k, str) and (v is None or isinstance(v, str))} \
            if isinstance(frames, dict) else {}
    except (OSError, ValueError, RecursionError):
        return {}


def _refuse_foreign(out_dir: Path, names: list[str], record: dict[str, str | None]) -> None:
    """A frame's name taken by a file Tiepoint did not write (not in the
    record, or changed since): refused, naming it."""
    from .files import sha256_file

    foreign = []
    for n in names:
        p = out_dir / n
        if p.is_symlink() or (p.exists() and (not p.is_file() or n not in record or (
                record[n] is not None and sha256_file(p) != record[n]))):
            foreign.append(n)
    if foreign:
        more = f" (and {len(foreign) - 1} more)" if len(foreign) > 1 else ""
        raise VideoError(f"{out_dir / foreign[0]}: a file Tiepoint did not write (it is not in "
                         f"{out_dir / FRAMES_RECORD}, or it changed since){more}; refusing to replace it: move it "
                         "away, choose another output folder, or pass --overwrite")


def extract_frames(video: str | Path, out_dir: str | Path, every: int | None = None, fps: float | None = None,
                   drop_blurred: bool = False, blur_ratio: float = 0.5, window: int = 7, quality: int = 95,
                   prefix: str = "frame", overwrite: bool = False) -> dict:
    """Write the chosen frames of ``video`` into ``out_dir``; returns counts
    and the names written.  A file of a frame's name that this command did
    not write (:data:`FRAMES_RECORD`) is never replaced unless
    ``overwrite``: the run is refused before it writes, naming it; one run
    at a time per folder."""
    video, out_dir = Path(video), Path(out_dir)
    frame_prefix(prefix)
    record_file = out_dir / FRAMES_RECORD
    if record_file.is_symlink() or (record_file.exists() and not record_file.is_file()):
        raise VideoError(f"{record_file}: not a file this command wrote; move it away")
    cap = _open(video)
    rate = cap.get(cv2.CAP_PROP_FPS) or 0.0
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    if every is None:
        every = max(1, round(rate / fps)) if fps and rate > 0 else 1
    if every < 1:
        raise VideoError("--every must be at least 1")
    digits = max(6, len(str(max(count, 1))))
    # pass 1: which frames, and how sharp
    chosen, sharp = [], []
    i = 0
    while True:
        ok = cap.grab()
        if not ok:
            break
        if i % every == 0:
            ok, frame = cap.retrieve()
            if ok and frame is not None:
                chosen.append(i)
                sharp.append(sharpness(frame) if drop_blurred else 0.0)
        i += 1
    cap.release()
    if i == 0:
        raise VideoError(f"{video}: no frames could be read")
    keep = set(chosen)
    if drop_blurred and len(chosen) > 2:
        s = np.asarray(sharp)
        for k, idx in enumerate(chosen):
            lo, hi = max(0, k - window), min(len(chosen), k + window + 1)
            neighbours = np.delete(s[lo:hi], k - lo)
            if neighbours.size and s[k] < blur_ratio * float(np.median(neighbours)):
                keep.discard(idx)
    # pass 2: write the kept frames, each name announced in the record before it is written
    from ..runtime import FolderLock
    from .files import write_json

    out_dir.mkdir(parents=True, exist_ok=True)
    with FolderLock(out_dir):
        record = _written(out_dir)
        planned = [f"{prefix}_{k:0{digits}d}.jpg" for k in sorted(keep)]
        if not overwrite:
            _refuse_foreign(out_dir, planned, record)
        write_json(out_dir / FRAMES_RECORD, {"frames": {**record, **{n: None for n in planned}}})
        cap = _open(video)
        names = []
        i = 0
        while True:
            ok = cap.grab()
            if not ok:
                break
            if i in keep:
                ok, frame = cap.retrieve()
                if ok and frame is not None:
                    ok, enc = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
                    name = f"{prefix}_{i:0{digits}d}.jpg"
                    data = enc.tobytes()
                    write_atomic(out_dir / name, data)
                    record[name] = hashlib.sha256(data).hexdigest()
                    names.append(name)
            i += 1
        cap.release()
        write_json(out_dir / FRAMES_RECORD, {"frames": {**record, **{n: record.get(n) for n in planned}}})
    return {"video": str(video), "fps": rate, "read": i, "every": every, "chosen": len(chosen),
            "dropped_blurred": len(chosen) - len(keep), "written": len(names), "names": names,
            "seconds_between_frames": every / rate if rate > 0 else math.nan}
