"""Sliding-mode controller: the inverse-free law equals eq. (7), the implicit law solves its equation."""

import math

import numpy as np
import pytest

from metastable.dynamics import model
from metastable.config import ModelConfig
from metastable.dynamics.control import GAINS, REFERENCES_RAD, S_OUTPUT, control_torques, sliding_law, validate_controller

NOSAT = ModelConfig(saturation="none", sliding_law="explicit")


def _textbook(x, controller, phase_one):
    """u = (S D^-1 B)^-1 (v + S D^-1 (C dq + G)) with v of eq. (11), computed with numpy."""
    q, dq = x[:5], x[5:]
    D = model.mass_matrix(q)
    H = model.bias_forces(q, dq)
    ref = REFERENCES_RAD[controller - 1]
    qref = np.array([ref[0] if phase_one else ref[1], ref[2], ref[3] if phase_one else ref[4], ref[5]])
    e = S_OUTPUT @ q - qref
    sig = S_OUTPUT @ dq + e / GAINS[:, 0]
    v = -GAINS[:, 1] * np.abs(sig) ** (2 * GAINS[:, 2] - 1) * np.sign(sig)
    Dinv = np.linalg.inv(D)
    return np.linalg.solve(S_OUTPUT @ Dinv @ model.B_INPUT, v + S_OUTPUT @ Dinv @ H), v


@pytest.mark.parametrize("controller", [1, 2])
@pytest.mark.parametrize("phase_one", [True, False])
def test_control_law_equals_eq7_and_gives_ddqc_equal_v(controller, phase_one):
    rng = np.random.default_rng(controller + 2 * phase_one)
    for _ in range(10):
        q = np.array([rng.uniform(2.6, 3.4), rng.uniform(2.8, 4.2), rng.uniform(-0.3, 0.1), rng.uniform(-1, 0), rng.uniform(-0.3, 0.3)])
        x = np.concatenate([q, rng.normal(0, 1.5, 5)])
        u = control_torques(x, controller, NOSAT, phase_one=phase_one)
        u_ref, v = _textbook(x, controller, phase_one)
        np.testing.assert_allclose(u, u_ref, rtol=1e-9, atol=1e-8)
        ddq = model.forward_dynamics(q, x[5:], u)
        np.testing.assert_allclose(S_OUTPUT @ ddq, v, rtol=1e-9, atol=1e-8)


def test_torques_saturate_at_limit():
    x = np.array([2.8, 3.6, 0.0, -0.4, 0.0, -5.0, 8.0, 3.0, -6.0, 2.0])
    u = control_torques(x, 1)
    assert np.max(np.abs(u)) == pytest.approx(50.0)
    assert np.max(np.abs(control_torques(x, 1, ModelConfig(saturation="none")))) > 50.0


@pytest.mark.parametrize("e,de,tau,k", [(0.01, 0.3, 0.1, 50.0), (1e-7, -1e-5, 0.05, 75.0), (0.5, -3.0, 0.2, 10.0),
                                        (-0.2, 1.0, 0.1, 100.0), (0.0, 0.0, 0.1, 50.0)])
def test_implicit_sliding_law_solves_its_equation_and_tends_to_explicit(e, de, tau, k):
    h = 1e-3
    v = sliding_law(e, de, tau, k, 0.4, h)
    a = de + e / tau + h * de / tau
    s = a + h * (1 + h / (2 * tau)) * v
    assert v == pytest.approx(-k * math.copysign(abs(s) ** 0.4, s) if s != 0 else 0.0, abs=1e-12)
    v_explicit = sliding_law(e, de, tau, k, 0.4, 0.0)
    v_small_h = sliding_law(e, de, tau, k, 0.4, 1e-9)
    assert v_small_h == pytest.approx(v_explicit, rel=1e-2, abs=1e-3)


def test_validate_controller():
    assert validate_controller("2") == 2 and validate_controller(1) == 1
    for bad in (0, 3, "zeta", 1.5, None):
        with pytest.raises(ValueError, match="unknown controller"):
            validate_controller(bad)
