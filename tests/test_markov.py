"""Markov chain and MFPT on small synthetic chains with known answers."""

import math
from fractions import Fraction

import numpy as np
import pytest
import scipy.sparse as sp

from metastable import terrain
from metastable.analysis import markov

S = terrain.SLOPES_DEG
P0 = terrain.slope_probabilities(0.0, 1.0)


def uniform_failure_map(n, fail_slopes, seed=0):
    """Every state fails exactly on the slopes ``fail_slopes`` (both controllers), else random."""
    rng = np.random.default_rng(seed)
    T = rng.integers(0, n, size=(n, 81, 2)).astype(np.int32)
    T[:, fail_slopes, :] = n
    return T


def tail_slopes(threshold_deg):
    return np.flatnonzero(S >= threshold_deg)


def exact_uniform_mfpt(fail_slopes, p=P0):
    return 1.0 / math.fsum(p[fail_slopes])


def two_state_map(fail0, to1_from0, fail1, to0_from1):
    """2-state chain: slopes in fail0 fail from state 0, slopes in to1_from0 go 0 -> 1, others 0 -> 0."""
    T = np.zeros((2, 81, 2), dtype=np.int32)
    T[1, :, :] = 1
    T[0, to1_from0, :] = 1
    T[0, fail0, :] = 2
    T[1, to0_from1, :] = 0
    T[1, fail1, :] = 2
    return T


def two_state_exact(T, p=P0):
    """1 - lambda of a 2x2 transient block in cancellation-free closed form."""
    def mass(i, k):
        return math.fsum(p[T[i, :, 0] == k])
    b, c = mass(0, 1), mass(1, 0)
    p1, p2 = mass(0, 2), mass(1, 2)
    A, D = b + p1, c + p2              # 1 - Q00, 1 - Q11 without cancellation
    det = b * p2 + c * p1 + p1 * p2    # A D - b c
    mu = 2 * det / ((A + D) + math.sqrt((A - D) ** 2 + 4 * b * c))
    psi = np.array([(D + b) / det, (A + c) / det])
    return mu, psi


ONES2 = None


def ones(n):
    return np.ones((n, 81), dtype=np.int8)


# ------------------------------------------------------------------------------------------------

def test_transition_matrix_rows_and_entries():
    n = 30
    T = uniform_failure_map(n, tail_slopes(2.0), seed=1)
    rng = np.random.default_rng(2)
    choice = rng.integers(1, 3, size=(n, 81)).astype(np.int8)
    Ts = markov.transition_matrix(T, choice, P0)
    assert Ts.shape == (n + 1, n + 1)
    dense = np.zeros((n + 1, n + 1))
    for i in range(n):
        for j in range(81):
            dense[i, T[i, j, choice[i, j] - 1]] += P0[j]
    dense[n, n] = 1.0
    np.testing.assert_allclose(Ts.toarray(), dense, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(Ts.sum(axis=1)).ravel(), 1.0, atol=1e-14)
    ch = markov.transient_chain(T, choice, P0)
    np.testing.assert_allclose(ch.Q.toarray(), dense[:n, :n], atol=1e-15)
    np.testing.assert_allclose(ch.p_fail, dense[:n, n], atol=1e-15)


def test_failure_probability_is_summed_not_one_minus_rowsum():
    # failure only on the far tail: p ~ 1e-18, far below 1 - (row sum) resolution
    T = uniform_failure_map(5, [80])
    pf = markov.failure_probabilities(T, ones(5), P0)
    np.testing.assert_array_equal(pf, np.full(5, P0[80]))
    assert 0 < pf[0] < 1e-15


def test_stochastic_policy_matrix_is_mixture():
    n = 20
    rng = np.random.default_rng(3)
    T = rng.integers(0, n + 1, size=(n, 81, 2)).astype(np.int32)
    T1 = markov.transition_matrix(T, ones(n), P0).toarray()
    T2 = markov.transition_matrix(T, 2 * ones(n), P0).toarray()
    Tm = markov.transition_matrix(T, np.full((n, 81), 0.25), P0).toarray()
    np.testing.assert_allclose(Tm, 0.75 * T1 + 0.25 * T2, atol=1e-15)


@pytest.mark.parametrize("threshold", [1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 7.75, 8.0, 8.25])
def test_exact_mfpt_uniform_failure_to_1e15(threshold):
    fs = tail_slopes(threshold)
    want = exact_uniform_mfpt(fs)
    T = uniform_failure_map(50, fs)
    res = markov.mfpt_exact(T, ones(50), P0)
    assert res.converged and res.reason == "converged"
    assert res.mfpt == pytest.approx(want, rel=1e-9)
    assert res.phi.sum() == pytest.approx(1.0, abs=1e-14)


