"""Policies of Section V: tables, threshold searches, value iteration against brute force."""

import itertools

import numpy as np
import pytest

from metastable import terrain
from metastable.analysis import markov
from metastable.analysis import policies

S = terrain.SLOPES_DEG


def random_map(n, seed, fail1_above=None, fail2_below=None):
    rng = np.random.default_rng(seed)
    T = rng.integers(0, n, size=(n, 81, 2)).astype(np.int32)
    if fail1_above is not None:
        T[:, S > fail1_above, 0] = n
    if fail2_below is not None:
        T[:, S < fail2_below, 1] = n
    return T


def test_fixed_and_simple_policies():
    np.testing.assert_array_equal(policies.fixed_policy(4, 2), np.full((4, 81), 2, np.int8))
    c = policies.simple_policy(3, 0.25)
    assert c.dtype == np.int8 and c.shape == (3, 81)
    np.testing.assert_array_equal(c[0], np.where(S < 0.25, 1, 2))
    assert c[0, terrain.slope_index(0.0)] == 1 and c[0, terrain.slope_index(0.25)] == 2   # eq. 28: gamma < gamma*
    np.testing.assert_array_equal(policies.simple_policy(2, -10.0), 2)
    np.testing.assert_array_equal(policies.simple_policy(2, 10.25), 1)
    with pytest.raises(ValueError):
        policies.fixed_policy(3, 0)
    with pytest.raises(ValueError):
        policies.simple_policy(3, float("nan"))


def test_avoid_policy_cases_of_eq31():
    n = 2
    T = np.zeros((n, 81, 2), dtype=np.int32)
    j_lo, j_hi = terrain.slope_index(-1.0), terrain.slope_index(1.0)
    T[0, j_lo, 0] = n          # below gamma*: zeta_1 fails -> zeta_2
    T[0, j_hi, 1] = n          # above gamma*: zeta_2 fails -> zeta_1
    T[1, j_lo, :] = n          # both fail: the other one (eq. 31 literally)
    c = policies.avoid_policy(T, 0.0)
    assert c[0, j_lo] == 2 and c[0, j_hi] == 1
    assert c[1, j_lo] == 2                       # base 1 fails -> 2 even though 2 fails too
    assert c[1, j_hi] == 2                       # nothing fails: plain threshold
    base = policies.simple_policy(n, 0.0)
    untouched = np.ones((n, 81), bool)
    untouched[0, [j_lo, j_hi]] = False
    untouched[1, j_lo] = False
    np.testing.assert_array_equal(c[untouched], base[untouched])


def test_threshold_search_matches_direct_evaluation():
    n = 40
    T = random_map(n, 1, fail1_above=1.0, fail2_below=-0.5)
    thr = np.array([-10.0, -1.0, 0.0, 0.5, 1.0, 2.0, 10.25])
    means = np.array([-1.0, 0.0, 1.0])
    for kind, make in (("simple", lambda t: policies.simple_policy(n, t)),
                       ("avoid", lambda t: policies.avoid_policy(T, t))):
        res = policies.threshold_search(T, kind, means, 1.0, thr)
        for m, mu in enumerate(means):
            p = terrain.slope_probabilities(mu, 1.0)
            direct = np.array([markov.mfpt_exact(T, make(t), p).mfpt for t in thr])
            np.testing.assert_allclose(res.mfpt[:, m], direct, rtol=1e-10)
            best = np.flatnonzero(direct == direct.max()).max()     # ties -> largest threshold
            assert res.best_threshold_deg[m] == thr[best]
            np.testing.assert_array_equal(res.policy(T, mu), make(thr[best]))


def test_threshold_search_ties_prefer_largest_threshold():
    n = 10
    T = random_map(n, 2, fail1_above=3.0)
    T[:, :, 1] = T[:, :, 0]                      # both controllers identical: every threshold ties
    res = policies.threshold_search(T, "simple", [0.0], 1.0, [-10.0, 0.0, 10.25, 3.0])
    assert res.best_threshold_deg[0] == 10.25


