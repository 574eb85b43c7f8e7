"""Pipelines: a list of named steps a user can write down.

``"sigmoid, clahe clip=3 tiles=8, autocontrast, bilateral sigma_color=0.1"``
is parsed into steps from the registry; a named method (``"proposed"``) may
stand in a pipeline too and expands to its own steps.  Running a pipeline
converts the image to float32 once, keeps consecutive luminance steps in YIQ
without going back to RGB between them (as the first paper's method does),
and quantises once at the end to the input's dtype.  Alpha passes through.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import kernels as K
from .colour import SCALE, check_image, luminance, merge_alpha, split_alpha, to_float
from .steps import bilateral8, from_levels8
from . import rgb8
from .registry import LUMA, METHODS, STEPS, Step


@dataclass(frozen=True)
class StepCall:
    step: Step
    values: dict[str, Any]

    def describe(self) -> str:
        parts = [self.step.name]
        for p in self.step.params:
            v = self.values.get(p.name)
            if v is not None:
                parts.append(f"{p.name}={str(v).lower() if isinstance(v, bool) else v}")
        return " ".join(parts)


class Pipeline(tuple):
    """A tuple of :class:`StepCall`; ``str()`` gives the canonical pipeline
    string with every parameter spelled out."""

    def __str__(self) -> str:
        return ", ".join(c.describe() for c in self)


def _set(step: Step, values: dict[str, Any], key: str, raw: Any) -> None:
    param = step.param(key)
    for group in step.exclusive:
        if key in group:
            for other in group:
                values[other] = None
    try:
        values[key] = param.parse(raw)
    except ValueError as e:
        raise ValueError(f"{step.name}: {e}") from None


def _make_call(name: str, assignments: list[tuple[str, Any]]) -> StepCall:
    step = STEPS[name]
    values = {p.name: p.default for p in step.params}
    for key, raw in assignments:
        _set(step, values, key, raw)
    return StepCall(step, values)


def parse(text: str) -> Pipeline:
    """Parse a pipeline string.  Each comma-separated item is a step or a
    named method followed by ``key=value`` settings."""
    calls: list[StepCall] = []
    items = [item.strip() for item in text.split(",")]
    if not any(items):
        raise ValueError("empty pipeline")
    for item in items:
        if not item:
            raise ValueError(f"empty step in pipeline {text!r}")
        name, *tokens = item.split()
        assignments = []
        for tok in tokens:
            key, eq, raw = tok.partition("=")
            if not eq or not key or raw == "":
                raise ValueError(f"expected key=value after {name!r}, got {tok!r}")
            assignments.append((key, raw))
        if name in STEPS:
            calls.append(_make_call(name, assignments))
        elif name in METHODS:
            calls.extend(resolve(name, **dict(assignments)))
        else:
            raise ValueError(f"unknown step or method {name!r} (known methods: {', '.join(METHODS)}; "
                             f"steps: {', '.join(STEPS)})")
    return _checked(calls)


def _checked(calls: list[StepCall]) -> Pipeline:
    """The calls as a :class:`Pipeline`, once every step's joint rules hold
    (each value's own range was checked as it was set)."""
    for c in calls:
        c.step.check(c.values)
    return Pipeline(calls)


def resolve(method: str | Pipeline, **params: Any) -> Pipeline:
    """A :class:`Pipeline` from a method name or a pipeline string, with
    ``params`` applied.  A parameter is named ``param`` where only one step
    has it, or ``step.param`` (``clahe.clip``); method options such as AMCE's
    ``order`` are plain names."""
    if isinstance(method, Pipeline):
        base = method
    elif method in METHODS:
        m = METHODS[method]
        opts = {p.name for p in m.options}
        base = parse(m.pipeline_for({k: v for k, v in params.items() if k in opts}))
        params = {k: v for k, v in params.items() if k not in opts}
    elif isinstance(method, str):
        base = parse(method)
    else:
        raise TypeError("method must be a name or a pipeline string")
    if not params:
        return base
    calls = [StepCall(c.step, dict(c.values)) for c in base]
    for key, raw in params.items():
        key = key.replace("__", ".")
        step_name, dot, pname = key.rpartition(".")
        targets = [c for c in calls if (not dot or c.step.name == step_name)
                   and any(p.name == pname for p in c.step.params)]
        if not targets:
            raise ValueError(f"no step in {str(base)!r} takes parameter {key!r}")
        if not dot and len({c.step.name for c in targets}) > 1:
            names = ", ".join(sorted({c.step.name for c in targets}))
            raise ValueError(f"parameter {pname!r} is ambiguous ({names}): write step.{pname}")
        for c in targets:
            _set(c.step, c.values, pname, raw)
    return _checked(calls)


def run(image: np.ndarray, pipeline: Pipeline) -> np.ndarray:
    """Apply a pipeline to an image array; a new array of the same shape and
    dtype comes back.

    The image is converted to float32 once.  A run of luminance steps works
    on Y alone; when a colour step follows (or at the end) the change of Y is
    put back into RGB with I and Q kept and MATLAB's gamut handling
    (``kernels.apply_luma``).  Luminance planes of 256 levels (what CLAHE and
    HE return) stay 8-bit until a step needs floats.  The result is quantised
    once; when the last step is the bilateral filter and the image is 8-bit,
    the filter runs on the quantised image (OpenCV's 8-bit kernel).  A uint8
    RGB image whose pipeline is luminance steps and at most an auto-contrast
    (then perhaps that filter) takes ``rgb8.py``, which works in the image's
    own bytes and gives the same ones.
    """
    check_image(image)
    colour, alpha = split_alpha(image)
    calls = list(pipeline)
    last8 = None  # the parameters of a final bilateral filter on the quantised 8-bit image
    if (colour.dtype == np.uint8 and calls and calls[-1].step.name == "bilateral"
            and calls[-1].step.domain_for(calls[-1].values) != LUMA):
        last8 = {k: v for k, v in calls.pop().values.items() if k != "on"}
    if rgb8.applies(colour, calls):
        out = rgb8.run(colour, calls, last8)  # the filter included
        last8 = None
    elif colour.ndim == 2 or colour.shape[2] == 1:
        f = to_float(colour)
        for call in calls:
            f = call.step.call(f, call.values)
        out = _quantise(f, colour.dtype)
    else:
        f = np.empty(colour.shape, np.float32)
        y = np.empty(colour.shape[:2], np.float32)
        K.to_float_luma(np.ascontiguousarray(colour), np.float32(1.0 / SCALE.get(colour.dtype, 1.0)), f, y)
        y_old = y  # f and y are this function's own buffers from here on
        for call in calls:
            if call.step.domain_for(call.values) == LUMA:
                if y is None:
                    y_old = y = luminance(f)
                y = call.step.call(y, call.values)
            else:
                if y is not None and y is not y_old:
                    _put_luma(f, y_old, y)
                y_old = y = None
                if call.step.name == "autocontrast":
                    f = call.step.call(f, {**call.values, "_inplace": True})
                else:
                    f = call.step.call(f, call.values)
        if y is not None and y is not y_old:
            _put_luma(f, y_old, y)
        out = _quantise(f, colour.dtype)
    if last8 is not None:
        out = bilateral8(out, **last8)
    if len(colour.shape) == 3 and out.ndim == 2:
        out = out[..., None]
    return merge_alpha(out, alpha)


def _put_luma(rgb: np.ndarray, y_old: np.ndarray, y_new: np.ndarray) -> None:
    scale = np.float32(1.0 / 255.0) if y_new.dtype == np.uint8 else np.float32(1.0)
    K.apply_luma(rgb, y_old, np.ascontiguousarray(y_new), scale)


def _quantise(f: np.ndarray, dtype: np.dtype) -> np.ndarray:
    dtype = np.dtype(dtype)
    if f.dtype == np.uint8:  # a plane of 256 levels
        if dtype == np.uint8:
            return f
        f = from_levels8(f)
    if dtype == np.float32:
        return np.clip(f, 0.0, 1.0).astype(np.float32, copy=False)
    out = np.empty(f.shape, dtype)
    K.quantise(np.ascontiguousarray(f, dtype=np.float32), np.float32(255.0 if dtype == np.uint8 else 65535.0), out)
    return out
