"""Two-step lookahead (metastable.analysis.two_step) on small synthetic chains."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.sparse as sp

from metastable import terrain
from metastable.analysis.two_step import (augmented_chain, one_step_as_two_step, two_step_passage_time_from,
                                          two_step_value_iteration)
from metastable.analysis.transitions import passage_time_from, value_iteration_map

from synthetic_chains import NS, random_map  # noqa: E402 - tests/ helper


def test_a_one_step_policy_has_the_same_passage_time_on_the_augmented_chain():
    tmap = random_map(5, 3, seed=1)
    probs = terrain.slope_probabilities(0.0, 1.5)
    choice, _ = value_iteration_map(tmap, probs, sweeps=200)
    for start in range(5):
        one = passage_time_from(tmap, choice, probs, start)
        two = two_step_passage_time_from(tmap, one_step_as_two_step(choice), probs, start)
        assert two == pytest.approx(one, rel=1e-9)


def test_seeing_further_is_never_worse():
    tmap = random_map(6, 2, seed=4, fail=0.08)
    probs = terrain.slope_probabilities(0.5, 1.0)
    _, v1 = value_iteration_map(tmap, probs, alpha=0.95, sweeps=2000, tol=1e-13)
    c2, w2 = two_step_value_iteration(tmap, probs, alpha=0.95, sweeps=2000, tol=1e-13)
    assert np.all(w2 @ probs >= v1 - 1e-9)
    assert c2.shape == (6, NS, NS) and set(np.unique(c2)) <= {1, 2}


def test_two_step_value_iteration_finds_the_best_policy_by_enumeration():
    """Two possible slopes, two states: all 2^8 policies over (state, slope, next slope)."""
    tmap = random_map(2, 2, seed=9, fail=0.2)
    probs = np.zeros(NS)
    seen = [38, 43]
    probs[seen] = [0.55, 0.45]
    alpha = 0.9
    choice, values = two_step_value_iteration(tmap, probs, alpha=alpha, sweeps=3000, tol=1e-15)
    rows = [i * NS + s for i in range(2) for s in seen]

    def exact(pol):
        Q = augmented_chain(tmap, pol, probs).Q
        W = sp.linalg.spsolve((sp.identity(Q.shape[0]) - alpha * Q).tocsc(), np.ones(Q.shape[0]))
        return W[rows]

    best = np.full(len(rows), -np.inf)
    for bits in itertools.product((1, 2), repeat=8):
        pol = np.ones((2, NS, NS), np.int8)
        b = iter(bits)
        for i in range(2):
            for s in seen:
                for s2 in seen:
                    pol[i, s, s2] = next(b)
        best = np.maximum(best, exact(pol))
    assert np.allclose(values.reshape(-1)[rows], best, rtol=1e-10, atol=0)
    assert np.allclose(exact(choice), best, rtol=1e-10, atol=0)


def test_bad_two_step_tables_are_refused():
    tmap = random_map(2, 1, seed=0)
    probs = terrain.slope_probabilities(0.0, 1.0)
    with pytest.raises(ValueError, match="shape"):
        augmented_chain(tmap, np.ones((2, NS), np.int8), probs)
    with pytest.raises(ValueError, match="controllers 1 and 2"):
        augmented_chain(tmap, np.zeros((2, NS, NS), np.int8), probs)
