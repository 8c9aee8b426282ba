"""Full-model step map: failure reasons, integrator accuracy, batch equality, trajectories."""

import math

import numpy as np
import pytest

from metastable.dynamics import model
from metastable.config import DEFAULT_CONFIG, ModelConfig
from metastable.dynamics.step import FAILURE_REASONS, step, step_batch

# The crafted states below were found on the literal published set (parameter_set "rabbit").
RABBIT = ModelConfig(parameter_set="rabbit")
OFF = RABBIT.replace(friction_check="off")
# Friction and posture unenforced: only contact-type failures remain.
OFF_ALL = OFF.replace(knee_hyperextension_deg=180.0, hip_range_deg=(0.0, 360.0), torso_limit_deg=90.0)
DEG = math.radians

# A pre-impact state of controller 1's gait on -2 deg (rounded) and crafted variations of it.
G1 = np.array([2.8265, 3.6657, -0.0071, -0.3684, -0.0705, -2.291, -0.7284, 0.0705, 0.0376, 0.38])


def _with(x, **changes):
    y = x.copy()
    for k, v in changes.items():
        y[int(k[1:])] += v
    return y


CRAFTED = [
    # (reason, state, slope_deg, controller, config)
    ("stance_slip", _with(G1, i6=-2.0), -2.0, 1, RABBIT),        # swing femur thrown backwards
    ("stance_liftoff", _with(G1, i5=-2.0), -2.0, 1, RABBIT),     # stance hip spun fast
    ("impact_friction", _with(G1, i5=2.0), -2.0, 1, RABBIT),     # swing foot not pressing into the ground
    ("no_liftoff", np.array([2.449, 4.2992, -0.0833, -0.479, 0.0396, -2.0542, -0.7939, -0.072, -2.5216, 1.4235]),
     0.0, 1, RABBIT),                                            # found by search: old stance foot pushed down
    ("swing_foot_behind", np.concatenate([model.RELABEL @ G1[:5], G1[5:]]), 0.0, 1, RABBIT),
    ("body_contact", np.array([2.826, 3.666, -0.007, -0.368, -0.07, -6.747, 0.174, -0.248, -3.52, -6.815]),
     -2.0, 1, OFF_ALL),                                                  # robot thrown down (friction, posture unenforced)
    ("scuffing", _with(G1, i7=2.0), -2.0, 1, OFF),                       # lifting foot driven back into the ground
    ("timeout", G1, -2.0, 1, RABBIT.replace(max_step_time=0.2)),
    # posture and joint ranges (issue V), during the swing ...
    ("knee_hyperextension", _with(G1, i5=-6.0), -2.0, 1, OFF),          # stance knee driven past straight
    ("hip_range", _with(G1, i5=-3.0), -2.0, 1, OFF.replace(hip_range_deg=(160.0, 305.0))),
    ("torso_fall", _with(G1, i9=-5.0), -2.0, 1, OFF),                   # torso thrown forward
    ("hip_low", G1, -2.0, 1, RABBIT.replace(hip_min_height_m=0.76)),       # gait's hip is ~0.75 m high
]

# ... and at the impact: the incoming pre-impact state itself is a fallen robot.
CRAFTED_AT_IMPACT = [
    ("knee_hyperextension", _with(G1, i2=math.radians(10) - G1[2])),    # stance knee 10 deg hyperextended
    ("hip_range", _with(G1, i1=math.radians(315) - G1[1])),            # swing femur folded up to the torso
    ("torso_fall", _with(G1, i4=math.radians(-70) - G1[4])),           # torso 70 deg forward
]


@pytest.mark.parametrize("reason,state,slope_deg,controller,cfg", CRAFTED, ids=[c[0] for c in CRAFTED])
def test_every_failure_reason_from_a_crafted_state(reason, state, slope_deg, controller, cfg):
    r = step(state, DEG(slope_deg), controller, cfg)
    assert r.failed and r.reason == reason and r.next_state is None


@pytest.mark.parametrize("reason,state", CRAFTED_AT_IMPACT, ids=[c[0] for c in CRAFTED_AT_IMPACT])
def test_posture_is_checked_at_the_impact(reason, state):
    r = step(state, DEG(-2.0), 1, RABBIT)
    assert r.failed and r.reason == reason and r.duration_s == 0.0 and r.post_impact_state is None


@pytest.mark.parametrize("reason,state,slope_deg,controller,cfg",
                         [c for c in CRAFTED if c[0] in ("knee_hyperextension", "hip_range", "torso_fall")],
                         ids=["knee_hyperextension", "hip_range", "torso_fall"])
def test_posture_is_checked_densely_during_the_swing(reason, state, slope_deg, controller, cfg):
    r = step(state, DEG(slope_deg), controller, cfg)
    assert r.failed and r.reason == reason and 0.0 < r.duration_s < 0.3
    # the same state with the condition disabled walks on past that instant
    off = cfg.replace(**{"knee_hyperextension": {"knee_hyperextension_deg": 180.0},
                         "hip_range": {"hip_range_deg": (0.0, 360.0)},
                         "torso_fall": {"torso_limit_deg": 90.0}}[reason])
    r_off = step(state, DEG(slope_deg), controller, off)
    assert r_off.reason != reason and r_off.duration_s > r.duration_s


