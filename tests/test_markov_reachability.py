"""Reachability of the failure state (one predecessor graph, one search) and passage times."""

import math

import numpy as np

from metastable.analysis import markov


def test_zero_probability_edges_are_no_transitions():
    """State 0 fails on every slope of positive probability; a slope of probability 0 would take
    it into state 1, which never fails. The explicitly stored zero of Q is not an edge: state 0
    cannot reach the failure-free state, its passage time is 1, state 1's is infinite."""
    n = 2
    T = np.full((n, 81, 2), n, dtype=np.int32)
    T[1] = 1                          # state 1: walks forever on every slope
    T[0, 10, :] = 1                   # state 0 -> 1 only on slope 10
    p = np.zeros(81)
    p[40] = 1.0                       # ... which has probability 0
    c = np.ones((n, 81), np.int8)
    ch = markov.transient_chain(T, c, p)
    assert ch.Q.nnz >= 1 and ch.Q.toarray()[0, 1] == 0.0          # stored, with value 0
    np.testing.assert_array_equal(markov.can_reach_failure(ch.Q, ch.p_fail), [True, False])
    psi = markov.passage_times(T, c, p).psi
    assert psi[0] == 1.0 and math.isinf(psi[1])


def test_reaches_matches_a_dense_transitive_closure():
    rng = np.random.default_rng(0)
    for trial in range(20):
        n = 12
        A = (rng.random((n, n)) < 0.12) * rng.random((n, n))
        A[rng.random((n, n)) < 0.05] = 0.0
        Q = markov.sp.csr_matrix(A)
        Q.data[rng.random(Q.data.size) < 0.3] = 0.0                 # explicit zeros
        seeds = rng.random(n) < 0.2
        R = (Q.toarray() > 0).astype(int)
        closure = np.eye(n, dtype=int)
        for _ in range(n):
            closure = ((closure + closure @ R) > 0).astype(int)
        want = (closure[:, seeds].sum(axis=1) > 0)
        np.testing.assert_array_equal(markov._reaches(markov._predecessor_graph(Q), seeds), want)
