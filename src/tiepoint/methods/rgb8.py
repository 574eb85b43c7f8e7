"""Pipelines on uint8 RGB images as three planes, with the float path's
results to the last bit.

Most pipelines people run on survey frames are luminance steps, perhaps
auto-contrast, perhaps a bilateral filter at the end: every named method is.
For those, the float path (``pipeline.run``) writes a float32 copy of the
image, its Y plane and a float32 result: about 240 MB for one 20-megapixel
frame, each written and read again.  Here the image is split into its three
uint8 planes instead, Y is recomputed from them where a pass needs it, and
every per-pixel kernel (``kernels.luma_levels8_planes``,
``kernels.luma_histograms_planes``, ``kernels.luma_emit_planes``) runs the
float path's arithmetic on contiguous planes, where it vectorises.

Auto-contrast takes one pass for the channel histograms and the last pass
applies its map as it quantises; neither stores the float image.  The first
pass (split, then Y) and the last (quantise, then interleave) go block by
block, so each block is still in cache for its second half.
"""

from __future__ import annotations

import cv2
import numpy as np

from .. import kernels as K
from .registry import LUMA
from .steps import _HIST_BINS, autocontrast_map, bilateral8_striped

#: Steps that start by quantising Y to 256 levels, so the levels can be made
#: straight from the planes.
LEVELS8_INPUT = frozenset({"clahe", "he"})


def applies(colour: np.ndarray, calls: list) -> bool:
    """Whether :func:`run` takes this pipeline: a uint8 RGB image, and one or
    more luminance steps followed by at most one auto-contrast (the caller
    passes a final 8-bit bilateral filter to :func:`run` separately)."""
    if colour.dtype != np.uint8 or colour.ndim != 3 or colour.shape[2] != 3 or not calls:
        return False
    body = calls[:-1] if calls[-1].step.name == "autocontrast" else calls
    return bool(body) and all(c.step.domain_for(c.values) == LUMA for c in body)


def run(colour: np.ndarray, calls: list, bilateral: dict | None = None) -> np.ndarray:
    """The pipeline ``calls`` (see :func:`applies`) on uint8 RGB ``colour``,
    then, given its parameters (``sigma_color``, ``sigma_space``,
    ``diameter``), the 8-bit bilateral filter (``steps.bilateral8``); a new
    uint8 HxWx3 image, equal to what the float path gives."""
    h, w = colour.shape[:2]
    colour = np.ascontiguousarray(colour)
    planes = [np.empty((h, w), np.uint8) for _ in range(3)]
    auto = calls[-1] if calls[-1].step.name == "autocontrast" else None
    luma = calls[:-1] if auto is not None else list(calls)
    first, levels, sigmoid = 0, False, False
    if luma[0].step.name in LEVELS8_INPUT:
        levels = True
    elif (luma[0].step.name == "sigmoid" and luma[0].values.get("form") == "printed"
          and len(luma) > 1 and luma[1].step.name in LEVELS8_INPUT):
        levels, sigmoid, first = True, True, 1
    y = np.empty((h, w), np.uint8 if levels else np.float32)
    for a, b in _blocks(h, w):  # split a block, then make its Y while the block is in cache
        p = [q[a:b] for q in planes]
        cv2.split(colour[a:b], p)
        if levels:
            K.luma_levels8_planes(*p, sigmoid, y[a:b])
        else:
            K.luma_planes(*p, y[a:b])
    for call in luma[first:]:
        y = call.step.call(y, call.values)
    y = np.ascontiguousarray(y)
    scale = np.float32(1.0 / 255.0) if y.dtype == np.uint8 else np.float32(1.0)
    stretch = None
    if auto is not None:
        hists = K.luma_histograms_planes(*planes, y, scale, _HIST_BINS)
        stretch = autocontrast_map(hists, auto.values["low"], auto.values["high"])
    lo, gain = stretch if stretch is not None else (np.float32(0.0), np.float32(1.0))
    if bilateral is None:
        out = np.empty((h, w, 3), np.uint8)
        for a, b in _blocks(h, w):  # quantise a block in place, then interleave it while it is in cache
            p = [q[a:b] for q in planes]
            K.luma_emit_planes(*p, y[a:b], scale, lo, gain, stretch is not None, *p)
            cv2.merge(p, out[a:b])
        return out
    # With the filter, quantise and interleave stripe by stripe as it asks
    # for them (the stripes overlap by the filter's radius, so nothing is
    # quantised in place), and never hold the unfiltered image whole.
    scratch: list[np.ndarray] = []  # the quantised planes of one stripe, grown as needed

    def rows_of(top: int, bottom: int, buf: np.ndarray) -> np.ndarray:
        n = bottom - top
        if not scratch or scratch[0].shape[1] < n:
            scratch[:] = [np.empty((3, n, w), np.uint8)]
        dp = [scratch[0][c, :n] for c in range(3)]
        K.luma_emit_planes(*(q[top:bottom] for q in planes), y[top:bottom], scale, lo, gain,
                           stretch is not None, *dp)
        return cv2.merge(dp, buf)

    return bilateral8_striped(rows_of, (h, w, 3), **bilateral)


_BLOCK_BYTES = 1 << 20  # three planes' rows per block: about 1 MB, which stays in cache


def _blocks(h: int, w: int):
    """Row ranges of blocks for the split and merge passes."""
    rows = max(1, _BLOCK_BYTES // (3 * w))
    for a in range(0, h, rows):
        yield a, min(a + rows, h)
