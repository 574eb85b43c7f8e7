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

from .colour import check_image, from_float, merge_alpha, rgb_to_yiq, split_alpha, to_float, yiq_to_rgb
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
    values[key] = param.parse(raw)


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
            known = ", ".join(list(METHODS) + list(STEPS))
            raise ValueError(f"unknown step or method {name!r} (known: {known})")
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
    return Pipeline(calls)


def run(image: np.ndarray, pipeline: Pipeline) -> np.ndarray:
    """Apply a pipeline to an image array; a new array of the same shape and
    dtype comes back."""
    check_image(image)
    colour, alpha = split_alpha(image)
    f = to_float(colour)
    is_colour = f.ndim == 3
    yiq = None  # when set, the image is held as YIQ and ``f`` is stale
    for call in pipeline:
        domain = call.step.domain_for(call.values)
        if not is_colour:
            f = call.step.call(f, call.values).astype(np.float32, copy=False)
        elif domain == LUMA:
            if yiq is None:
                yiq = rgb_to_yiq(f)
            yiq[..., 0] = call.step.call(np.ascontiguousarray(yiq[..., 0]), call.values)
        else:
            if yiq is not None:
                f, yiq = yiq_to_rgb(yiq), None
            f = call.step.call(f, call.values).astype(np.float32, copy=False)
    if yiq is not None:
        f = yiq_to_rgb(yiq)
    out = from_float(f, colour.dtype, colour.shape)
    return merge_alpha(out, alpha)
