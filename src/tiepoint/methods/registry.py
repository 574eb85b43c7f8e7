"""One registry: the steps and the named methods built from them.

The command line, the experiment and the report list methods from here and
nowhere else.  A named method is a pipeline of steps (see ``pipeline.py``),
so ``tiepoint methods`` shows what each one really runs.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field
from typing import Any, Callable

from . import steps as S

LUMA = "luma"
COLOUR = "rgb"


@dataclass(frozen=True)
class Range:
    """The finite numbers from ``low`` to ``high`` (either end may be open,
    or absent)."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def __contains__(self, v: Any) -> bool:
        try:
            if not math.isfinite(v):
                return False
        except OverflowError:  # an integer too large for a float: outside any range
            return False
        if self.low is not None and (v <= self.low if self.low_open else v < self.low):
            return False
        return self.high is None or (v < self.high if self.high_open else v <= self.high)

    def __str__(self) -> str:
        if self.low is not None and self.high is not None:
            return (f"in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}"
                    f"{')' if self.high_open else ']'}")
        if self.low is not None:
            return f"{'>' if self.low_open else '>='} {self.low:g}"
        return f"{'<' if self.high_open else '<='} {self.high:g}" if self.high is not None else "finite"


POSITIVE = Range(0, low_open=True)
PERCENT = Range(0, 100)


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    kind: type
    help: str = ""
    choices: tuple[str, ...] = ()
    #: the values a number may take (checked when it is set, so a bad one is refused before any image is read)
    valid: Range | None = None

    def parse(self, value: Any) -> Any:
        """Convert a value (often a string from a pipeline or the command
        line) to this parameter's type and check it, with a clear error."""
        if value is None:
            return None
        try:
            if self.kind is bool:
                if isinstance(value, str):
                    low = value.strip().lower()
                    if low in ("1", "true", "yes", "on"):
                        return True
                    if low in ("0", "false", "no", "off"):
                        return False
                    raise ValueError
                return bool(value)
            out = self.kind(value)
        except (TypeError, ValueError):
            raise ValueError(f"parameter {self.name!r} expects {self.kind.__name__}, got {value!r}") from None
        if self.choices and out not in self.choices:
            raise ValueError(f"parameter {self.name!r} must be one of {', '.join(self.choices)}, got {out!r}")
        if self.valid is not None and out not in self.valid:
            try:
                rule = self.valid if math.isfinite(out) else f"finite and {self.valid}"
            except OverflowError:  # an integer past any float
                rule = self.valid
            got = repr(out) if len(repr(out)) <= 24 else f"{repr(out)[:12]}... ({len(repr(out))} digits)"
            raise ValueError(f"parameter {self.name!r} must be {rule}, got {got}")
        return out

    def todict(self) -> dict[str, Any]:
        return {"default": self.default, "help": self.help, "choices": list(self.choices),
                "valid": str(self.valid) if self.valid else ""}


@dataclass(frozen=True)
class Step:
    """A named step: a pure function, the plane it works on, its parameters.

    ``domain`` is ``"luma"`` (Y of YIQ in, Y out; I and Q kept) or ``"rgb"``
    (the whole colour image).  Steps with an ``on`` parameter choose.
    """

    name: str
    func: Callable
    domain: str
    params: tuple[Param, ...]
    summary: str
    reference: str = ""
    #: groups of parameters that spell the same thing: setting one clears the rest
    exclusive: tuple[tuple[str, ...], ...] = ()
    #: a rule joining several parameters (the step function's own check), raising ValueError
    validate: Callable[[dict[str, Any]], Any] | None = None

    def param(self, name: str) -> Param:
        for p in self.params:
            if p.name == name:
                return p
        known = ", ".join(p.name for p in self.params) or "none"
        raise ValueError(f"step {self.name!r} has no parameter {name!r} (it takes: {known})")

    def check(self, values: dict[str, Any]) -> None:
        """Refuse values the step's function would refuse (the rules joining
        parameters; each parameter's own range is checked as it is set)."""
        if self.validate is not None:
            try:
                self.validate(values)
            except ValueError as e:
                raise ValueError(f"{self.name}: {e}") from None

    def domain_for(self, values: dict[str, Any]) -> str:
        return values.get("on", self.domain) if any(p.name == "on" for p in self.params) else self.domain

    def call(self, plane, values: dict[str, Any]):
        kwargs = {k: v for k, v in values.items() if k != "on"}
        return self.func(plane, **kwargs)