def test_exact_mfpt_range_covers_10_to_1e15():
    mf = [exact_uniform_mfpt(tail_slopes(t)) for t in (1.5, 8.25)]
    assert 10 <= mf[0] < 20 and mf[1] > 1e15


@pytest.mark.parametrize("fail0,fail1", [((78, 79, 80), (80,)), ((70, 75), (79, 80)), ((60,), (80,)),
                                         ((0, 80), (75,)), ((40, 41), (50,))])
def test_exact_mfpt_two_state_closed_form(fail0, fail1):
    T = two_state_map(list(fail0), list(range(10, 30)), list(fail1), list(range(50, 60)))
    mu, _ = two_state_exact(T)
    res = markov.mfpt_exact(T, ones(2), P0)
    assert res.one_minus_lambda == pytest.approx(mu, rel=1e-9)
    assert res.mfpt == pytest.approx(1 / mu, rel=1e-9)


def test_exact_mfpt_lumpable_chain_matches_two_state():
    """40 states in two groups that lump exactly onto the 2-state chain; MFPT ~ 5e18."""
    rng = np.random.default_rng(4)
    n, half = 40, 20
    fail0, fail1 = [76, 77], [79]
    T2 = two_state_map(fail0, list(range(10, 30)), fail1, list(range(50, 60)))
    T = np.empty((n, 81, 2), dtype=np.int32)
    for i in range(n):
        g = 0 if i < half else 1
        for j in range(81):
            dest = T2[g, j, 0]
            T[i, j, :] = n if dest == 2 else rng.integers(0, half) + half * dest
    mu, _ = two_state_exact(T2)
    res = markov.mfpt_exact(T, ones(n), P0)
    assert 1e15 < 1 / mu < 1e20
    assert res.mfpt == pytest.approx(1 / mu, rel=1e-9)


def test_eigs_documented_behaviour():
    """1/(1-lambda2) is accurate for moderate MFPTs; its absolute error in 1-lambda2 is O(1e-16)."""
    rel_err = {}
    for t in (1.5, 3.0, 5.0, 6.5, 8.25):
        fs = tail_slopes(t)
        want = exact_uniform_mfpt(fs)
        for dense_below, n in ((400, 50), (0, 500)):
            T = uniform_failure_map(n, fs)
            e = markov.mfpt_eigs(T, ones(n), P0, dense_below=dense_below)
            assert e.solver == ("dense" if dense_below else "arpack")
            assert e.eigenvalues[0].real == pytest.approx(1.0, abs=1e-12)
            gap = 1.0 - e.lambda2.real
            assert abs(gap - 1.0 / want) <= 2e-13          # documented: absolute error ~ few ulp
            if want < 1e6:
                assert e.mfpt == pytest.approx(want, rel=1e-6)
            rel_err[(t, n)] = abs(e.mfpt - want) / want if math.isfinite(e.mfpt) else math.inf
            # the exact method stays at 1e-9 on the same chain
            assert markov.mfpt_exact(T, ones(n), P0).mfpt == pytest.approx(want, rel=1e-9)
    # at MFPT ~ 1e15 the eigenvalue estimate carries no reliable digits (documented limit)
    assert max(rel_err[(8.25, 50)], rel_err[(8.25, 500)]) > 1e-4


def test_no_failure_reachable_is_infinite():
    T = np.random.default_rng(0).integers(0, 10, size=(10, 81, 2)).astype(np.int32)
    res = markov.mfpt_exact(T, ones(10), P0)
    assert res.mfpt == math.inf and res.reason == "no_failure_reachable"
    pt = markov.passage_times(T, ones(10), P0)
    assert np.all(np.isinf(pt.psi))
    mc = markov.mfpt_monte_carlo(T, ones(10), P0, n_walkers=50, rng=1, start=0, max_steps=200)
    assert mc.n_censored == 50 and mc.mean == 200


def test_partly_closed_chain_is_infinite():
    """States 0-4 fail sometimes; states 5-9 form a closed failure-free class reachable from 0."""
    T = np.zeros((10, 81, 2), dtype=np.int32)
    T[:5] = np.arange(5)[:, None, None]
    T[:5, 70:, :] = 10
    T[0, 40, :] = 5
    T[5:] = 5 + (np.arange(5)[:, None, None] + 1) % 5
    res = markov.mfpt_exact(T, ones(10), P0)
    assert res.mfpt == math.inf
    pt = markov.passage_times(T, ones(10), P0)
    assert np.isinf(pt.psi[0]) and np.all(np.isinf(pt.psi[5:]))
    # states 1-4 never reach the closed class: finite, each fails w.p. mass(S[70:]) per step
    want = 1.0 / math.fsum(P0[70:])
    np.testing.assert_allclose(pt.psi[1:5], want, rtol=1e-9)


