"""COLMAP's dense array files and PLY headers.

Depth and normal maps (``stereo/depth_maps/NAME.TYPE.bin``,
``stereo/normal_maps/NAME.TYPE.bin``) are COLMAP's ``Mat<float>``: an ASCII
header ``WIDTH&HEIGHT&CHANNELS&`` followed by little-endian float32 values,
channel by channel, each channel row by row.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from .images import write_atomic


def write_colmap_array(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write an H x W or H x W x C float array in COLMAP's format, atomically."""
    a = np.asarray(array, dtype="<f4")
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3:
        raise ValueError(f"expected H x W or H x W x C, got shape {a.shape}")
    h, w, c = a.shape
    head = f"{w}&{h}&{c}&".encode()
    write_atomic(path, head + np.ascontiguousarray(a.transpose(2, 0, 1)).tobytes())


def read_colmap_array(path: str | os.PathLike) -> np.ndarray:
    """Read a COLMAP ``Mat<float>`` file: H x W for one channel, else H x W x C."""
    data = Path(path).read_bytes()
    m = re.match(rb"(\d+)&(\d+)&(\d+)&", data[:64])
    if not m:
        raise ValueError(f"{path}: not a COLMAP array file (no WIDTH&HEIGHT&CHANNELS& header)")
    w, h, c = (int(g) for g in m.groups())
    body = data[m.end():]
    if len(body) != 4 * w * h * c:
        raise ValueError(f"{path}: {len(body)} bytes of data, expected {4 * w * h * c} for {w}x{h}x{c}")
    a = np.frombuffer(body, dtype="<f4").reshape(c, h, w).transpose(1, 2, 0)
    return np.array(a[..., 0] if c == 1 else a, dtype=np.float32)


def ply_counts(path: str | os.PathLike) -> dict[str, int]:
    """Element counts from a PLY header, e.g. ``{"vertex": 1200, "face": 2300}``."""
    with open(path, "rb") as f:
        head = f.read(4096)
    if not head.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file")
    end = head.find(b"end_header")
    if end < 0:
        raise ValueError(f"{path}: PLY header not terminated in its first 4 KiB")
    return {m.group(1).decode(): int(m.group(2)) for m in re.finditer(rb"element (\w+) (\d+)", head[:end])}