def brute_force_optimum(T, p, alpha, decision_points):
    """max over all policies (enumerating only the decision points) of v_pi = (I - a P_pi)^-1 1."""
    n = T.shape[0]
    best_v, best = None, []
    for bits in itertools.product((1, 2), repeat=len(decision_points)):
        c = np.ones((n, 81), dtype=np.int8)
        for (i, j), b in zip(decision_points, bits):
            c[i, j] = b
        ch = markov.transient_chain(T, c, p)
        v = np.linalg.solve(np.eye(n) - alpha * ch.Q.toarray(), np.ones(n))
        if best_v is None or np.all(v >= best_v - 1e-12) and np.any(v > best_v + 1e-12):
            best_v, best = v, [c]
        elif np.allclose(v, best_v, rtol=0, atol=1e-12):
            best.append(c)
    return best_v, best


@pytest.mark.parametrize("solver", policies.SOLVERS)
def test_value_iteration_equals_brute_force_enumeration(solver):
    """3 states, slope distribution on 3 slopes: 9 decision points, 512 policies enumerated."""
    rng = np.random.default_rng(3)
    n = 3
    T = rng.integers(0, n + 1, size=(n, 81, 2)).astype(np.int32)
    js = [30, 40, 50]
    p = np.zeros(81)
    p[js] = [0.3, 0.5, 0.2]
    T[:, js, :] = [[[0, 3], [1, 2], [3, 2]], [[2, 0], [3, 1], [1, 1]], [[0, 2], [2, 3], [3, 0]]]
    points = [(i, j) for i in range(n) for j in js]
    vstar, optimal = brute_force_optimum(T, p, 0.95, points)
    res = policies.value_iteration(T, p, max_sweeps=1000, value_tol=0.0, solver=solver)   # the paper's 1000 sweeps
    np.testing.assert_allclose(res.values[0], vstar, rtol=1e-12)
    c = res.choice(0)
    assert any(np.array_equal(c[:, js], o[:, js]) for o in optimal)
    # early stopping gives the same policy and values within the tolerance
    res2 = policies.value_iteration(T, p, solver=solver)
    assert res2.stopped_early[0] and res2.sweeps[0] < 1000
    np.testing.assert_allclose(res2.values[0], vstar, atol=1e-9)
    np.testing.assert_array_equal(res2.choice(0), c)


@pytest.mark.parametrize("solver", policies.SOLVERS)
def test_value_iteration_ties_go_to_controller_1(solver):
    n = 4
    T = random_map(n, 4)
    T[:, :40, 1] = T[:, :40, 0]          # identical next states
    T[:, 60:, :] = n                     # both fail
    c = policies.value_iteration(T, means_deg=[0.0], solver=solver).choice(0)
    assert np.all(c[:, :40] == 1) and np.all(c[:, 60:] == 1)


def test_value_iteration_stopping_rule_and_scheduling_independence():
    n = 150
    T = random_map(n, 5, fail1_above=1.5, fail2_below=-1.0)
    means = terrain.MEANS_DEG[20:31]              # 11 means: two slot generations
    full = policies.value_iteration(T, means_deg=means, solver="sweeps")
    assert full.stopped_early.all()
    assert np.all(full.value_bound <= 1e-10)
    assert np.all(full.policy_stable_sweeps >= 50)
    assert np.all(full.sweeps % 10 == 0)
    for k in (0, 5, 10):
        one = policies.value_iteration(T, means_deg=[means[k]], solver="sweeps")
        np.testing.assert_array_equal(one.values[0], full.values[k])       # bitwise
        np.testing.assert_array_equal(one.choice(0), full.choice(k))
        assert one.sweeps[0] == full.sweeps[k]
    noreorder = policies.value_iteration(T, means_deg=means[:3], reorder=False, solver="sweeps")
    forced = policies.value_iteration(T, means_deg=means[:3], reorder=True, solver="sweeps")
    np.testing.assert_array_equal(forced.values, full.values[:3])
    np.testing.assert_array_equal(noreorder.values, full.values[:3])
    for k in range(3):
        np.testing.assert_array_equal(noreorder.choice(k), full.choice(k))
        np.testing.assert_array_equal(forced.choice(k), full.choice(k))
    # value_tol = 0 disables early stopping: exactly max_sweeps sweeps
    capped = policies.value_iteration(T, means_deg=means[:2], max_sweeps=37, value_tol=0.0, solver="sweeps")
    np.testing.assert_array_equal(capped.sweeps, 37)
    assert not capped.stopped_early.any()


