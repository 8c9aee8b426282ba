"""The two solvers of eq. 36 (policy iteration, the default, and value iteration proper) reach the
same optimum: the same policies except at near ties, values within the tolerance."""

import json

import numpy as np
import pytest

from metastable import terrain
from metastable.analysis import policies

import markov_reference as ref

S = terrain.SLOPES_DEG


def random_map(n, seed):
    rng = np.random.default_rng(seed)
    T = rng.integers(0, n, size=(n, 81, 2)).astype(np.int32)
    T[:, S > 1.5, 0] = n
    T[:, S < -1.0, 1] = n
    T[rng.random((n, 81, 2)) < 0.15] = n
    same = rng.random((n, 81)) < 0.2
    T[same, 1] = T[same, 0]
    return T


def assert_same_optimum(T, a, b, tie=1e-9, value_atol=1e-9):
    """a, b: results for the same means. Values within value_atol; policies equal wherever the
    two controllers' next values (by ``a``'s values) differ by more than ``tie``."""
    n = T.shape[0]
    np.testing.assert_allclose(a.values, b.values, rtol=0, atol=value_atol)
    for k in range(len(a)):
        ca, cb = a.choice(k), b.choice(k)
        differ = ca != cb
        if differ.any():
            v = np.append(a.values[k], 0.0)
            ii, jj = np.nonzero(differ)
            gaps = np.abs(v[T[ii, jj, 1]] - v[T[ii, jj, 0]])
            assert gaps.max() <= tie, f"mean {k}: policies differ where the controllers' values differ by {gaps.max()}"
    assert n == a.n_states == b.n_states


@pytest.mark.parametrize("n,seed", [(1, 0), (7, 1), (200, 2), (600, 3)])
def test_policy_iteration_reaches_value_iterations_optimum(n, seed):
    T = random_map(n, seed)
    means = terrain.MEANS_DEG[::4]
    pi = policies.value_iteration(T, means_deg=means)
    vi = policies.value_iteration(T, means_deg=means, solver="sweeps")
    assert_same_optimum(T, vi, pi)
    assert pi.stopped_early.all() and np.all(pi.value_bound <= 1e-10)
    assert np.all(pi.sweeps < vi.sweeps.max())


def test_policy_iteration_does_not_depend_on_the_other_means():
    """Each mean starts from the previous mean's solution; alone or in company, the same optimum."""
    T = random_map(300, 4)
    means = terrain.MEANS_DEG[20:45:3]
    full = policies.value_iteration(T, means_deg=means)
    for k in (0, 4, len(means) - 1):
        one = policies.value_iteration(T, means_deg=[means[k]])
        np.testing.assert_allclose(one.values[0], full.values[k], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(one.choice(0), full.choice(k))
    rev = policies.value_iteration(T, means_deg=means[::-1])
    np.testing.assert_allclose(rev.values[::-1], full.values, rtol=0, atol=1e-9)


def test_policy_iteration_limits_and_explicit_distributions():
    T = random_map(120, 5)
    P = np.stack([terrain.slope_probabilities(mu, 0.5, "cdf") for mu in (-3.0, 0.0, 2.5)])
    assert_same_optimum(T, policies.value_iteration(T, P, solver="sweeps"), policies.value_iteration(T, P))
    capped = policies.value_iteration(T, means_deg=[0.0], max_sweeps=5)
    assert capped.sweeps[0] <= 5 and not capped.stopped_early[0]
    exact = policies.value_iteration(T, means_deg=[0.0], value_tol=0.0, max_sweeps=300)
    assert 298 <= exact.sweeps[0] <= 300 and not exact.stopped_early[0]
    vi = policies.value_iteration(T, means_deg=[0.0], value_tol=0.0, max_sweeps=1000, solver="sweeps")
    np.testing.assert_allclose(exact.values, vi.values, rtol=0, atol=1e-12)
    T_all_fail = np.full((3, 81, 2), 3, dtype=np.int32)
    res = policies.value_iteration(T_all_fail, means_deg=[0.0])
    np.testing.assert_array_equal(res.values, 1.0)
    np.testing.assert_array_equal(res.choice(0), 1)
    with pytest.raises(ValueError):
        policies.value_iteration(T, means_deg=[0.0], solver="newton")


def test_default_mesh_policies_identical_to_value_iteration():
    """On the committed mesh, the 65 policies of M are those recorded from value iteration before
    policy iteration existed (tests/data/markov_reference.json), and the values agree to 1e-9."""
    mesh = ref.load_mesh()
    want = json.loads(ref.REFERENCE.read_text())["paper"]["vi_default"]
    pi = policies.value_iteration(mesh.T_d, means_deg=terrain.MEANS_DEG)
    assert [ref.digest(pi.choice(k)) for k in range(len(pi))] == want["choice"]
    vi = policies.value_iteration(mesh.T_d, means_deg=terrain.MEANS_DEG[::8], solver="sweeps")
    np.testing.assert_allclose(pi.values[::8], vi.values, rtol=0, atol=1e-9)
    opt = policies.optimal_policies(mesh.T_d)
    assert [x.hex() for x in opt.mfpt] == json.loads(ref.REFERENCE.read_text())["paper"]["optimal_mfpt"]
