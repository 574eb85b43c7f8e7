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
applies its map as it quantises; neither stores the float image.
"""

from __future__ import annotations

import cv2
import numpy as np

from .. import kernels as K
from .registry import LUMA
from .steps import _HIST_BINS, autocontrast_map

#: Steps that start by quantising Y to 256 levels, so the levels can be made
#: straight from the planes.
LEVELS8_INPUT = frozenset({"clahe", "he"})


def applies(colour: np.ndarray, calls: list) -> bool:
    """Whether :func:`run` takes this pipeline: a uint8 RGB image, and one or
    more luminance steps followed by at most one auto-contrast (a final
    bilateral filter is the caller's)."""
    if colour.dtype != np.uint8 or colour.ndim != 3 or colour.shape[2] != 3 or not calls:
        return False
    body = calls[:-1] if calls[-1].step.name == "autocontrast" else calls
    return bool(body) and all(c.step.domain_for(c.values) == LUMA for c in body)


def run(colour: np.ndarray, calls: list) -> np.ndarray:
    """The pipeline ``calls`` (see :func:`applies`) on uint8 RGB ``colour``;
    a new uint8 HxWx3 image, equal to what the float path gives."""
    h, w = colour.shape[:2]
    planes = [np.empty((h, w), np.uint8) for _ in range(3)]
    cv2.split(np.ascontiguousarray(colour), planes)
    auto = calls[-1] if calls[-1].step.name == "autocontrast" else None
    luma = calls[:-1] if auto is not None else list(calls)
    first = 0
    if luma[0].step.name in LEVELS8_INPUT:
        y = np.empty((h, w), np.uint8)
        K.luma_levels8_planes(*planes, False, y)
    elif (luma[0].step.name == "sigmoid" and luma[0].values.get("form") == "printed"
          and len(luma) > 1 and luma[1].step.name in LEVELS8_INPUT):
        y = np.empty((h, w), np.uint8)
        K.luma_levels8_planes(*planes, True, y)
        first = 1
    else:
        y = np.empty((h, w), np.float32)
        K.luma_planes(*planes, y)
    for call in luma[first:]:
        y = call.step.call(y, call.values)
    y = np.ascontiguousarray(y)
    scale = np.float32(1.0 / 255.0) if y.dtype == np.uint8 else np.float32(1.0)
    stretch = None
    if auto is not None:
        hists = K.luma_histograms_planes(*planes, y, scale, _HIST_BINS)
        stretch = autocontrast_map(hists, auto.values["low"], auto.values["high"])
    lo, gain = stretch if stretch is not None else (np.float32(0.0), np.float32(1.0))
    K.luma_emit_planes(*planes, y, scale, lo, gain, stretch is not None, *planes)  # in place, row by row
    return cv2.merge(planes, np.empty((h, w, 3), np.uint8))