def test_everything_fails_immediately_mfpt_is_one():
    T = np.full((7, 81, 2), 7, dtype=np.int32)
    res = markov.mfpt_exact(T, ones(7), P0)
    assert res.mfpt == 1.0 and res.lam == 0.0
    np.testing.assert_array_equal(markov.passage_times(T, ones(7), P0).psi, 1.0)
    mc = markov.mfpt_monte_carlo(T, ones(7), P0, n_walkers=100, rng=0, start=3)
    assert mc.mean == 1.0 and mc.std == 0.0 and mc.n_censored == 0


def test_nilpotent_chain_convention():
    """0 -> 1 -> failure deterministically: psi = (2, 1); Psi = 1 (lambda = 0 convention)."""
    T = np.empty((2, 81, 2), dtype=np.int32)
    T[0] = 1
    T[1] = 2
    res = markov.mfpt_exact(T, ones(2), P0)
    assert res.reason == "nilpotent" and res.mfpt == 1.0
    np.testing.assert_allclose(markov.passage_times(T, ones(2), P0).psi, [2.0, 1.0], rtol=1e-14)
    mc = markov.mfpt_monte_carlo(T, ones(2), P0, n_walkers=10, rng=0, start=0)
    np.testing.assert_array_equal(mc.steps, 2)


def test_periodic_block_uses_damped_fallback():
    # 0 <-> 1 alternate; p0 = 0.1, p1 = 0.3: eigenvalues +-sqrt(0.9 * 0.7)
    Q = sp.csr_matrix(np.array([[0.0, 0.9], [0.7, 0.0]]))
    pf = np.array([0.1, 0.3])
    res = markov.quasi_stationary(Q, pf, max_sweeps=200)
    assert res.converged and res.damping == 0.5
    rho = math.sqrt(0.9 * 0.7)
    assert res.one_minus_lambda == pytest.approx(1 - rho, rel=1e-10)


def test_passage_times_exact_rational_small_chain():
    """psi of eq. 22 against an exact rational solve on a random 6-state chain."""
    rng = np.random.default_rng(7)
    n = 6
    T = rng.integers(0, n, size=(n, 81, 2)).astype(np.int32)
    T[:, 64:, 0] = n             # controller 1 fails above +6 deg
    T[:, :12, 1] = n             # controller 2 fails below -7 deg
    choice = rng.integers(1, 3, size=(n, 81)).astype(np.int8)
    p = terrain.slope_probabilities(2.0, 1.5)
    # exact (I - Q) psi = 1 with Fractions of the float probabilities
    Qf = [[Fraction(0)] * n for _ in range(n)]
    for i in range(n):
        for j in range(81):
            k = T[i, j, choice[i, j] - 1]
            if k < n:
                Qf[i][k] += Fraction(p[j])
    A = [[(Fraction(int(i == k)) - Qf[i][k]) for k in range(n)] + [Fraction(1)] for i in range(n)]
    for col in range(n):      # Gauss-Jordan
        piv = next(r for r in range(col, n) if A[r][col] != 0)
        A[col], A[piv] = A[piv], A[col]
        A[col] = [x / A[col][col] for x in A[col]]
        for r in range(n):
            if r != col and A[r][col] != 0:
                A[r] = [a - A[r][col] * b for a, b in zip(A[r], A[col])]
    want = np.array([float(A[i][n]) for i in range(n)])
    pt = markov.passage_times(T, choice, p)
    assert pt.converged
    np.testing.assert_allclose(pt.psi, want, rtol=1e-9)
    # eq. 23: sum phi psi = Psi
    assert float(pt.mfpt.phi @ pt.psi) == pytest.approx(pt.mfpt.mfpt, rel=1e-9)


def test_passage_times_two_state_high_mfpt():
    T = two_state_map([76, 77], list(range(10, 30)), [79], list(range(50, 60)))
    mu, psi = two_state_exact(T)
    pt = markov.passage_times(T, ones(2), P0)
    assert pt.method == "deflated" and pt.converged
    assert psi.min() > 1e11
    np.testing.assert_allclose(pt.psi, psi, rtol=1e-9)


def test_passage_times_uniform_large_chain():
    fs = tail_slopes(6.0)
    T = uniform_failure_map(2000, fs, seed=5)
    pt = markov.passage_times(T, ones(2000), P0)
    np.testing.assert_allclose(pt.psi, exact_uniform_mfpt(fs), rtol=1e-9)


