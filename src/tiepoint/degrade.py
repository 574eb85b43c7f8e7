"""Degradations that make test inputs, as the first paper does
(algorithms.md, section 6): contrast reduction, low-light synthesis with
Poisson-Gaussian noise, and lamp or lens fall-off (vignetting).

Pure array functions: same shape and dtype out; alpha passes through.
Random choices come from ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

import numpy as np

from .methods.colour import check_image, from_float, luminance, merge_alpha, split_alpha, to_float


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
        h, w = x.shape[:2]
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        cx, cy = centre[0] * (w - 1), centre[1] * (h - 1)
        r = np.hypot((xx - cx) / max(cx, 1.0), (yy - cy) / max(cy, 1.0)) / np.sqrt(2.0)
        gain = 1.0 - np.float32(strength) * np.power(r, np.float32(power))
        return x * (gain[..., None] if x.ndim == 3 else gain)

    return _apply(image, f)


DEGRADATIONS = {"contrast": reduce_contrast, "lowlight": low_light, "vignette": vignette}
