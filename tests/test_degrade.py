import zlib

import numpy as np
import pytest

from tiepoint.degrade import low_light, reduce_contrast, vignette
from tiepoint.metrics import sd


def test_contrast_reduction(natural):
    assert np.array_equal(reduce_contrast(natural, 1.0), natural)
    half = reduce_contrast(natural, 0.5)
    assert sd(half) == pytest.approx(sd(natural) / 2, rel=0.02)
    with pytest.raises(ValueError):
        reduce_contrast(natural, 0)


def test_low_light_formula_without_noise():
    x = np.linspace(0, 1, 256, dtype=np.float32).reshape(16, 16)
    out = low_light(x, a=0.9, beta=0.5, gamma=2.0, peak=0, sigma=0)
    np.testing.assert_allclose(out, 0.5 * (0.9 * x) ** 2, atol=1e-6)


def test_low_light_is_seeded(natural):
    a = low_light(natural, seed=3)
    assert np.array_equal(a, low_light(natural, seed=3))
    assert not np.array_equal(a, low_light(natural, seed=4))
    assert a.mean() < natural.mean() / 2
    assert a.dtype == natural.dtype and a.shape == natural.shape


def test_poisson_noise_variance_follows_peak():
    x = np.full((200, 200), 0.5, np.float32)
    out = low_light(x, a=1, beta=1, gamma=1, peak=100, sigma=0, seed=0)
    # Poisson(50) / 100: variance 50 / 100^2 = 0.005
    assert out.var() == pytest.approx(0.005, rel=0.05)


def test_vignette():
    x = np.ones((41, 61), np.float32)
    v = vignette(x, strength=0.5)
    assert v[20, 30] == pytest.approx(1.0, abs=1e-6)
    assert v[0, 0] == pytest.approx(0.5, abs=0.01)


def test_registry_checks_values_up_front_as_the_functions_do(natural):
    from tiepoint.degrade import DEGRADATIONS, resolve_degradation

    assert set(DEGRADATIONS) == {"contrast", "lowlight", "vignette", "night"}
    for kind, bad in [("contrast", {"alpha": "0"}), ("contrast", {"alpha": "1.5"}), ("lowlight", {"gamma": "-1"}),
                      ("lowlight", {"beta": "0"}), ("vignette", {"strength": "1"})]:
        with pytest.raises(ValueError, match=f"^{kind}: parameter '{next(iter(bad))}' must be"):
            resolve_degradation(kind, bad)
        with pytest.raises(ValueError):  # the function's own check agrees
            DEGRADATIONS[kind].func(natural, **{k: float(v) for k, v in bad.items()})
    with pytest.raises(ValueError, match="lowlight has no parameter 'seed'"):
        resolve_degradation("lowlight", {"seed": "3"})  # the seed is the run's, per file
    with pytest.raises(ValueError, match="unknown degradation 'blur'"):
        resolve_degradation("blur")
    assert resolve_degradation("contrast", {"alpha": "0.25"}).values == {"alpha": 0.25}


def test_calls_are_seeded_per_file_name(natural):
    from tiepoint.degrade import resolve_degradation

    call = resolve_degradation("lowlight", {"gamma": "3"}, seed=5)
    a = call(natural, "a.jpg")
    assert np.array_equal(a, low_light(natural, gamma=3.0, seed=5 + zlib.crc32(b"a.jpg")))  # the seed documented
    assert np.array_equal(a, call(natural, "a.jpg")) and not np.array_equal(a, call(natural, "b.jpg"))
    flat = resolve_degradation("contrast", {"alpha": "0.5"}, seed=5)
    assert np.array_equal(flat(natural, "a.jpg"), reduce_contrast(natural, 0.5))  # no seed where none is taken
