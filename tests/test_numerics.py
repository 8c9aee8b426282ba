"""metastable._numerics: the C library's exp, elementwise, on short and long arrays alike."""

import math

import numpy as np

from metastable import _numerics, terrain


def test_exp_is_the_c_library_exp_elementwise_on_both_paths():
    rng = np.random.default_rng(0)
    for shape in ((81,), (7, 13), (5000,), (300, 40)):        # both sides of the short-array switch
        x = rng.normal(scale=8.0, size=shape)
        got = _numerics.exp(x)
        assert got.shape == x.shape and got.dtype == np.float64
        want = np.array([math.exp(v) for v in x.ravel()]).reshape(shape)
        assert np.array_equal(got, want)
    assert _numerics.exp(np.array([-np.inf, 0.0, 800.0])).tolist() == [0.0, 1.0, math.inf]


def test_slope_law_uses_it():
    z = (terrain.SLOPES_DEG - 0.3) / 1.7
    w = np.array([math.exp(-0.5 * v * v) for v in z])
    assert np.array_equal(terrain.slope_probabilities(0.3, 1.7), w / w.sum())