def test_posture_limits_leave_normal_gaits_bit_identical():
    """The gaits never come near the bounds: disabling the posture checks changes nothing."""
    off = RABBIT.replace(knee_hyperextension_deg=180.0, hip_range_deg=(0.0, 360.0), torso_limit_deg=90.0)
    rng = np.random.default_rng(7)
    X = np.tile(G1, (40, 1))
    X[:, 5:] += rng.normal(0, 0.02, (40, 5))
    slopes = np.deg2rad(rng.uniform(-3, 3, 40))
    a = step_batch(X, slopes, 1 + (np.arange(40) % 2), RABBIT)
    b = step_batch(X, slopes, 1 + (np.arange(40) % 2), off)
    for u, v in zip(a, b):
        assert np.array_equal(u, v, equal_nan=True)


def test_non_finite_state_fails_in_batch_and_is_rejected_by_step():
    X = np.vstack([G1, G1])
    X[1, 7] = np.nan
    nxt, codes, _, _ = step_batch(X, [DEG(-2)] * 2, [1, 1])
    assert FAILURE_REASONS[codes[0]] == "ok" and FAILURE_REASONS[codes[1]] == "non_finite"
    assert np.all(np.isnan(nxt[1]))
    with pytest.raises(ValueError, match="non-finite values at positions \\[7\\]"):
        step(X[1], 0.0, 1)


def test_all_reasons_are_covered():
    assert {c[0] for c in CRAFTED} | {"ok", "non_finite"} == set(FAILURE_REASONS)


@pytest.mark.parametrize("controller,slope_deg", [(1, -2.0), (2, 2.0), (1, -4.0), (2, 4.0)])
def test_halving_the_integrator_step_changes_next_state_below_1e_6(controller, slope_deg, request):
    from metastable.dynamics.gait import find_gait

    g = find_gait(controller, DEG(slope_deg), perturbation_trials=0)
    rng = np.random.default_rng(controller)
    for k in range(3):
        x0 = g.state + (k > 0) * np.concatenate([np.zeros(5), rng.normal(0, 0.05, 5)])
        slope = DEG(slope_deg + 0.5 * k)
        r1, r2, r16 = (step(x0, slope, controller, ModelConfig(substeps=n)) for n in (1, 2, 16))
        assert not (r1.failed or r2.failed or r16.failed)
        assert np.max(np.abs(r1.next_state - r2.next_state)) < 1e-6
        # impact time located to better than 1e-9 s (reference: 16x finer integrator)
        assert abs(r1.duration_s - r16.duration_s) < 1e-9
        assert abs(r2.duration_s - r16.duration_s) < 1e-10


def test_pre_impact_state_is_on_the_ground_in_front(gait1):
    r = step(gait1.state, DEG(-1.0), 1)
    f = model.points(r.next_state[:5])["foot2"]
    assert f[0] > 0
    assert abs(-math.sin(DEG(-1)) * f[0] + math.cos(DEG(-1)) * f[1]) < 1e-12
    assert r.step_length_m == pytest.approx(np.hypot(*f), abs=1e-12)


def test_batch_equals_single_steps(gait1, gait2):
    rng = np.random.default_rng(5)
    X = np.vstack([gait1.state + np.r_[np.zeros(5), rng.normal(0, 0.1, 5)] for _ in range(6)]
                  + [gait2.state + np.r_[np.zeros(5), rng.normal(0, 0.1, 5)] for _ in range(6)])
    S = np.deg2rad(rng.uniform(-3, 3, 12))
    C = np.array([1] * 6 + [2] * 6)
    nxt, codes, dur, lengths = step_batch(X, S, C)
    for k in range(12):
        r = step(X[k], S[k], C[k])
        assert FAILURE_REASONS[codes[k]] == (r.reason or "ok")
        assert dur[k] == r.duration_s
        if not r.failed:
            np.testing.assert_array_equal(nxt[k], r.next_state)
            assert lengths[k] == r.step_length_m


def test_trajectory_obeys_equations_of_motion(gait2):
    r = step(gait2.state, DEG(2.0), 2, trajectory=True)
    tr = r.trajectory
    assert tr["t"][0] == 0.0 and np.all(np.diff(tr["t"]) > 0) and np.max(np.diff(tr["t"])) <= 1e-3 + 1e-12
    assert tr["t"][-1] == pytest.approx(r.duration_s, abs=1e-15)
    np.testing.assert_allclose(np.r_[tr["q"][-1], tr["dq"][-1]], r.next_state, atol=0)
    np.testing.assert_allclose(np.r_[tr["q"][0], tr["dq"][0]], r.post_impact_state, atol=0)
    np.testing.assert_allclose(r.post_impact_state, model.impact_and_relabel(gait2.state), atol=1e-12)
    assert np.all(np.abs(tr["u"]) <= 50.0)
    for k in range(0, len(tr["t"]), 37):
        q, dq, ddq, u = tr["q"][k], tr["dq"][k], tr["ddq"][k], tr["u"][k]
        lhs = model.mass_matrix(q) @ ddq + model.bias_forces(q, dq)
        np.testing.assert_allclose(lhs, model.B_INPUT @ u, atol=1e-8)
        np.testing.assert_allclose(tr["grf"][k], model.stance_foot_force(np.r_[q, dq], u), atol=1e-8)


def test_step_rejects_bad_arguments():
    with pytest.raises(ValueError, match="10 values"):
        step(G1[:9], 0.0, 1)
    with pytest.raises(ValueError, match="unknown controller"):
        step(G1, 0.0, 3)
    with pytest.raises(ValueError, match="outside the slope set"):
        step(G1, DEG(10.5), 1)
    with pytest.raises(ValueError, match="controllers must be 1 or 2"):
        step_batch(np.vstack([G1]), [0.0], [0])
    with pytest.raises(ValueError, match="shape"):
        step_batch(G1, [0.0], [1])
