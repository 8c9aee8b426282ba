"""Period-one gaits and full-model walks."""

import math

import numpy as np
import pytest

from metastable.config import ModelConfig
from metastable.dynamics.gait import GaitNotFound, find_gait
from metastable.analysis.montecarlo import walk_monte_carlo
from metastable.dynamics.step import step_batch


def _walk_constant(state, slope_deg, controller, steps):
    x = state[None, :].copy()
    for _ in range(steps):
        x, codes, _, _ = step_batch(x, [math.radians(slope_deg)], [controller])
        if codes[0] != 0:
            return False
    return True


def test_controller1_downhill_gait_is_stable_and_walks(gait1):
    assert gait1.valid and gait1.stable and gait1.residual < 1e-10
    assert gait1.spectral_radius < 1 and gait1.perturbation_decay < 0.5
    assert 0.4 < gait1.step_length_m < 0.6 and 0.45 < gait1.step_time_s < 0.65
    assert _walk_constant(gait1.state, -2.0, 1, 100)


def test_controller2_uphill_gait_is_stable_and_walks(gait2):
    assert gait2.valid and gait2.stable and gait2.residual < 1e-10
    assert gait2.speed_mps == pytest.approx(gait2.step_length_m / gait2.step_time_s)
    assert _walk_constant(gait2.state, 2.0, 2, 100)


def test_flat_ground_facts_of_the_published_set():
    """Measured facts of the literal published RABBIT set (docs/model_identification.md): on flat
    ground the controller-1 gait exists but its stance foot slips (friction ratio > mu = 0.6 for
    ~4 ms in early swing) and controller 2 has no gait. The paper says both walk."""
    rabbit = ModelConfig(parameter_set="rabbit")
    g = find_gait(1, 0.0, rabbit, perturbation_trials=0)
    assert not g.valid and g.failure_reason == "stance_slip" and 0.6 < g.max_friction_ratio < 0.9
    with pytest.raises(GaitNotFound):
        find_gait(2, 0.0, rabbit, perturbation_trials=0)


@pytest.mark.slow
@pytest.mark.parametrize("controller", [1, 2])
def test_default_model_walks_stably_on_flat_ground(controller):
    """The identified default (tibia COM read from the foot) reproduces the paper's Section III fact:
    both controllers have valid, stable period-one gaits on flat ground."""
    from metastable.dynamics.gait import find_gait_continued

    g = find_gait_continued(controller, 0.0, perturbation_trials=4, perturbation_steps=60)
    assert g.valid and g.stable and g.max_friction_ratio < 0.45
    assert _walk_constant(g.state, 0.0, controller, 100)


def test_monte_carlo_is_seeded_and_reproducible(gait1):
    a = walk_monte_carlo(1, -2.0, 2.0, runs=6, seed=7, max_steps=40, start_state=gait1.state)
    b = walk_monte_carlo(1, -2.0, 2.0, runs=6, seed=7, max_steps=40, start_state=gait1.state)
    np.testing.assert_array_equal(a.steps, b.steps)
    assert np.all((a.steps >= 1) & (a.steps <= 40))
    assert a.censored.sum() == (a.steps == 40).sum() - sum(1 for s, c in zip(a.steps, a.censored) if s == 40 and not c)
    assert sum(a.reasons.values()) + a.censored.sum() == 6
    # a run's outcome does not depend on the other runs: the first 3 of 6 equal a 3-run walk
    c = walk_monte_carlo(1, -2.0, 2.0, runs=3, seed=7, max_steps=40, start_state=gait1.state)
    np.testing.assert_array_equal(c.steps, a.steps[:3])


def test_random_controller_uses_both(gait1):
    st = walk_monte_carlo("random", -1.0, 2.0, runs=8, seed=1, max_steps=30, start_state=gait1.state)
    assert int(st.controller_usage["1"]) > 0 and int(st.controller_usage["2"]) > 0
