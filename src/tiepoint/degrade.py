"""Degradations that make test inputs, as the first paper does
(docs/methods.md, section 8): contrast reduction, low-light synthesis with
Poisson-Gaussian noise, lamp or lens fall-off (vignetting), and a night
exposure from a camera model (linear light, photons, read noise, the
sRGB tone curve).

Pure array functions: same shape and dtype out; alpha passes through.
Random choices come from ``numpy.random.default_rng(seed)``.  A registry
(``DEGRADATIONS``, like the methods' one) names them with typed, checked
parameters, and :func:`resolve_degradation` gives a callable that seeds
each file from its name.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .methods.colour import check_image, from_float, luminance, merge_alpha, split_alpha, to_float
from .methods.registry import POSITIVE, Param, Range, signature_params


def _apply(image: np.ndarray, func) -> np.ndarray:
    check_image(image)
    colour, alpha = split_alpha(image)
    out = func(to_float(colour))
    return merge_alpha(from_float(np.clip(out, 0.0, 1.0).astype(np.float32), colour.dtype, colour.shape), alpha)


def reduce_contrast(image: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """``x' = mean + alpha (x - mean)`` per channel around the grey mean,
    0 < alpha < 1 (first paper's contrast reduction)."""
    if not 0.0 < alpha <= 1.0:
        raise ValueError("contrast alpha must be in (0, 1]")

    def f(x):
        mu = np.float32(luminance(x).mean())
        return mu + np.float32(alpha) * (x - mu)

    return _apply(image, f)


def low_light(image: np.ndarray, a: float = 0.95, beta: float = 0.6, gamma: float = 2.5,
              peak: float = 200.0, sigma: float = 0.01, seed: int = 0) -> np.ndarray:
    """Low-light synthesis ``x' = beta (a x)^gamma`` then Poisson-Gaussian
    noise ``Poisson(x' peak) / peak + N(0, sigma^2)``, clipped.

    Typical a in [0.9, 1], beta in [0.5, 1], gamma in [1.5, 5]; ``peak`` is
    the photon count of a white pixel (lower is noisier; 0 turns shot noise
    off), ``sigma`` the read noise on [0, 1].  Seeded.
    """
    if gamma <= 0 or beta <= 0 or a <= 0:
        raise ValueError("low_light needs positive a, beta and gamma")
    rng = np.random.default_rng(seed)

    def f(x):
        y = np.float32(beta) * np.power(np.float32(a) * x, np.float32(gamma))
        if peak > 0:
            y = rng.poisson(y.astype(np.float64) * peak).astype(np.float32) / np.float32(peak)
        if sigma > 0:
            y = y + rng.normal(0.0, sigma, size=y.shape).astype(np.float32)
        return y

    return _apply(image, f)


def vignette(image: np.ndarray, strength: float = 0.6, power: float = 2.0,
             centre: tuple[float, float] = (0.5, 0.5)) -> np.ndarray:
    """Radial fall-off ``x' = x (1 - strength r^power)``, r the distance from
    ``centre`` (fractions of width and height) over the half-diagonal: a lamp
    or lens that lights the middle of the frame best."""
    if not 0.0 <= strength < 1.0:
        raise ValueError("vignette strength must be in [0, 1)")

    def f(x):
        gain = falloff(x.shape, strength, power, centre)
        return x * (gain[..., None] if x.ndim == 3 else gain)

    return _apply(image, f)


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """The sRGB transfer function undone (IEC 61966-2-1): encoded values in
    [0, 1] to linear light."""
    x = np.asarray(x, np.float32)
    return np.where(x <= np.float32(0.04045), x / np.float32(12.92),
                    np.power((x + np.float32(0.055)) / np.float32(1.055), np.float32(2.4))).astype(np.float32)


def linear_to_srgb(y: np.ndarray) -> np.ndarray:
    """The sRGB transfer function (IEC 61966-2-1), the camera's tone curve
    of :func:`night`: linear light in [0, 1] to encoded values."""
    y = np.clip(np.asarray(y, np.float32), 0.0, 1.0)
    return np.where(y <= np.float32(0.0031308), y * np.float32(12.92),
                    np.float32(1.055) * np.power(y, np.float32(1 / 2.4)) - np.float32(0.055)).astype(np.float32)


def falloff(shape: tuple[int, ...], strength: float, power: float = 2.0,
            centre: tuple[float, float] = (0.5, 0.5)) -> np.ndarray:
    """The gain ``1 - strength r^power`` of :func:`vignette` over an image
    of ``shape``: ``r`` the distance from ``centre`` over the half-diagonal."""
    h, w = shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cx, cy = centre[0] * (w - 1), centre[1] * (h - 1)
    r = np.hypot((xx - cx) / max(cx, 1.0), (yy - cy) / max(cy, 1.0)) / np.sqrt(2.0)
    return 1.0 - np.float32(strength) * np.power(r, np.float32(power))  # float64, as vignetting has always been


def night(image: np.ndarray, gain: float = 0.015, photons: float = 200.0, read_noise: float = 2.0,
          vignetting: float = 0.5, iso: float = 1.0, seed: int = 0) -> np.ndarray:
    """A night exposure of a well-lit photograph, from a camera model.

    The pixels ``x`` go back to linear light ``L`` (the sRGB curve undone,
    :func:`srgb_to_linear`); the lens's fall-off ``V = 1 - vignetting r^2``
    (:func:`falloff`) dims the corners.  At night a pixel that was white by
    day collects ``photons`` photons on average, so the sensor counts
    ``e ~ Poisson(photons V L)`` electrons, and reads them with Gaussian read
    noise of ``read_noise`` electrons.  The signal in linear light is
    ``iso gain (e + N(0, read_noise^2)) / photons``: the day's light times
    ``gain`` (the night's light against the day's), with shot and read
    noise, brightened by ``iso`` (the camera's gain after the sensor, which
    brightens the noise with it).  Clipped to [0, 1], it goes through the
    sRGB curve (:func:`linear_to_srgb`), the tone curve of the camera that
    wrote the JPEG, and is quantised once when written.

    Typical: ``gain`` 0.01 to 0.05 (a mean grey of about 12 of 255 at
    0.015 on a daylight survey), ``photons`` 40 (very noisy) to 1,000
    (dusk), ``read_noise`` 1 to 5 electrons, ``iso`` 1.  Each channel is
    counted apart (no Bayer mosaic, no demosaicing).  Seeded.
    """
    if not (gain > 0 and photons > 0 and iso > 0):
        raise ValueError("night needs positive gain, photons and iso")
    if not 0.0 <= vignetting < 1.0:
        raise ValueError("night vignetting must be in [0, 1)")
    rng = np.random.default_rng(seed)

    def f(x):
        lin = srgb_to_linear(x)
        v = falloff(lin.shape, vignetting)
        mean = np.float64(photons) * lin.astype(np.float64) * (v[..., None] if lin.ndim == 3 else v)
        e = rng.poisson(mean).astype(np.float64)
        if read_noise > 0:
            e += rng.normal(0.0, read_noise, size=e.shape)
        return linear_to_srgb((np.float64(iso * gain) * e / np.float64(photons)).astype(np.float32))

    return _apply(image, f)


@dataclass(frozen=True)
class Degradation:
    """A named degradation: a pure function, its parameters, and whether it
    takes a noise ``seed``."""

    name: str
    func: Callable
    params: tuple[Param, ...]
    summary: str
    seeded: bool = False

    def param(self, name: str) -> Param:
        for p in self.params:
            if p.name == name:
                return p
        raise ValueError(f"{self.name} has no parameter {name!r} (it takes: {', '.join(p.name for p in self.params)})")


@dataclass(frozen=True)
class DegradationCall:
    """A degradation with its parameter values and the run's seed; call it
    on an image array and the file's name."""

    degradation: Degradation
    values: dict[str, Any]
    seed: int = 0

    def seed_for(self, name: str) -> int:
        """The noise seed of the file ``name``: the run's seed plus the
        CRC-32 of the name, so a file's noise does not depend on the other
        files of the run or their order."""
        return self.seed + zlib.crc32(name.encode())

    def __call__(self, image: np.ndarray, name: str = "") -> np.ndarray:
        seed = {"seed": self.seed_for(name)} if self.degradation.seeded else {}
        return self.degradation.func(image, **self.values, **seed)


#: the most photons at white a noise model takes: a sensor's full well holds about 10^4 to 10^5 electrons, and
#: NumPy's Poisson sampler refuses a mean past about 10^19 (a value past it failed every file, not the option)
MAX_PHOTONS = 1e7

DEGRADATIONS: dict[str, Degradation] = {d.name: d for d in (
    Degradation("contrast", reduce_contrast, signature_params(reduce_contrast, {
        "alpha": "contrast kept around the grey mean (1: unchanged)"}, valid={"alpha": Range(0, 1, low_open=True)}),
        "contrast reduction x' = mean + alpha (x - mean)"),
    Degradation("lowlight", low_light, signature_params(low_light, {
        "a": "scale before the power law", "beta": "scale after it", "gamma": "exponent (above 1 darkens)",
        "peak": "photons of a white pixel (lower is noisier; 0: no shot noise)",
        "sigma": "read noise on [0, 1] (0: none)"},
        valid={"a": POSITIVE, "beta": POSITIVE, "gamma": POSITIVE, "peak": Range(0, MAX_PHOTONS), "sigma": Range(0)},
        skip=("seed",)),
        "low light x' = beta (a x)^gamma with Poisson-Gaussian noise", seeded=True),
    Degradation("vignette", vignette, signature_params(vignette, {
        "strength": "darkening at the corners (0: none)", "power": "exponent of the radial fall-off"},
        valid={"strength": Range(0, 1, high_open=True), "power": POSITIVE}, skip=("centre",)),
        "radial fall-off x' = x (1 - strength r^power)"),
    Degradation("night", night, signature_params(night, {
        "gain": "the night's light against the day's, in linear light",
        "photons": "photons a pixel white by day collects at night (lower is noisier)",
        "read_noise": "read noise, electrons (0: none)",
        "vignetting": "lens fall-off at the corners, 1 - v r^2 (0: none)",
        "iso": "the camera's gain after the sensor (1: the exposure as it fell)"},
        valid={"gain": Range(0, 1, low_open=True), "photons": Range(0, MAX_PHOTONS, low_open=True),
               "read_noise": Range(0),
               "vignetting": Range(0, 1, high_open=True), "iso": POSITIVE}, skip=("seed",)),
        "night exposure: linear light x gain, fall-off, Poisson photons, read noise, sRGB curve", seeded=True),
)}


def resolve_degradation(kind: str, params: dict[str, Any] | None = None, seed: int = 0) -> DegradationCall:
    """The degradation ``kind`` with ``params`` (strings are converted)
    checked now, before any image is read; ValueError names what is wrong."""
    if kind not in DEGRADATIONS:
        raise ValueError(f"unknown degradation {kind!r} (known: {', '.join(DEGRADATIONS)})")
    d = DEGRADATIONS[kind]
    values = {p.name: p.default for p in d.params}
    for key, raw in (params or {}).items():
        param = d.param(key)
        try:
            values[key] = param.parse(raw)
        except ValueError as e:
            raise ValueError(f"{kind}: {e}") from None
    return DegradationCall(d, values, int(seed))


def describe() -> str:
    """The kinds of ``tiepoint degrade`` and their parameters, from the registry."""
    lines = ["kinds and parameters (--param KEY=VALUE):"]
    for d in DEGRADATIONS.values():
        lines.append(f"  {d.name:<10} {d.summary}" + (" (seeded per file)" if d.seeded else ""))
        for prm in d.params:
            rule = f"; {prm.valid}" if prm.valid else ""
            lines.append(f"  {'':<10}   {prm.name}={prm.default:g}  {prm.help}{rule}")
    return "\n".join(lines) + "\n\n"
