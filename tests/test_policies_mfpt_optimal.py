"""The undiscounted MFPT-optimal policy against brute-force enumeration of all policies."""

import itertools

import numpy as np
import pytest

from metastable import terrain
from metastable.analysis import markov, policies
from metastable.analysis.transitions import TransitionMap

JS = [30, 40, 50]


def small_chain(seed, n=3):
    rng = np.random.default_rng(seed)
    T = rng.integers(0, n + 1, size=(n, 81, 2)).astype(np.int32)
    p = np.zeros(81)
    p[JS] = rng.dirichlet(np.ones(len(JS)))
    return T, p


def enumerate_policies(n, evaluate):
    """psi of every policy over the decision points (state, slope in JS); the componentwise best."""
    points = [(i, j) for i in range(n) for j in JS]
    rows = []
    for bits in itertools.product((1, 2), repeat=len(points)):
        c = np.ones((n, 81), dtype=np.int8)
        for (i, j), b in zip(points, bits):
            c[i, j] = b
        rows.append((evaluate(c), c))
    best = np.max([r[0] for r in rows], axis=0)
    return best, rows


def dense_psi(Q, p_fail):
    """(I - Q)^-1 1, inf where failure is unreachable."""
    n = Q.shape[0]
    reach = markov.can_reach_failure(markov.sp.csr_matrix(Q), p_fail)
    psi = np.full(n, np.inf)
    R = markov.sp.csr_matrix(Q)
    inf = ~reach if reach.all() else markov._reaches(markov._predecessor_graph(R), ~reach)
    ok = ~inf
    if ok.any():
        A = np.eye(ok.sum()) - Q[np.ix_(ok, ok)]
        psi[ok] = np.linalg.solve(A, np.ones(ok.sum()))
    return psi


@pytest.mark.parametrize("seed", range(8))
def test_mfpt_optimal_equals_brute_force_on_the_paper_map(seed):
    T, p = small_chain(seed)
    n = T.shape[0]

    def evaluate(c):
        ch = markov.transient_chain(T, c, p)
        return dense_psi(ch.Q.toarray(), ch.p_fail)

    best, rows = enumerate_policies(n, evaluate)
    # the componentwise optimum is attained by some policy (a stochastic shortest path property)
    assert any(np.allclose(r[0], best, rtol=1e-12) for r in rows if np.isfinite(best).all()) or not np.isfinite(best).all()
    res = policies.mfpt_optimal_policy(T, p)
    assert res.converged
    fin = np.isfinite(best)
    np.testing.assert_array_equal(np.isinf(res.psi), ~fin)
    np.testing.assert_allclose(res.psi[fin], best[fin], rtol=1e-9)
    np.testing.assert_allclose(evaluate(res.choice)[fin], best[fin], rtol=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_mfpt_optimal_equals_brute_force_on_a_stochastic_map(seed):
    rng = np.random.default_rng(100 + seed)
    n, K = 3, 2
    succ = rng.integers(0, n + 1, size=(n, 81, 2, K)).astype(np.int32)
    w = rng.random((n, 81, 2, K))
    w /= w.sum(axis=3, keepdims=True)
    tm = TransitionMap(succ, w, "test")
    p = np.zeros(81)
    p[JS] = rng.dirichlet(np.ones(len(JS)))

    def evaluate(c):
        ch = tm.chain(c, p)
        return dense_psi(ch.Q.toarray(), ch.p_fail)

    best, _ = enumerate_policies(n, evaluate)
    res = policies.mfpt_optimal_policy(tm, p)
    assert res.converged
    fin = np.isfinite(best)
    np.testing.assert_allclose(res.psi[fin], best[fin], rtol=1e-9)
    assert np.all(np.isinf(res.psi[~fin]))


def test_mfpt_optimal_beats_the_discounted_optimum_where_discounting_is_short_sighted():
    """From state 0 controller 1 leads to A, a corridor that fails with 1/40 per step (discounted
    value 13.6, 40 steps), controller 2 to C, which falls with probability 1/2 on its next step
    and otherwise reaches the almost safe B (discounted value 10.5, 5e5 steps). alpha = 0.95
    chooses A on every slope; the undiscounted optimum C."""
    n, A, B, C = 4, 1, 2, 3
    s1, s2, s3, s4 = 40, 41, 42, 43
    p = np.zeros(81)
    p[[s1, s3, s4]] = [0.5, 0.025, 1e-6]
    p[s2] = 1.0 - p.sum()
    T = np.full((n, 81, 2), n, dtype=np.int32)
    T[0, [s1, s2, s3, s4]] = [A, C]
    T[A, [s1, s2, s4]] = A
    T[B, [s1, s2, s3]] = B
    T[C, s1] = B
    zo = policies.value_iteration(T, p).choice(0)
    res = policies.mfpt_optimal_policy(T, p)
    assert res.converged and res.iterations == 2 and res.changes == [4, 0]
    assert np.all(zo[0, [s1, s2, s3, s4]] == 1) and np.all(res.choice[0, [s1, s2, s3, s4]] == 2)
    psi_zo = markov.passage_times(T, zo, p).psi
    np.testing.assert_allclose(psi_zo[0], 41.0, rtol=1e-9)
    np.testing.assert_allclose(res.psi[0], 2.0 + 0.5 * 1e6, rtol=1e-9)


def test_mfpt_optimal_keeps_unresolvable_choices_and_validates():
    T, p = small_chain(3, n=4)
    start = np.ones((4, 81), dtype=np.int8)
    res = policies.mfpt_optimal_policy(T, p, start=start)
    # every choice is greedy for psi, also on the slopes of probability 0 (which cannot change psi)
    q = policies._next_passage_times(T, res.psi)
    mine = np.where(res.choice == 2, q[:, :, 1], q[:, :, 0])
    theirs = np.where(res.choice == 2, q[:, :, 0], q[:, :, 1])
    assert np.all(~(theirs > mine * (1 + 1e-9) + res.resolution))
    np.testing.assert_allclose(res.psi, policies.mfpt_optimal_policy(T, p).psi, rtol=1e-9)
    with pytest.raises(ValueError):
        policies.mfpt_optimal_policy(T, p, start=np.full((4, 81), 0.5))