def test_monte_carlo_geometric_statistics():
    fs = tail_slopes(1.5)
    q = math.fsum(P0[fs])
    T = uniform_failure_map(100, fs)
    mc = markov.mfpt_monte_carlo(T, ones(100), P0, n_walkers=20000, rng=np.random.default_rng(11))
    assert mc.n_censored == 0
    assert abs(mc.mean - 1 / q) < 4 * mc.stderr
    assert mc.std == pytest.approx(math.sqrt(1 - q) / q, rel=0.05)
    # same seed -> same result
    mc2 = markov.mfpt_monte_carlo(T, ones(100), P0, n_walkers=20000, rng=11)
    np.testing.assert_array_equal(mc.steps, mc2.steps)


def test_monte_carlo_matches_exact_on_structured_chain_and_stochastic_policy():
    rng = np.random.default_rng(5)
    n = 60
    T = rng.integers(0, n, size=(n, 81, 2)).astype(np.int32)
    T[:, 50:, 0] = n          # controller 1 fails above 2.5 deg
    T[:, :35, 1] = n          # controller 2 fails below -1.25 deg
    p = terrain.slope_probabilities(0.5, 1.0)
    for choice in (np.full((n, 81), 0.5), np.where(S < 3.0, 1, 2).astype(np.int8)[None].repeat(n, 0)):
        ex = markov.mfpt_exact(T, choice, p)
        mc = markov.mfpt_monte_carlo(T, choice, p, n_walkers=20000, rng=3)
        assert abs(mc.mean - ex.mfpt) < 4 * mc.stderr
        # start distribution as a vector is accepted as well
        mc_v = markov.mfpt_monte_carlo(T, choice, p, n_walkers=2000, rng=3, start=ex.phi)
        assert mc_v.n_walkers == 2000


def test_monte_carlo_censoring():
    fs = tail_slopes(4.0)      # MFPT ~ 3e4
    T = uniform_failure_map(20, fs)
    mc = markov.mfpt_monte_carlo(T, ones(20), P0, n_walkers=200, rng=0, max_steps=50)
    assert mc.n_censored > 190
    assert mc.steps.max() == 50


def test_mfpt_over_means_matches_single_calls():
    rng = np.random.default_rng(9)
    n = 80
    T = rng.integers(0, n, size=(n, 81, 2)).astype(np.int32)
    T[:, 60:, 0] = n
    T[:, :25, 1] = n
    c = np.where(S < 0.0, 1, 2).astype(np.int8)[None].repeat(n, 0)
    means = terrain.MEANS_DEG[::8]
    curve = markov.mfpt_over_means(T, c, means)
    for k, mu in enumerate(means):
        one = markov.mfpt_exact(T, c, terrain.slope_probabilities(mu, 1.0)).mfpt
        assert curve.mfpt[k] == pytest.approx(one, rel=1e-10)
    assert curve.converged.all()
    # per-mean policies (list and callable) give the same for identical tables
    curve2 = markov.mfpt_over_means(T, [c] * len(means), means)
    curve3 = markov.mfpt_over_means(T, lambda mu: c, means, warm_start=False)
    np.testing.assert_allclose(curve2.mfpt, curve.mfpt, rtol=1e-10)
    np.testing.assert_allclose(curve3.mfpt, curve.mfpt, rtol=1e-10)


def test_validation_errors():
    T = np.zeros((3, 81, 2), dtype=np.int32)
    with pytest.raises(ValueError, match="shape"):
        markov.validate_transition_map(np.zeros((3, 80, 2), dtype=np.int32))
    with pytest.raises(ValueError, match=r"\[0, N=3\]"):
        markov.validate_transition_map(T + 4)
    with pytest.raises(ValueError, match="controllers 1 and 2"):
        markov.mfpt_exact(T, np.zeros((3, 81), dtype=np.int8), P0)
    with pytest.raises(ValueError, match="sum to 1"):
        markov.mfpt_exact(T, ones(3), P0 * 2)
    with pytest.raises(ValueError, match="shape"):
        markov.mfpt_exact(T, ones(4), P0)


