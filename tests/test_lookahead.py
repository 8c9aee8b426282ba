"""Policies under a noisy lookahead (metastable.analysis.lookahead) on small synthetic chains."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from metastable import terrain
from metastable.analysis.lookahead import (noisy_choice, observation_matrix, robust_value_iteration,
                                           suggested_robust_policy)
from metastable.analysis.transitions import value_iteration_map

from synthetic_chains import NS, random_map  # noqa: E402 - tests/ helper


def test_observation_matrix_is_the_nodes_noise_then_snap():
    L = observation_matrix(0.7)
    assert L.shape == (NS, NS) and np.allclose(L.sum(axis=1), 1.0, atol=1e-12)
    assert np.array_equal(observation_matrix(0.0), np.eye(NS))
    rng = np.random.default_rng(3)
    for s in (0, 20, 40, 79):                         # -10 deg (clipped end), -5, 0, 9.75
        told = np.clip(terrain.SLOPES_DEG[s] + 0.7 * rng.standard_normal(400_000),
                       terrain.SLOPE_MIN_DEG, terrain.SLOPE_MAX_DEG)
        freq = np.bincount(terrain.slope_index(told), minlength=NS) / told.size
        assert np.max(np.abs(freq - L[s])) < 4e-3, s
    with pytest.raises(ValueError, match="lookahead noise"):
        observation_matrix(-1.0)
    with pytest.raises(ValueError, match="lookahead noise"):
        observation_matrix(float("nan"))


def test_noisy_choice_averages_the_table_over_what_the_policy_is_told():
    choice = np.ones((2, NS), np.int8)
    choice[:, 41:] = 2                                 # controller 2 when told a slope > 0
    assert np.array_equal(noisy_choice(choice, 0.0), (choice == 2).astype(float))
    p2 = noisy_choice(choice, 1.0)
    L = observation_matrix(1.0)
    assert p2[0, 40] == pytest.approx(L[40, 41:].sum(), abs=1e-15)
    assert 0.3 < p2[0, 40] < 0.5 and p2[0, 0] < 1e-6 and p2[0, -1] > 1 - 1e-6


def test_without_noise_the_robust_policy_is_the_optimal_policy():
    for seed in range(3):
        tmap = random_map(6, 3, seed)
        probs = terrain.slope_probabilities(0.5, 1.5)
        c0, v0 = value_iteration_map(tmap, probs, alpha=0.95, sweeps=300)
        c1, v1 = robust_value_iteration(tmap, probs, 0.0, alpha=0.95, sweeps=300)
        assert np.array_equal(c0, c1)
        assert np.array_equal(v0, v1)


def _transition_matrix(tmap, probs, L, choice):
    """P[i, j] (j = n: failure) of a policy over observed slopes, summed entry by entry."""
    n = tmap.n_states
    P = np.zeros((n, n + 1))
    for i in range(n):
        for s in range(NS):
            for o in range(NS):
                pso = probs[s] * L[s, o]
                if pso == 0:
                    continue
                c = int(choice[i, o]) - 1
                for m in range(tmap.k):
                    P[i, tmap.succ[i, s, c, m]] += pso * tmap.weight[i, s, c, m]
    return P


def _policy_values(tmap, probs, L, choice, alpha):
    """Exact discounted values of a policy over observed slopes: v = 1 + alpha P v, v_fail = 0."""
    n = tmap.n_states
    P = _transition_matrix(tmap, probs, L, choice)
    return np.linalg.solve(np.eye(n) - alpha * P[:, :n], np.ones(n))


def test_robust_value_iteration_finds_the_best_policy_by_enumeration():
    """Two true slopes, three observed ones, three states: all 2^9 policies over what can be seen."""
    tmap = random_map(3, 2, seed=11, fail=0.15)
    probs = np.zeros(NS)
    probs[[40, 42]] = [0.6, 0.4]
    L = np.eye(NS)
    L[40, [40, 41, 42]] = [0.7, 0.2, 0.1]
    L[42, [40, 41, 42]] = [0.15, 0.25, 0.6]
    alpha = 0.9
    choice, values = robust_value_iteration(tmap, probs, observation=L, alpha=alpha, sweeps=2000, tol=1e-15)
    seen = [40, 41, 42]
    best = np.full(3, -np.inf)
    for bits in itertools.product((1, 2), repeat=3 * len(seen)):
        pol = np.ones((3, NS), np.int8)
        pol[:, seen] = np.array(bits, np.int8).reshape(3, len(seen))
        best = np.maximum(best, _policy_values(tmap, probs, L, pol, alpha))
    assert np.allclose(values, best, rtol=1e-10, atol=0)
    assert np.allclose(_policy_values(tmap, probs, L, choice, alpha), best, rtol=1e-10, atol=0)
    # a policy that ignores the noise (optimal for what it is told, taken as the truth) is not better
    naive, _ = value_iteration_map(tmap, probs @ L / (probs @ L).sum(), alpha=alpha, sweeps=2000)
    assert np.all(_policy_values(tmap, probs, L, naive, alpha) <= best * (1 + 1e-12))


def test_a_chain_read_through_noise_is_the_chain_of_the_noisy_choice():
    """Q and Pr(fall) of the stochastic choice equal the chain summed over (true, told) slopes."""
    tmap = random_map(4, 2, seed=5, fail=0.1)
    probs = terrain.slope_probabilities(0.0, 1.0)
    choice = np.where(np.arange(NS)[None, :] % 2 == 0, 1, 2).repeat(4, axis=0).astype(np.int8)
    L = observation_matrix(0.5)
    chain = tmap.chain(noisy_choice(choice, 0.5), probs)
    P = _transition_matrix(tmap, probs, L, choice)
    assert np.allclose(chain.Q.toarray(), P[:, :4], rtol=1e-12, atol=1e-15)
    assert np.allclose(chain.p_fail, P[:, 4], rtol=1e-12, atol=1e-15)
    assert not np.allclose(chain.p_fail, tmap.chain(choice, probs).p_fail)   # the noise matters here


def test_suggested_robust_policy_returns_the_peak_mean():
    tmap = random_map(5, 2, seed=2, fail=0.05)
    choice, peak, curve = suggested_robust_policy(tmap, 1.0, 0.5, means_deg=[-1.0, 0.0, 1.0], sweeps=100)
    assert choice.shape == (5, NS) and peak in curve and curve[peak] == max(curve.values())
