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
    pass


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
    prefix: str = option("frame", "file name prefix")


def extract_frames(video: str | Path, out_dir: str | Path, every: int | None = None, fps: float | None = None,
                   drop_blurred: bool = False, blur_ratio: float = 0.5, window: int = 7, quality: int = 95,
                   prefix: str = "frame") -> dict:
    """Write the chosen frames of ``video`` into ``out_dir``; returns counts
    and the names written."""
    video, out_dir = Path(video), Path(out_dir)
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
    # pass 2: write the kept frames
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
                write_atomic(out_dir / name, enc.tobytes())
                names.append(name)
        i += 1
    cap.release()
    return {"video": str(video), "fps": rate, "read": i, "every": every, "chosen": len(chosen),
            "dropped_blurred": len(chosen) - len(keep), "written": len(names), "names": names,
            "seconds_between_frames": every / rate if rate > 0 else math.nan}