def test_value_iteration_matches_reference_sweeps():
    """The numba kernels equal a plain numpy transcription of eq. 36 after a few sweeps."""
    n = 60
    T = random_map(n, 6, fail1_above=2.0, fail2_below=-2.0)
    p = terrain.slope_probabilities(0.5, 1.0)
    v = np.ones(n + 1)
    v[n] = 0.0
    for _ in range(25):
        vals = v[T]                                   # (n, 81, 2)
        greedy = np.where(vals[:, :, 1] > vals[:, :, 0], 2, 1)
        v = np.append(1.0 + 0.95 * (vals.max(axis=2) * p).sum(axis=1), 0.0)
    res = policies.value_iteration(T, p, max_sweeps=25, value_tol=0.0, check_every=5, solver="sweeps")
    np.testing.assert_allclose(res.values[0], v[:n], rtol=1e-14)
    vals = None
    # the recorded policy is the argmax used by the last sweep (greedy for v[24])
    v24 = np.ones(n + 1)
    v24[n] = 0.0
    for _ in range(24):
        vv = v24[T]
        v24 = np.append(1.0 + 0.95 * (vv.max(axis=2) * p).sum(axis=1), 0.0)
    vv = v24[T]
    np.testing.assert_array_equal(res.choice(0), np.where(vv[:, :, 1] > vv[:, :, 0], 2, 1))


def test_optimal_policies_and_suggested():
    n = 120
    T = random_map(n, 7, fail1_above=1.0, fail2_below=-1.0)
    means = terrain.MEANS_DEG[24:41:4]
    opt = policies.optimal_policies(T, means)
    assert opt.mfpt.shape == means.shape
    for k, mu in enumerate(means):
        p = terrain.slope_probabilities(mu, 1.0)
        assert opt.mfpt[k] == pytest.approx(markov.mfpt_exact(T, opt.vi.choice(k), p).mfpt, rel=1e-10)
        # optimal switching beats both fixed controllers on this chain
        for c in (1, 2):
            assert opt.mfpt[k] >= markov.mfpt_exact(T, policies.fixed_policy(n, c), p).mfpt
    choice, peak = policies.suggested_policy(T, opt)
    assert peak == means[int(np.argmax(opt.mfpt))]
    np.testing.assert_array_equal(choice, opt.vi.choice_for_mean(peak))
    zeta_o0 = policies.optimal_policy(T, 0.0)
    np.testing.assert_array_equal(zeta_o0, opt.vi.choice_for_mean(0.0))


def _vi_fields_equal(a, b):
    np.testing.assert_array_equal(a.values, b.values)            # bitwise
    for f in ("sweeps", "stopped_early", "policy_stable_sweeps", "value_bound"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    for k in range(len(a)):
        np.testing.assert_array_equal(a.choice(k), b.choice(k))


@pytest.mark.parametrize("n,seed", [(1, 0), (7, 1), (200, 2)])
def test_value_iteration_bitwise_equals_previous_implementation(n, seed):
    """All means in one pass over the compacted T_d = the previous 8-means-per-pass implementation,
    bit for bit: values, policies, sweeps, stopping flags, bounds; with both-fail, one-fails and
    identical-next-state entries, for every stopping option."""
    rng = np.random.default_rng(seed)
    T = random_map(n, seed, fail1_above=1.5, fail2_below=-1.0)
    T[rng.random((n, 81, 2)) < 0.15] = n
    same = rng.random((n, 81)) < 0.2
    T[same, 1] = T[same, 0]
    means = terrain.MEANS_DEG[::3]
    for kw in ({}, {"check_every": 1}, {"check_every": 7, "patience": 20}, {"max_sweeps": 37, "value_tol": 0.0},
               {"reorder": True}):
        _vi_fields_equal(policies.value_iteration(T, means_deg=means, solver="sweeps", **kw),
                         policies._value_iteration_slots(T, means_deg=means, **kw))
    P = np.stack([terrain.slope_probabilities(mu, 0.5, "cdf") for mu in (-3.0, 0.0, 2.5)])
    _vi_fields_equal(policies.value_iteration(T, P, solver="sweeps"), policies._value_iteration_slots(T, P))


def test_value_iteration_several_passes(monkeypatch):
    """More means than slots: stopped means hand their slot on; the same result as with many slots."""
    T = random_map(90, 8, fail1_above=1.0, fail2_below=-0.5)
    means = terrain.MEANS_DEG[10:30]
    monkeypatch.setattr(policies, "VI_SLOTS", 64)
    one = policies.value_iteration(T, means_deg=means, solver="sweeps")
    monkeypatch.setattr(policies, "VI_SLOTS", 3)
    _vi_fields_equal(policies.value_iteration(T, means_deg=means, solver="sweeps"), one)