def signature_params(func: Callable, helps: dict[str, str], kinds: dict[str, type] | None = None,
                     choices: dict[str, tuple[str, ...]] | None = None, valid: dict[str, Range] | None = None,
                     skip: tuple[str, ...] = ()) -> tuple[Param, ...]:
    """The parameters of ``func`` after its first (the image), with their
    defaults from the signature; names starting with ``_`` and those in
    ``skip`` are left out."""
    out = []
    for p in list(inspect.signature(func).parameters.values())[1:]:
        if p.name.startswith("_") or p.name in skip:
            continue
        kind = (kinds or {}).get(p.name) or (type(p.default) if p.default is not None else float)
        out.append(Param(p.name, p.default, kind, helps.get(p.name, ""), (choices or {}).get(p.name, ()),
                         (valid or {}).get(p.name)))
    return tuple(out)


def _low_below_high(values: dict[str, Any]) -> None:
    if not values["low"] < values["high"]:
        raise ValueError(f"needs low < high, got low={values['low']} and high={values['high']}")


_ON = Param("on", COLOUR, str, "apply to 'rgb' (all channels) or 'luma' (Y only)", (COLOUR, LUMA))
_ON_LUMA = Param("on", LUMA, str, "apply to 'luma' (Y only) or 'rgb' (each channel)", (LUMA, COLOUR))

STEPS: dict[str, Step] = {}


def _register(step: Step) -> None:
    STEPS[step.name] = step


_register(Step("sigmoid", S.sigmoid, LUMA, signature_params(S.sigmoid, {
    "form": "'printed' (Eq. 2 as printed) or 'logit'",
    "k": "exponent of the logit form (0.5 inverse S, 2 true S)"}, choices={"form": ("printed", "logit")},
    valid={"k": POSITIVE}),
    "sigmoid normalisation of Y", "Motayyeb et al., Eq. 2"))
_register(Step("clahe", S.clahe, LUMA, signature_params(S.clahe, {
    "clip": "OpenCV clipLimit: multiple of the mean bin height (default 4)",
    "tiles": "tiles along each side (MATLAB NumTiles, OpenCV tileGridSize)",
    "tile_px": "tile side in pixels instead of a count (0: use tiles)",
    "clip_matlab": "MATLAB/adapthisteq ClipLimit (0-1): clip = 1 + 255 x value",
    "clip_skimage": "scikit-image clip_limit: clip = 256 x value",
    "stretch": "final linear min-max stretch (the tunnel CLAHE article)"},
    kinds={"clip": float, "clip_matlab": float, "clip_skimage": float, "tiles": int, "tile_px": int},
    valid={"clip": POSITIVE, "tiles": Range(1), "tile_px": Range(0)}),
    "contrast-limited adaptive histogram equalisation of Y", "Zuiderveld 1994",
    (("clip", "clip_matlab", "clip_skimage"),),
    lambda v: S.clahe_clip(v["clip"], v["clip_matlab"], v["clip_skimage"])))
_register(Step("he", S.he, LUMA, (), "global histogram equalisation of Y, 256 bins", "docs/methods.md, section 3.1"))
_register(Step("stretch", S.linear_stretch, LUMA, signature_params(S.linear_stretch, {
    "low": "percentile sent to 0", "high": "percentile sent to 1"}, valid={"low": PERCENT, "high": PERCENT}),
    "linear contrast stretch of Y between two percentiles", "the tunnel CLAHE article", validate=_low_below_high))
_register(Step("gamma", S.gamma, LUMA, signature_params(S.gamma, {"g": "exponent (below 1 brightens)"},
                                                       valid={"g": POSITIVE}) + (_ON_LUMA,),
               "power law x^g", ""))
_register(Step("autocontrast", S.autocontrast, COLOUR, signature_params(S.autocontrast, {
    "low": "lower percent point per channel", "high": "upper percent point per channel"},
    valid={"low": PERCENT, "high": PERCENT}),
    "one affine stretch for all channels from per-channel percentiles", "AMCE stage 2 (Lal et al. 2015)",
    validate=_low_below_high))
