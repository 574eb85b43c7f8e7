"""Pipelines on uint8 RGB images in their own bytes, with the float path's
results to the last bit.

Most pipelines people run on survey frames are luminance steps, perhaps
auto-contrast, perhaps a bilateral filter at the end: every named method is.
For those, the float path (``pipeline.run``) writes a float32 copy of the
image, its Y plane and a float32 result: about 240 MB for one 20-megapixel
frame, each written and read again.  Here every per-pixel kernel
(``kernels.luma_levels8_rgb8``, ``kernels.luma_histograms_rgb8``,
``kernels.luma_emit_rgb8``) reads the uint8 image itself as flat bytes,
recomputes Y where it needs it, and runs the float path's arithmetic,
sample for sample, in loops that vectorise.

Auto-contrast takes one pass for the channel histograms and the last pass
applies its map as it quantises; neither stores the float image.  With a
final bilateral filter the last pass goes stripe by stripe, as the filter
asks for them.
"""

from __future__ import annotations

import numpy as np

from .. import kernels as K
from .registry import LUMA
from .steps import HIST_BINS, autocontrast_map, bilateral8_striped

#: Steps that start by quantising Y to 256 levels, so the levels can be made
#: straight from the image.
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
    auto = calls[-1] if calls[-1].step.name == "autocontrast" else None
    luma = calls[:-1] if auto is not None else list(calls)
    first = 0
    if luma[0].step.name in LEVELS8_INPUT:
        y = np.empty((h, w), np.uint8)
        K.luma_levels8_rgb8(colour, False, y)
    elif (luma[0].step.name == "sigmoid" and luma[0].values.get("form") == "printed"
          and len(luma) > 1 and luma[1].step.name in LEVELS8_INPUT):
        y = np.empty((h, w), np.uint8)
        K.luma_levels8_rgb8(colour, True, y)
        first = 1
    else:
        y = np.empty((h, w), np.float32)
        K.luma_rgb8(colour, y)
    for call in luma[first:]:
        y = call.step.call(y, call.values)
    y = np.ascontiguousarray(y)
    scale = np.float32(1.0 / 255.0) if y.dtype == np.uint8 else np.float32(1.0)
    stretch = None
    if auto is not None:
        hists = K.luma_histograms_rgb8(colour, y, scale, HIST_BINS)
        stretch = autocontrast_map(hists, auto.values["low"], auto.values["high"])
    lo, gain = stretch if stretch is not None else (np.float32(0.0), np.float32(1.0))
    if bilateral is None:
        out = np.empty((h, w, 3), np.uint8)
        K.luma_emit_rgb8(colour, y, scale, lo, gain, stretch is not None, out)
        return out

    # With the filter, quantise the rows of each stripe as it asks for them,
    # and never hold the unfiltered image whole.
    def rows_of(top: int, bottom: int, buf: np.ndarray) -> np.ndarray:
        K.luma_emit_rgb8(colour[top:bottom], y[top:bottom], scale, lo, gain, stretch is not None, buf)
        return buf

    return bilateral8_striped(rows_of, (h, w, 3), **bilateral)