def test_block_left_product_by_source_blocks_is_bit_for_bit(monkeypatch):
    """The block left product cut into source blocks (any block size) gives bit for bit the sums of
    the single-distribution product for every column, for deterministic and stochastic policies;
    and the block iteration's MFPTs do not depend on the block size."""
    rng = np.random.default_rng(5)
    n = 150
    T = rng.integers(0, n, size=(n, 81, 2)).astype(np.int32)
    T[rng.random((n, 81, 2)) < 0.05] = n
    P = np.stack([terrain.slope_probabilities(mu, 1.0) for mu in (-6.0, -1.0, 0.0, 2.5, 7.0)], axis=1)
    phi = rng.random((n, P.shape[1]))
    for choice in (rng.integers(1, 3, size=(n, 81)).astype(np.int8), rng.random((n, 81))):
        c, stochastic = markov.validate_choice(choice, n)
        pat = markov._Pattern(T, c, stochastic)
        want = np.stack([pat.left(np.ascontiguousarray(phi[:, k]), P[:, k]) for k in range(P.shape[1])], axis=1)
        for rows in (1, 7, 64, n):
            got = np.empty_like(phi)
            markov._left_product_block(*pat.source_blocks(rows), pat.src, pat.slope, pat.wt, stochastic, phi,
                                       np.ascontiguousarray(P), got)
            np.testing.assert_array_equal(got, want)
        pf = pat.p_fail_block(P)
        for k in range(P.shape[1]):
            np.testing.assert_array_equal(pf[:, k], pat.p_fail(np.ascontiguousarray(P[:, k])))
        means = terrain.MEANS_DEG[::3]
        one = markov.mfpt_over_means(T, choice, means)
        monkeypatch.setattr(markov, "_source_block_rows", lambda n, K: 11)
        many = markov.mfpt_over_means(T, choice, means)
        monkeypatch.undo()
        np.testing.assert_array_equal(many.mfpt, one.mfpt)
        np.testing.assert_array_equal(many.sweeps, one.sweeps)


def test_mfpt_over_means_block_iteration_matches_mean_by_mean():
    """One policy for all means: the block power iteration (all means per pass) agrees with the
    mean-by-mean iteration, for deterministic and stochastic policies, and keeps the special
    cases (nilpotent, failure unreachable for some means only, periodic -> damped fallback)."""
    rng = np.random.default_rng(11)
    n = 120
    T = rng.integers(0, n, size=(n, 81, 2)).astype(np.int32)
    T[:, 55:, 0] = n
    T[:, :30, 1] = n
    T[rng.random((n, 81, 2)) < 0.02] = n
    means = terrain.MEANS_DEG[::4]
    for choice in (np.where(S < 0.5, 1, 2).astype(np.int8)[None].repeat(n, 0), rng.random((n, 81))):
        block = markov.mfpt_over_means(T, choice, means)
        single = markov.mfpt_over_means(T, choice, means, block=False)
        np.testing.assert_allclose(block.mfpt, single.mfpt, rtol=1e-10)
        np.testing.assert_allclose(block.one_minus_lambda, single.one_minus_lambda, rtol=1e-10)
        assert block.converged.all()
    # nilpotent: 0 -> 1 -> failure
    Tn = np.empty((2, 81, 2), dtype=np.int32)
    Tn[0] = 1
    Tn[1] = 2
    np.testing.assert_array_equal(markov.mfpt_over_means(Tn, ones(2), means[:3]).mfpt, 1.0)
    # failure reachable only on slopes >= 5 deg: with cdf bins the far means put no mass there
    Tu = np.zeros((3, 81, 2), dtype=np.int32)
    Tu[:, S >= 5.0, :] = 3
    mu3 = np.array([-8.0, 0.0, 6.0])
    b = markov.mfpt_over_means(Tu, ones(3), mu3, method="cdf")
    s = markov.mfpt_over_means(Tu, ones(3), mu3, method="cdf", block=False)
    np.testing.assert_array_equal(np.isinf(b.mfpt), np.isinf(s.mfpt))
    np.testing.assert_allclose(b.mfpt[np.isfinite(s.mfpt)], s.mfpt[np.isfinite(s.mfpt)], rtol=1e-10)
    # periodic 0 <-> 1: plain power iteration oscillates; the column falls back to the damped one
    Tp = np.empty((2, 81, 2), dtype=np.int32)
    Tp[0] = 1
    Tp[1] = 0
    Tp[0, S > 2.0, :] = 2
    Tp[1, S < -1.5, :] = 2
    bp = markov.mfpt_over_means(Tp, ones(2), [0.0, 0.5], max_sweeps=200)
    sp_ = [markov.mfpt_exact(Tp, ones(2), terrain.slope_probabilities(mu, 1.0), max_sweeps=200) for mu in (0.0, 0.5)]
    assert bp.converged.all() and bp.sweeps.min() > 200
    np.testing.assert_allclose(bp.mfpt, [r.mfpt for r in sp_], rtol=1e-10)