_register(Step("bilateral", S.bilateral, COLOUR, signature_params(S.bilateral, {
    "sigma_color": "range sigma on [0, 1]", "sigma_space": "spatial sigma in pixels",
    "diameter": "neighbourhood width in pixels"}, kinds={"diameter": int},
    valid={"sigma_color": POSITIVE, "sigma_space": POSITIVE, "diameter": Range(1)}) + (_ON,),
    "edge-preserving bilateral filter", "Tomasi and Manduchi 1998"))


@dataclass(frozen=True)
class Method:
    """A named method: a pipeline string, plus method-level options."""

    name: str
    pipeline: str
    summary: str
    reference: str
    options: tuple[Param, ...] = field(default_factory=tuple)
    build: Callable[..., str] | None = None

    def pipeline_for(self, options: dict[str, Any]) -> str:
        if self.build is None:
            return self.pipeline
        values = {p.name: p.parse(options.get(p.name, p.default)) for p in self.options}
        return self.build(**values)


def _amce(order: str) -> str:
    first = ["sigmoid", "clahe clip=4 tiles=8"]
    if order == "clahe-first":
        first.reverse()
    return ", ".join(first + ["autocontrast"])


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("he", "he", "histogram equalisation of the luminance", "baseline (Motayyeb et al.)"),
        Method("clahe", "clahe clip=4 tiles=8", "CLAHE on the luminance, OpenCV clip 4, 8x8 tiles",
               "Zuiderveld 1994; the tunnel CLAHE article (add stretch=true for its final stretch)"),
        Method("amce", _amce("sigmoid-first"), "sigmoid and CLAHE on Y, then auto-contrast",
               "Lal, Narasimhadhan, Kumar 2015",
               (Param("order", "sigmoid-first", str, "which of sigmoid and CLAHE runs first",
                      ("sigmoid-first", "clahe-first")),), _amce),
        Method("proposed", "sigmoid, clahe clip_matlab=0.01 tiles=8, autocontrast, bilateral",
               "YIQ, sigmoid of Y, CLAHE of Y, back to RGB, auto-contrast, bilateral filter",
               "Motayyeb et al., \"Enhancing contrast of images to improve geometric accuracy of a UAV photogrammetry project\", section 3"),
    )
}


def methods() -> list[dict[str, Any]]:
    """The registry as plain data: every named method and every step, with
    parameters and defaults (what ``tiepoint methods`` prints)."""
    out = []
    for m in METHODS.values():
        out.append({"name": m.name, "kind": "method", "pipeline": m.pipeline, "summary": m.summary,
                    "reference": m.reference,
                    "options": {p.name: p.todict() for p in m.options}})
    for s in STEPS.values():
        out.append({"name": s.name, "kind": "step", "domain": s.domain, "summary": s.summary,
                    "reference": s.reference,
                    "params": {p.name: p.todict() for p in s.params}})
    return out


def describe() -> str:
    """The registry as ``tiepoint methods`` prints it: the named methods,
    then the steps with their parameters."""
    reg = methods()
    out = ["Named methods (each is a pipeline of the steps below):", ""]
    for m in reg:
        if m["kind"] == "method":
            out += [f"  {m['name']:<10} {m['summary']}", f"  {'':<10} pipeline: {m['pipeline']}",
                    f"  {'':<10} source: {m['reference']}"]
            out += [f"  {'':<10} option {k}={o['default']}  ({o['help']}; {', '.join(o['choices'])})"
                    for k, o in m["options"].items()]
            out.append("")
    out += ["Steps (write pipelines as \"step key=value, step ...\"):", ""]
    for s in reg:
        if s["kind"] == "step":
            out.append(f"  {s['name']:<13} {s['summary']} [{s['domain']}]" + (f" - {s['reference']}" if s["reference"]
                                                                            else ""))
            for k, p in s["params"].items():
                extra = f" ({', '.join(p['choices']) or p['valid']})" if p["choices"] or p["valid"] else ""
                out.append(f"  {'':<15}{k}={p['default']}  {p['help']}{extra}")
    return "\n".join(out)
