"""Markov chain of the meshed step map and its mean first passage time (paper Section V.A).

Given the deterministic transition map ``T_d`` of a mesh (int32 ``(N, 81, 2)``; entry = next mesh
index in ``[0, N)`` or the failure index ``N``), a policy and a terrain model, the stochastic
state-transition matrix of eq. 20 is

    T_s[i, k] = sum_j Pr(gamma = s_j) * [T_d[i, j, choice[i, j] - 1] == k],

over the ``N`` transient mesh states and the absorbing failure state (index ``N``; the paper's
``x_1``). ``Q = T_s[:N, :N]`` is its transient block and ``p_i = T_s[i, N]`` the one-step failure
probability of state ``i``. ``p`` is always summed directly from the failure entries of ``T_d``,
never formed as ``1 - sum_k Q[i, k]`` (that difference loses every digit once ``p_i < 1e-16``).

Policies
--------
A deterministic policy is a table ``choice`` int8 ``(N, 81)`` with values in {1, 2} (controller
used in state ``i`` when the coming slope is ``S[j]``). A stochastic policy may be given as a float
array ``(N, 81)`` in [0, 1] holding Pr(controller 2); e.g. ``np.full((N, 81), 0.5)`` is the
"Random" row of Table III. Every function here accepts either.

Counting convention
-------------------
A passage time counts the steps taken from a non-failed state up to *and including* the step that
fails, as in eq. 22: ``psi_i = 1 + sum_j Q_ij psi_j`` and ``psi_failure = 0``. A state that fails on
its first step with certainty has ``psi = 1``; a chain in which every state fails immediately has
MFPT ``Psi = 1``; a chain from which failure cannot be reached has ``Psi = inf``. Monte Carlo
(:func:`mfpt_monte_carlo`) counts the same way. "Steps survived" is ``Psi - 1``.

Three estimates of the system-wide MFPT Psi (eq. 23)
----------------------------------------------------
* :func:`mfpt_exact` (SPEC.md section 8): the quasi-stationary distribution ``phi`` of ``Q``
  (``phi Q = lambda phi``, ``sum(phi) = 1``) by power iteration, then ``1 - lambda = sum_i phi_i p_i``
  and ``Psi = 1 / (1 - lambda)``. Under ``phi`` the number of steps to failure is geometric, so this
  equals eq. 23 exactly (``sum_i phi_i psi_i = 1 / (1 - lambda)``). ``1 - lambda`` is obtained as a
  sum of non-negative terms, so its relative accuracy does not depend on how close ``lambda`` is to
  one: MFPTs of 1e15 and beyond are computed to ~1e-12 relative.
* :func:`mfpt_eigs` (the paper's Estimation_2, eq. 24): ``1 / (1 - lambda_2)`` with ``lambda_2`` the
  second largest eigenvalue of the full ``T_s`` from ARPACK (``scipy.sparse.linalg.eigs``), or from
  LAPACK for small chains. *Double-precision limit:* ``lambda_2`` is a double near 1, whose spacing
  there is 2**-53 ~ 1.1e-16, and ARPACK's residual is itself a few ulp. The absolute error of
  ``1 - lambda_2`` is therefore a small multiple of 1e-16 and the relative error of ``Psi`` grows like
  ``Psi * 1e-16 * c`` (c ~ 1-1000): a few digits at Psi = 1e12, nothing at all at 1e15 and above
  (``lambda_2`` rounds to 1 and the estimate becomes ``inf`` or garbage). The paper's 5.118e13 is
  2**53 / 176 to four digits. Use it only to reproduce the paper.
* :func:`mfpt_monte_carlo` (the paper's Estimation_1): walkers on the chain.

Also :func:`passage_times` (the vector ``psi`` of eq. 22) and :func:`mfpt_over_means` (the MFPT of a
policy for many terrain means at once, reusing the sparsity pattern and warm-starting ``phi``).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Callable

import numba as nb
import numpy as np
import scipy.sparse as sp

from metastable import terrain

N_SLOPES = terrain.N_SLOPES
N_CONTROLLERS = 2

__all__ = [
    "TransientChain", "MFPTResult", "EigsResult", "MonteCarloResult", "PassageTimes", "MFPTCurve",
    "validate_transition_map", "validate_choice", "validate_slope_probs", "next_states",
    "transient_chain", "transition_matrix", "failure_probabilities", "can_reach_failure",
    "quasi_stationary", "mfpt_exact", "mfpt_eigs", "mfpt_eigs_matrix", "mfpt_monte_carlo",
    "passage_times", "mfpt_over_means",
]


# --------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------

def validate_transition_map(T_d) -> np.ndarray:
    """Check a deterministic transition map and return it as a C-contiguous int32 array.

    Parameters
    ----------
    T_d : array_like of int, shape (N, 81, 2)
        ``T_d[i, j, z]`` = next mesh index after a step from state ``i`` on slope ``S[j]`` under
        controller ``z + 1``, in ``[0, N]``; ``N`` is the failure state.

    Raises
    ------
    ValueError
        On a wrong shape, a non-integer dtype or an out-of-range index.
    """
    T = np.asarray(T_d)
    if T.ndim != 3 or T.shape[1:] != (N_SLOPES, N_CONTROLLERS) or T.shape[0] < 1:
        raise ValueError(f"T_d must have shape (N, {N_SLOPES}, {N_CONTROLLERS}) with N >= 1, got {T.shape}")
    if not np.issubdtype(T.dtype, np.integer):
        raise ValueError(f"T_d must hold integers, got dtype {T.dtype}")
    n = T.shape[0]
    if T.dtype != np.int32:
        if T.size and (T.min() < 0 or T.max() > n):
            raise ValueError(f"T_d entries must lie in [0, N={n}] (N = failure)")
        T = T.astype(np.int32)
    T = np.ascontiguousarray(T)
    lo, hi = int(T.min()), int(T.max())
    if lo < 0 or hi > n:
        raise ValueError(f"T_d entries must lie in [0, N={n}] (N = failure); found [{lo}, {hi}]")
    return T


def validate_choice(choice, n_states: int) -> tuple[np.ndarray, bool]:
    """Check a policy table; return ``(array, stochastic)``.

    Parameters
    ----------
    choice : array_like, shape (N, 81)
        Either integers in {1, 2} (deterministic policy; returned as int8) or floats in [0, 1]
        giving Pr(controller 2) (stochastic policy; returned as float64).
    n_states : int
        Number of mesh states N.
    """
    c = np.asarray(choice)
    if c.shape != (n_states, N_SLOPES):
        raise ValueError(f"choice must have shape ({n_states}, {N_SLOPES}), got {c.shape}")
    if np.issubdtype(c.dtype, np.integer) or c.dtype == np.bool_:
        if c.size and not np.all((c == 1) | (c == 2)):
            raise ValueError("a deterministic choice table must hold only the controllers 1 and 2")
        return np.ascontiguousarray(c, dtype=np.int8), False
    if np.issubdtype(c.dtype, np.floating):
        c = np.ascontiguousarray(c, dtype=np.float64)
        if not np.all(np.isfinite(c)) or c.min(initial=0.0) < 0 or c.max(initial=0.0) > 1:
            raise ValueError("a stochastic choice table must hold Pr(controller 2) in [0, 1]")
        return c, True
    raise ValueError(f"choice must be integer (controllers) or float (Pr(controller 2)), got {c.dtype}")


def validate_slope_probs(slope_probs) -> np.ndarray:
    """Check a slope distribution over S: shape (81,), finite, >= 0, summing to 1 (1e-9)."""
    p = np.asarray(slope_probs, dtype=np.float64)
    if p.shape != (N_SLOPES,):
        raise ValueError(f"slope_probs must have shape ({N_SLOPES},), got {p.shape}")
    if not np.all(np.isfinite(p)) or p.min() < 0:
        raise ValueError("slope_probs must be finite and non-negative")
    if abs(p.sum() - 1.0) > 1e-9:
        raise ValueError(f"slope_probs must sum to 1, got {p.sum()!r}")
    return p


# --------------------------------------------------------------------------------------------
# the chain
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class TransientChain:
    """Transient block of the chain.

    Attributes
    ----------
    Q : scipy.sparse.csr_matrix, shape (N, N)
        Transient block of T_s. May hold duplicate (row, column) entries, which every sparse
        product sums; call ``Q.sum_duplicates()`` for the canonical form.
    p_fail : ndarray, shape (N,)
        One-step failure probability of every state, summed directly from the failure entries.
    """

    Q: sp.csr_matrix
    p_fail: np.ndarray

    @property
    def n_states(self) -> int:
        """N, the number of transient (mesh) states."""
        return self.Q.shape[0]


def next_states(T_d, choice) -> np.ndarray:
    """Next mesh index under a deterministic policy, ``T_d[i, j, choice[i, j] - 1]``; int32 (N, 81)."""
    T = validate_transition_map(T_d)
    c, stochastic = validate_choice(choice, T.shape[0])
    if stochastic:
        raise ValueError("next_states needs a deterministic policy (controllers 1 and 2)")
    return _gather_next(T, c)


def _gather_next(T: np.ndarray, c: np.ndarray) -> np.ndarray:
    z = (c == 2)
    return np.where(z, T[:, :, 1], T[:, :, 0])


# numba kernels of the chain pattern. The pattern stores Q transposed ("gather" form): for every
# target state k the list of (source i, slope j[, weight w]) of the non-failing transitions into k,
# sources ascending. Values are never stored: a left product phi Q is
#     (phi Q)[k] = sum_e phi[src[e]] * p[slope[e]] (* w[e]),
# so one pattern serves every terrain distribution p. Failing transitions are kept per source.

@nb.njit(cache=True)
def _pattern_det(T, c):
    n = T.shape[0]
    ns = T.shape[1]
    cnt = np.zeros(n + 1, np.int64)
    fcnt = np.zeros(n + 1, np.int64)
    for i in range(n):
        for j in range(ns):
            k = T[i, j, c[i, j] - 1]
            if k < n:
                cnt[k + 1] += 1
            else:
                fcnt[i + 1] += 1
    for k in range(n):
        cnt[k + 1] += cnt[k]
        fcnt[k + 1] += fcnt[k]
    src = np.empty(cnt[n], np.int32)
    slope = np.empty(cnt[n], np.int8)
    fslope = np.empty(fcnt[n], np.int8)
    pos = cnt[:n].copy()
    fpos = 0
    for i in range(n):
        for j in range(ns):
            k = T[i, j, c[i, j] - 1]
            if k < n:
                e = pos[k]
                src[e] = i
                slope[e] = j
                pos[k] = e + 1
            else:
                fslope[fpos] = j
                fpos += 1
    return cnt, src, slope, fcnt, fslope


@nb.njit(cache=True)
def _pattern_sto(T, c):
    n = T.shape[0]
    ns = T.shape[1]
    cnt = np.zeros(n + 1, np.int64)
    fcnt = np.zeros(n + 1, np.int64)
    for i in range(n):
        for j in range(ns):
            for z in range(2):
                w = c[i, j] if z == 1 else 1.0 - c[i, j]
                if w > 0.0:
                    k = T[i, j, z]
                    if k < n:
                        cnt[k + 1] += 1
                    else:
                        fcnt[i + 1] += 1
    for k in range(n):
        cnt[k + 1] += cnt[k]
        fcnt[k + 1] += fcnt[k]
    src = np.empty(cnt[n], np.int32)
    slope = np.empty(cnt[n], np.int8)
    wt = np.empty(cnt[n], np.float64)
    fslope = np.empty(fcnt[n], np.int8)
    fwt = np.empty(fcnt[n], np.float64)
    pos = cnt[:n].copy()
    fpos = 0
    for i in range(n):
        for j in range(ns):
            for z in range(2):
                w = c[i, j] if z == 1 else 1.0 - c[i, j]
                if w > 0.0:
                    k = T[i, j, z]
                    if k < n:
                        e = pos[k]
                        src[e] = i
                        slope[e] = j
                        wt[e] = w
                        pos[k] = e + 1
                    else:
                        fslope[fpos] = j
                        fwt[fpos] = w
                        fpos += 1
    return cnt, src, slope, wt, fcnt, fslope, fwt


@nb.njit(parallel=True, cache=True)
def _left_product(indptr, src, slope, wt, weighted, phi, p, out):
    n = indptr.size - 1
    for k in nb.prange(n):
        acc = 0.0
        if weighted:
            for e in range(indptr[k], indptr[k + 1]):
                acc += phi[src[e]] * p[slope[e]] * wt[e]
        else:
            for e in range(indptr[k], indptr[k + 1]):
                acc += phi[src[e]] * p[slope[e]]
        out[k] = acc


@nb.njit(parallel=True, cache=True)
def _normalise_stats(y, phi, pf, damping):
    """In place: y <- damped y / sum(y); returns (sum before normalising, y.pf, ||y - phi||_1)."""
    n = y.size
    if damping != 0.0:
        for k in nb.prange(n):
            y[k] = (1.0 - damping) * y[k] + damping * phi[k]
    s = 0.0
    for k in nb.prange(n):
        s += y[k]
    if s == 0.0:
        return 0.0, 0.0, 0.0
    inv = 1.0 / s
    eps = 0.0
    d = 0.0
    for k in nb.prange(n):
        v = y[k] * inv
        y[k] = v
        eps += v * pf[k]
        d += abs(v - phi[k])
    return s, eps, d


@nb.njit(parallel=True, cache=True)
def _fail_probs_block(fptr, fslope, fwt, weighted, P, out):
    """out[i, c] = Pr(fail from i) under the slope distribution P[:, c] (P (81, M), out (N, M)):
    the failing transitions of i summed in their stored order, for every column."""
    n = fptr.size - 1
    M = P.shape[1]
    for i in nb.prange(n):
        for c in range(M):
            out[i, c] = 0.0
        for e in range(fptr[i], fptr[i + 1]):
            j = fslope[e]
            if weighted:
                w = fwt[e]
                for c in range(M):
                    out[i, c] += P[j, c] * w
            else:
                for c in range(M):
                    out[i, c] += P[j, c]


@nb.njit(cache=True)
def _reach_back(indptr, src, edge_ok, seeds_mask):
    """Backward BFS from the seed states over the predecessor lists ``src[indptr[k]:indptr[k + 1]]``
    of every state k, using only the edges with ``edge_ok``; returns the states that reach a seed."""
    n = indptr.size - 1
    reach = seeds_mask.copy()
    queue = np.empty(n, np.int64)
    head = 0
    tail = 0
    for i in range(n):
        if reach[i]:
            queue[tail] = i
            tail += 1
    while head < tail:
        k = queue[head]
        head += 1
        for e in range(indptr[k], indptr[k + 1]):
            i = src[e]
            if not reach[i] and edge_ok[e]:
                reach[i] = True
                queue[tail] = i
                tail += 1
    return reach


class _Pattern:
    """Chain of one policy in gather form; evaluates phi Q and p for any slope distribution."""

    def __init__(self, T: np.ndarray, c: np.ndarray, stochastic: bool):
        self.n = T.shape[0]
        self.stochastic = stochastic
        if stochastic:
            (self.indptr, self.src, self.slope, self.wt,
             self.fptr, self.fslope, self.fwt) = _pattern_sto(T, c)
        else:
            self.indptr, self.src, self.slope, self.fptr, self.fslope = _pattern_det(T, c)
            self.wt = np.empty(0, np.float64)
            self.fwt = np.empty(0, np.float64)
        self._support = None
        self._reach = None
        self._blocks = {}

    def left(self, phi: np.ndarray, p: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """phi Q for the slope distribution p."""
        if out is None:
            out = np.empty(self.n)
        _left_product(self.indptr, self.src, self.slope, self.wt, self.stochastic, phi, p, out)
        return out

    def sweeper(self, p: np.ndarray, pf: np.ndarray):
        """A ``sweep(phi, out, damping)`` for :func:`_power_iteration` (no allocation)."""
        def sweep(phi, out, damping):
            _left_product(self.indptr, self.src, self.slope, self.wt, self.stochastic, phi, p, out)
            return _normalise_stats(out, phi, pf, damping)
        return sweep

    def p_fail(self, p: np.ndarray) -> np.ndarray:
        """Pr(fail in one step) of every state under the slope distribution p (81,); (N,)."""
        return self.p_fail_block(np.asarray(p, dtype=np.float64)[:, None])[:, 0]

    def p_fail_block(self, P: np.ndarray) -> np.ndarray:
        """``p_fail`` of every column of P (81, M) in one pass; (N, M)."""
        out = np.empty((self.n, P.shape[1]))
        _fail_probs_block(self.fptr, self.fslope, self.fwt, self.stochastic, np.ascontiguousarray(P), out)
        return out

    def source_blocks(self, rows: int) -> tuple:
        """The gather pattern cut into source blocks of ``rows`` states (:func:`_source_blocks`), cached."""
        if rows not in self._blocks:
            self._blocks[rows] = _source_blocks(self.indptr, self.src, rows)
        return self._blocks[rows]

    def reach(self, p: np.ndarray, p_fail: np.ndarray) -> np.ndarray:
        """can_reach_failure, cached while the support of p is unchanged."""
        support = p > 0
        if self._support is None or not np.array_equal(support, self._support):
            self._support = support
            edge_ok = p[self.slope] > 0.0
            if self.stochastic:
                edge_ok &= self.wt > 0.0
            self._reach = _reaches((self.indptr, self.src, edge_ok), p_fail > 0)
        return self._reach

    def chain(self, p: np.ndarray) -> TransientChain:
        data = p[self.slope]
        if self.stochastic:
            data = data * self.wt
        QT = sp.csr_matrix((data, self.src, self.indptr), shape=(self.n, self.n))
        return TransientChain(QT.T.tocsr(), self.p_fail(p))


def transient_chain(T_d, choice, slope_probs) -> TransientChain:
    """Transient block ``Q`` and failure probabilities ``p`` of the chain of a policy.

    Parameters
    ----------
    T_d : array_like of int, shape (N, 81, 2)
        Deterministic transition map (failure index N).
    choice : array_like, shape (N, 81)
        Policy (controllers 1/2, or float Pr(controller 2)).
    slope_probs : array_like, shape (81,)
        Pr(gamma = S[j]), e.g. ``terrain.slope_probabilities(mean_deg, sigma_deg)``.

    Returns
    -------
    TransientChain
        ``Q`` (CSR, possibly with duplicate entries) and ``p_fail``.
    """
    T = validate_transition_map(T_d)
    c, stochastic = validate_choice(choice, T.shape[0])
    p = validate_slope_probs(slope_probs)
    return _Pattern(T, c, stochastic).chain(p)


def failure_probabilities(T_d, choice, slope_probs) -> np.ndarray:
    """One-step failure probability ``p_i`` of every state, shape (N,), summed directly."""
    return transient_chain(T_d, choice, slope_probs).p_fail


def transition_matrix(T_d, choice, slope_probs) -> sp.csr_matrix:
    """Stochastic state-transition matrix T_s of eq. 20, canonical CSR of shape (N + 1, N + 1).

    Rows and columns ``0..N-1`` are the mesh states, index ``N`` is the absorbing failure state
    (``T_s[N, N] = 1``). Entries with probability zero are not stored.
    """
    ch = transient_chain(T_d, choice, slope_probs)
    return _full_matrix(ch)


def _full_matrix(ch: TransientChain) -> sp.csr_matrix:
    n = ch.n_states
    Q = ch.Q.tocoo()
    fr = np.flatnonzero(ch.p_fail > 0)
    rows = np.concatenate([Q.row, fr, [n]])
    cols = np.concatenate([Q.col, np.full(fr.size, n), [n]])
    vals = np.concatenate([Q.data, ch.p_fail[fr], [1.0]])
    T_s = sp.csr_matrix((vals, (rows, cols)), shape=(n + 1, n + 1))
    T_s.sum_duplicates()
    T_s.eliminate_zeros()
    return T_s


def can_reach_failure(Q, p_fail) -> np.ndarray:
    """Boolean (N,): whether the failure state can be reached (with positive probability) from each state.

    Backward breadth-first search from the states with ``p_fail > 0`` over the edges of ``Q`` with
    positive probability. If any state cannot reach failure, ``Q`` has a closed stochastic
    sub-block, its spectral radius is exactly 1 and the system-wide MFPT is infinite.
    """
    return _reaches(_predecessor_graph(Q), np.asarray(p_fail, dtype=np.float64) > 0)


def _predecessor_graph(Q) -> tuple:
    """The reversed transition graph of ``Q``: (indptr, src, positive) with, for every state k, the
    states ``src[indptr[k]:indptr[k + 1]]`` that have an entry ``Q[i, k]``, and whether it is > 0
    (explicitly stored zeros are no transitions)."""
    R = sp.csr_matrix(Q).T.tocsr()
    return R.indptr, R.indices, R.data > 0


def _reaches(graph: tuple, seeds: np.ndarray) -> np.ndarray:
    """Boolean (N,): the states from which one of ``seeds`` (bool (N,)) can be reached over the
    positive edges of ``graph`` (:func:`_predecessor_graph`); the seeds included."""
    indptr, src, positive = graph
    return _reach_back(indptr, src, positive, np.ascontiguousarray(seeds, dtype=np.bool_))


# --------------------------------------------------------------------------------------------
# (a) exact MFPT: quasi-stationary distribution and the phi.p identity
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class MFPTResult:
    """Result of :func:`mfpt_exact` / :func:`quasi_stationary`.

    Attributes
    ----------
    mfpt : float
        System-wide MFPT Psi = 1 / (1 - lambda) [steps, failing step included]; ``inf`` if failure
        cannot be reached from some state.
    one_minus_lambda : float
        ``1 - lambda = sum_i phi_i p_i``, the per-step failure probability under ``phi``.
    lam : float
        ``lambda`` = ``1 - one_minus_lambda`` (rounded; use ``one_minus_lambda`` for accuracy).
    phi : ndarray, shape (N,)
        Quasi-stationary distribution (sums to 1).
    sweeps : int
        Power-iteration sweeps (sparse products) used.
    converged : bool
        Whether the stopping rule was met within ``max_sweeps`` (always True when ``mfpt`` is
        ``inf`` by reachability or the block is nilpotent).
    damping : float
        Damping of the final iteration (0 = plain power iteration; 0.5 after the periodic fallback).
    rate : float
        Last estimated contraction rate of the iteration (|lambda_2(Q)| / lambda).
    reason : str
        ``"converged"``, ``"max_sweeps"``, ``"no_failure_reachable"`` or ``"nilpotent"`` (every
        path fails within finitely many steps; lambda = 0, Psi = 1).
    """

    mfpt: float
    one_minus_lambda: float
    lam: float
    phi: np.ndarray
    sweeps: int
    converged: bool
    damping: float
    rate: float
    reason: str


def quasi_stationary(Q, p_fail, *, phi0=None, rtol: float = 1e-12, phi_tol: float = 1e-10,
                     max_sweeps: int = 5000, check_reachability: bool = True,
                     _reach: np.ndarray | None = None) -> MFPTResult:
    """Quasi-stationary distribution of a transient block and the exact MFPT (SPEC.md section 8).

    Power iteration ``phi <- phi Q / sum(phi Q)`` from ``phi0`` (default uniform). After every sweep
    ``eps_n = sum_i phi_i p_i``; with ``r_n`` the ratio of consecutive L1 changes of ``phi``
    (clipped to [0, 0.99]) the iteration stops when

        |eps_n - eps_{n-1}| / eps_n <= rtol * (1 - r_n)   and   ||phi_n - phi_{n-1}||_1 <= phi_tol * (1 - r_n),

    i.e. when the geometric-series bound on the remaining change is below the tolerances (checked
    from the third sweep on). If it does not stop within ``max_sweeps`` (e.g. a periodic block,
    where plain power iteration oscillates), it continues from the current ``phi`` with the damped
    iteration ``phi <- (phi + phi Q) / 2``, which has the same fixed point, for up to another
    ``max_sweeps``.

    Parameters
    ----------
    Q : sparse matrix, shape (N, N)
        Transient block (non-negative, row sums <= 1).
    p_fail : array_like, shape (N,)
        One-step failure probabilities, computed directly.
    phi0 : array_like, shape (N,), optional
        Start vector (non-negative, not all zero), e.g. the ``phi`` of a neighbouring terrain mean.
    rtol, phi_tol : float
        Tolerances of the stopping rule above.
    max_sweeps : int
        Sweep limit of each stage.
    check_reachability : bool
        Detect an unreachable failure state by graph search first (``mfpt = inf``).

    Returns
    -------
    MFPTResult
        ``one_minus_lambda`` is the sum of non-negative terms ``phi_i p_i``: its relative accuracy is
        that of ``phi`` (~``rtol``) regardless of how close lambda is to one.

    Notes
    -----
    With several closed classes the uniform start converges to the dominant one (largest lambda),
    i.e. the most metastable part of the mesh, which is the definition of eq. 21 for a walker
    started anywhere. Two nearly decoupled classes with nearly equal lambda make the iteration
    crawl (rate ~ 1); the rule then stops on a mixture of their distributions, whose MFPT lies
    between theirs. If ``phi Q`` vanishes (nilpotent block: every path fails in finitely many
    steps) the last non-zero iterate is returned with ``lambda = 0`` and ``mfpt = 1``.

    Cost: one sparse left product per sweep; a well-mixing mesh converges in 30-60 sweeps
    (about 1 s for N = 139k on this machine with :func:`mfpt_exact`).
    """
    Q = sp.csr_matrix(Q)
    n = Q.shape[0]
    p = np.asarray(p_fail, dtype=np.float64)
    if p.shape != (n,):
        raise ValueError(f"p_fail must have shape ({n},), got {p.shape}")
    reach = None
    if check_reachability:
        reach = can_reach_failure(Q, p) if _reach is None else _reach
    return _power_iteration(_scipy_sweeper(Q, p), p, n, phi0, reach, rtol, phi_tol, max_sweeps)


def _start_vector(phi0, n: int) -> np.ndarray:
    if phi0 is None:
        return np.full(n, 1.0 / n)
    phi = np.array(phi0, dtype=np.float64)
    if phi.shape != (n,) or not np.all(np.isfinite(phi)) or phi.min() < 0 or phi.sum() <= 0:
        raise ValueError("phi0 must be a non-negative finite vector of shape (N,) with a positive sum")
    return phi / phi.sum()


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """a . b by numpy's pairwise summation, in an order fixed by the length alone.

    BLAS ``ddot`` (what ``a @ b`` calls) picks its kernel and blocking by the CPU, so its last bits
    differ between machines; this sum gives the same bits everywhere (and is no less accurate).
    """
    return float(np.sum(a * b))


def _scipy_sweeper(Q, p: np.ndarray):
    QT = Q.T  # CSC view: QT @ phi is the left product phi Q

    def sweep(phi, out, damping):
        out[:] = QT @ phi
        return _normalise_stats(out, phi, p, damping)
    return sweep


def _power_iteration(sweep, p: np.ndarray, n: int, phi0, reach: np.ndarray | None, rtol: float,
                     phi_tol: float, max_sweeps: int) -> MFPTResult:
    """Core of :func:`quasi_stationary`.

    ``sweep(phi, out, damping)`` writes the normalised (damped) phi Q into ``out`` and returns
    ``(sum of phi Q before normalising, out . p, ||out - phi||_1)``.
    """
    phi = _start_vector(phi0, n)
    if reach is not None and not reach.all():
        # a closed failure-free set exists: spectral radius 1. phi = uniform over the states that
        # cannot reach failure (they contain a closed stochastic class).
        phi = (~reach).astype(np.float64)
        phi /= phi.sum()
        return MFPTResult(math.inf, 0.0, 1.0, phi, 0, True, 0.0, math.nan, "no_failure_reachable")
    y = np.empty(n)
    sweeps = 0
    rate = math.nan
    for damping in (0.0, 0.5):
        eps_prev = _dot(phi, p)
        dphi_prev = math.nan
        for it in range(1, max_sweeps + 1):
            s, eps, dphi = sweep(phi, y, damping)
            sweeps += 1
            if s == 0.0:
                # phi Q = 0: all of phi fails on the next step (phi . p = 1 up to the rounding of
                # the slope probabilities), lambda = 0 and Psi = 1 exactly.
                return MFPTResult(1.0, 1.0, 0.0, phi, sweeps, True, damping, 0.0, "nilpotent")
            phi, y = y, phi
            if dphi == 0.0:
                return _qsd_result(phi, eps, sweeps, True, damping, 0.0, "converged")
            if it >= 2 and dphi_prev > 0:
                rate = min(max(dphi / dphi_prev, 0.0), 0.99)
            if it >= 3 and not math.isnan(rate):
                deps = abs(eps - eps_prev) / eps if eps > 0 else (0.0 if eps_prev == 0 else math.inf)
                if deps <= rtol * (1.0 - rate) and dphi <= phi_tol * (1.0 - rate):
                    return _qsd_result(phi, eps, sweeps, True, damping, rate, "converged")
            eps_prev = eps
            dphi_prev = dphi
    warnings.warn(f"quasi-stationary power iteration did not converge in {sweeps} sweeps "
                  f"(rate {rate:.4g}); the MFPT is approximate", RuntimeWarning, stacklevel=3)
    return _qsd_result(phi, _dot(phi, p), sweeps, False, 0.5, rate, "max_sweeps")


def _qsd_result(phi, eps, sweeps, converged, damping, rate, reason) -> MFPTResult:
    mfpt = 1.0 / eps if eps > 0 else math.inf
    return MFPTResult(mfpt, eps, 1.0 - eps, phi, sweeps, converged, damping, rate, reason)


def mfpt_exact(T_d, choice, slope_probs, *, phi0=None, rtol: float = 1e-12, phi_tol: float = 1e-10,
               max_sweeps: int = 5000) -> MFPTResult:
    """Exact system-wide MFPT of a policy: Psi = 1 / sum_i phi_i p_i (SPEC.md section 8).

    Parameters
    ----------
    T_d : array_like of int, shape (N, 81, 2)
        Deterministic transition map, failure index N.
    choice : array_like, shape (N, 81)
        Policy: controllers 1/2 (int) or Pr(controller 2) (float).
    slope_probs : array_like, shape (81,)
        Pr(gamma = S[j]).
    phi0, rtol, phi_tol, max_sweeps
        See :func:`quasi_stationary`.

    Returns
    -------
    MFPTResult
        ``mfpt`` in steps, failing step included (module docstring).
    """
    T = validate_transition_map(T_d)
    c, stochastic = validate_choice(choice, T.shape[0])
    p = validate_slope_probs(slope_probs)
    return _mfpt_pattern(_Pattern(T, c, stochastic), p, phi0, rtol, phi_tol, max_sweeps)


def _mfpt_pattern(pat: "_Pattern", p: np.ndarray, phi0, rtol, phi_tol, max_sweeps) -> MFPTResult:
    pf = pat.p_fail(p)
    reach = pat.reach(p, pf)
    return _power_iteration(pat.sweeper(p, pf), pf, pat.n, phi0, reach, rtol, phi_tol, max_sweeps)


# Block power iteration: the quasi-stationary distributions of one policy's chain for many slope
# distributions at once. Column c of phi (N, K) iterates phi_c <- phi_c Q(p_c) / sum(phi_c Q(p_c))
# with the pattern read once per sweep for all columns; each column follows the stopping rule of
# :func:`_power_iteration` on its own and leaves the block when it stops.

MFPT_BLOCK = 128   # slope distributions per block: memory 3 x 8 B per state and column
# Source block of the block left product: the phi rows of one block of source states (8 B per
# state and column) should stay in the last-level cache while every target gathers from them
# (32 MB shared by the 2 cores here; the other jobs on the machine use it too).
MFPT_SOURCE_BLOCK_BYTES = 8 << 20
MFPT_COMPACT_FRACTION = 1 / 8   # stopped columns leave the block once they are this fraction of it


def _source_block_rows(n: int, K: int) -> int:
    """States per source block for K columns: the power of two nearest MFPT_SOURCE_BLOCK_BYTES / (8 K),
    at least 1,024 and at most N (one block)."""
    rows = 2 ** int(round(math.log2(max(MFPT_SOURCE_BLOCK_BYTES / (8.0 * max(K, 1)), 1.0))))
    return int(min(max(rows, 1024), max(n, 1)))


@nb.njit(cache=True)
def _source_blocks(indptr, src, rows):
    """Cut the gather pattern by source block: states ``[b * rows, (b + 1) * rows)`` form block b.

    Returns ``(bptr, tgt, lo, hi)``: the pairs ``bptr[b]:bptr[b + 1]`` of block b give a target
    state ``tgt`` (ascending) and the range ``[lo, hi)`` of its stored transitions whose sources lie
    in block b. Sources are ascending within a target, so that range is contiguous and the blocks
    in order visit every target's transitions in their stored order.
    """
    n = indptr.size - 1
    nblk = (n + rows - 1) // rows
    cnt = np.zeros(nblk + 1, np.int64)
    for k in range(n):
        last = -1
        for e in range(indptr[k], indptr[k + 1]):
            b = src[e] // rows
            if b != last:
                cnt[b + 1] += 1
                last = b
    for b in range(nblk):
        cnt[b + 1] += cnt[b]
    m = cnt[nblk]
    tgt = np.empty(m, np.int32)
    lo = np.empty(m, np.int64)
    hi = np.empty(m, np.int64)
    pos = cnt[:nblk].copy()
    for k in range(n):
        e = indptr[k]
        e1 = indptr[k + 1]
        while e < e1:
            b = src[e] // rows
            f = e + 1
            while f < e1 and src[f] // rows == b:
                f += 1
            q = pos[b]
            tgt[q] = k
            lo[q] = e
            hi[q] = f
            pos[b] = q + 1
            e = f
    return cnt, tgt, lo, hi


@nb.njit(parallel=True, cache=True)
def _left_product_block(bptr, tgt, lo, hi, src, slope, wt, weighted, phi, P, out):
    """out[:, c] = phi[:, c] Q(P[:, c]) for every column (phi, out (N, K); P (81, K)).

    Source block by source block (:func:`_source_blocks`; targets in parallel within a block), so
    that the gathered rows of phi come from the cache rather than from memory. ``out[k, c]``
    accumulates the transitions into k in their stored order (sources ascending), whatever the
    blocks: the sums are bit for bit those of a plain pass over the gather pattern.
    """
    n = out.shape[0]
    K = out.shape[1]
    for k in nb.prange(n):
        for c in range(K):
            out[k, c] = 0.0
    for b in range(bptr.size - 1):
        for q in nb.prange(bptr[b], bptr[b + 1]):
            k = tgt[q]
            if weighted:
                for e in range(lo[q], hi[q]):
                    s = src[e]
                    j = slope[e]
                    w = wt[e]
                    for c in range(K):
                        out[k, c] += phi[s, c] * P[j, c] * w
            else:
                for e in range(lo[q], hi[q]):
                    s = src[e]
                    j = slope[e]
                    for c in range(K):
                        out[k, c] += phi[s, c] * P[j, c]


@nb.njit(parallel=True, cache=True)
def _normalise_stats_block(y, phi, pf, part):
    """Column-wise :func:`_normalise_stats` without damping; returns (sums, y.pf, ||y - phi||_1), each (K,).

    part : (chunks, 3, K) scratch; the partial sums are added in a fixed order (deterministic).
    A column whose sum is 0 is left unnormalised.
    """
    n, K = y.shape
    nchunk = part.shape[0]
    step = (n + nchunk - 1) // nchunk
    for t in nb.prange(nchunk):
        for c in range(K):
            part[t, 0, c] = 0.0
        for i in range(t * step, min(n, (t + 1) * step)):
            for c in range(K):
                part[t, 0, c] += y[i, c]
    s = np.zeros(K)
    for t in range(nchunk):
        for c in range(K):
            s[c] += part[t, 0, c]
    inv = np.empty(K)
    for c in range(K):
        inv[c] = 1.0 / s[c] if s[c] != 0.0 else 1.0
    for t in nb.prange(nchunk):
        for c in range(K):
            part[t, 1, c] = 0.0
            part[t, 2, c] = 0.0
        for i in range(t * step, min(n, (t + 1) * step)):
            for c in range(K):
                v = y[i, c] * inv[c]
                y[i, c] = v
                part[t, 1, c] += v * pf[i, c]
                part[t, 2, c] += abs(v - phi[i, c])
    eps = np.zeros(K)
    d = np.zeros(K)
    for t in range(nchunk):
        for c in range(K):
            eps[c] += part[t, 1, c]
            d[c] += part[t, 2, c]
    return s, eps, d


def _mfpt_block(pat: "_Pattern", probs, rtol: float, phi_tol: float, max_sweeps: int) -> list:
    """Exact MFPT of one policy's chain for every slope distribution of ``probs`` (M, 81).

    Each column starts from the uniform distribution and stops by the rule of
    :func:`_power_iteration` (same tolerances); a column that has not stopped after ``max_sweeps``
    continues alone in :func:`_power_iteration` (with its damped fallback) from where it is, its
    sweeps counted on. Returns one :class:`MFPTResult` per distribution.
    """
    n = pat.n
    m = len(probs)
    results: list = [None] * m
    PFall = pat.p_fail_block(np.stack(probs, axis=1)) if m else np.empty((n, 0))
    pfs = [PFall[:, k] for k in range(m)]                     # views; copied where a kernel needs one
    todo = []
    for k in range(m):
        reach = pat.reach(probs[k], pfs[k])
        if reach.all():
            todo.append(k)
        else:
            pf = np.ascontiguousarray(pfs[k])
            results[k] = _power_iteration(pat.sweeper(probs[k], pf), pf, n, None, reach, rtol, phi_tol,
                                          max_sweeps)
    nchunk = max(1, min(256, n))
    for g0 in range(0, len(todo), MFPT_BLOCK):
        cols = np.array(todo[g0:g0 + MFPT_BLOCK], dtype=np.int64)     # column -> distribution
        K = cols.size
        # three flat buffers hold phi, y and the target of a compaction, so that dropping stopped
        # columns allocates nothing (no page faults on fresh memory) and copies once
        bufs = [np.empty(n * K) for _ in range(3)]
        ip, iy, isp = 0, 1, 2                                          # buffers of phi, y, spare
        phi = bufs[ip].reshape(n, K)
        phi.fill(1.0 / n)
        y = bufs[iy].reshape(n, K)
        PF = np.ascontiguousarray(PFall[:, cols])
        Pc = np.ascontiguousarray(np.stack([probs[k] for k in cols], axis=1))
        part = np.empty((nchunk, 3, K))
        eps_prev = (phi * PF).sum(axis=0)
        dphi_prev = np.full(K, math.nan)
        rate = np.full(K, math.nan)
        active = np.ones(K, dtype=bool)     # stopped columns stay in the arrays until compacted
        it = 0
        while active.any():
            it += 1
            blocks = pat.source_blocks(_source_block_rows(n, cols.size))
            _left_product_block(*blocks, pat.src, pat.slope, pat.wt, pat.stochastic, phi, Pc, y)
            s, eps, dphi = _normalise_stats_block(y, phi, PF, part)
            for c in np.flatnonzero(active):
                k = int(cols[c])
                if s[c] == 0.0:
                    results[k] = MFPTResult(1.0, 1.0, 0.0, phi[:, c].copy(), it, True, 0.0, 0.0, "nilpotent")
                    active[c] = False
                    continue
                if dphi[c] == 0.0:
                    results[k] = _qsd_result(y[:, c].copy(), float(eps[c]), it, True, 0.0, 0.0, "converged")
                    active[c] = False
                    continue
                if it >= 2 and dphi_prev[c] > 0:
                    rate[c] = min(max(dphi[c] / dphi_prev[c], 0.0), 0.99)
                if it >= 3 and not math.isnan(rate[c]):
                    e, ep = float(eps[c]), float(eps_prev[c])
                    deps = abs(e - ep) / e if e > 0 else (0.0 if ep == 0 else math.inf)
                    if deps <= rtol * (1.0 - rate[c]) and dphi[c] <= phi_tol * (1.0 - rate[c]):
                        results[k] = _qsd_result(y[:, c].copy(), e, it, True, 0.0, float(rate[c]), "converged")
                        active[c] = False
                        continue
                if it >= max_sweeps:
                    pf = np.ascontiguousarray(pfs[k])
                    res = _power_iteration(pat.sweeper(probs[k], pf), pf, n, y[:, c], None, rtol,
                                           phi_tol, max_sweeps)
                    res.sweeps += it
                    results[k] = res
                    active[c] = False
            eps_prev, dphi_prev = eps, dphi
            phi, y = y, phi
            ip, iy = iy, ip
            # Drop the stopped columns once they are MFPT_COMPACT_FRACTION of the block: until then they ride
            # along, which costs less than copying the block every time one column stops.
            # Columns are independent, so this changes no live column.
            n_stopped = cols.size - int(active.sum())
            if active.any() and n_stopped and n_stopped >= MFPT_COMPACT_FRACTION * cols.size:
                live = active
                kl = int(live.sum())
                new_phi = bufs[isp][:n * kl].reshape(n, kl)
                np.take(phi, np.flatnonzero(live), axis=1, out=new_phi)
                ip, iy, isp = isp, ip, iy
                phi = new_phi
                y = bufs[iy][:n * kl].reshape(n, kl)
                cols = cols[live]
                PF = np.ascontiguousarray(PF[:, live])
                Pc = np.ascontiguousarray(Pc[:, live])
                part = np.empty((nchunk, 3, kl))
                eps_prev, dphi_prev, rate = eps_prev[live], dphi_prev[live], rate[live]
                active = np.ones(kl, dtype=bool)
    return results


# --------------------------------------------------------------------------------------------
# (b) the paper's Estimation_2: 1 / (1 - lambda_2)
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class EigsResult:
    """Result of :func:`mfpt_eigs`.

    Attributes
    ----------
    mfpt : float
        ``1 / (1 - Re lambda_2)``; ``inf`` when ``Re lambda_2 >= 1`` in double precision.
    lambda2 : complex
        Second largest eigenvalue (by real part) of the full T_s.
    eigenvalues : ndarray
        The eigenvalues returned by the solver, sorted by decreasing real part.
    solver : str
        ``"arpack"`` or ``"dense"``.
    """

    mfpt: float
    lambda2: complex
    eigenvalues: np.ndarray
    solver: str


def mfpt_eigs_matrix(T_s, *, k: int = 2, dense_below: int = 400, tol: float = 0.0,
                     maxiter: int | None = None, seed: int = 0) -> EigsResult:
    """Estimation_2 of the paper from a full stochastic matrix (failure state included).

    Parameters
    ----------
    T_s : sparse or dense matrix, shape (M, M)
        Row-stochastic matrix of the whole chain, absorbing failure state included.
    k : int
        Number of eigenvalues ARPACK computes (largest magnitude; >= 2).
    dense_below : int
        Use dense LAPACK ``eigvals`` when ``M < dense_below`` (ARPACK needs k < M - 1 and is
        pointless for tiny chains).
    tol, maxiter
        ARPACK tolerance (0 = machine precision) and iteration limit.
    seed : int
        Seed of ARPACK's deterministic start vector (the all-ones vector is an eigenvector of a
        stochastic matrix and must not be used).

    Notes
    -----
    ``lambda_2`` is the eigenvalue with the second largest real part among those returned (the
    largest is the absorbing state's 1). Its double-precision limit is described in the module
    docstring: an absolute error of a few 1e-16 in ``1 - lambda_2``.
    """
    m = T_s.shape[0]
    if m < dense_below or m <= k + 2:
        A = T_s.toarray() if sp.issparse(T_s) else np.asarray(T_s, dtype=np.float64)
        ev = np.linalg.eigvals(A)
        solver = "dense"
    else:
        from scipy.sparse.linalg import eigs

        v0 = np.random.default_rng(seed).random(m) + 0.5
        ev = eigs(sp.csr_matrix(T_s), k=k, which="LM", v0=v0, tol=tol, maxiter=maxiter,
                  return_eigenvectors=False)
        solver = "arpack"
    ev = np.asarray(ev, dtype=complex)
    ev = ev[np.argsort(-ev.real, kind="stable")]
    if ev.size < 2:
        return EigsResult(math.inf, complex(1.0), ev, solver)
    lam2 = ev[1]
    gap = 1.0 - lam2.real
    mfpt = 1.0 / gap if gap > 0 else math.inf
    return EigsResult(mfpt, complex(lam2), ev, solver)


def mfpt_eigs(T_d, choice, slope_probs, **kwargs) -> EigsResult:
    """The paper's Estimation_2, ``1 / (1 - lambda_2)`` of the full T_s (eq. 24).

    Parameters as :func:`mfpt_exact`; keyword arguments go to :func:`mfpt_eigs_matrix`.
    Accurate only while ``Psi * 1e-16`` is small (module docstring); :func:`mfpt_exact` is the
    reference.
    """
    return mfpt_eigs_matrix(transition_matrix(T_d, choice, slope_probs), **kwargs)


# --------------------------------------------------------------------------------------------
# (c) the paper's Estimation_1: Monte Carlo on the chain
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class MonteCarloResult:
    """Result of :func:`mfpt_monte_carlo`.

    Attributes
    ----------
    mean, std : float
        Mean and standard deviation (ddof=1) of the steps to failure, failing step included.
        Censored walkers count as ``max_steps`` (so ``mean`` is then a lower bound).
    n_walkers, n_censored : int
        Walkers simulated and walkers still alive after ``max_steps`` steps.
    max_steps : int
        Step cap.
    steps : ndarray of int64, shape (n_walkers,)
        Steps of every walker (``max_steps`` for censored ones).
    """

    mean: float
    std: float
    n_walkers: int
    n_censored: int
    max_steps: int
    steps: np.ndarray

    @property
    def stderr(self) -> float:
        """Standard error of ``mean``."""
        return self.std / math.sqrt(self.n_walkers) if self.n_walkers > 1 else math.nan


def mfpt_monte_carlo(T_d, choice, slope_probs, *, n_walkers: int = 10000, rng=None, start="phi",
                     max_steps: int = 1_000_000, phi: np.ndarray | None = None) -> MonteCarloResult:
    """Estimation_1: walk ``n_walkers`` independent walkers on the chain until they fail.

    Every step each live walker draws a slope index from ``slope_probs`` (inverse CDF of a uniform
    from ``rng``), picks its controller from the policy (a second uniform for a stochastic policy)
    and moves to ``T_d[state, slope, controller - 1]``. All walkers advance together (vectorised).

    Parameters
    ----------
    T_d, choice, slope_probs
        As :func:`mfpt_exact`.
    n_walkers : int
        Number of walkers.
    rng : numpy.random.Generator or int or None
        Random generator or seed (None = fresh entropy; pass a seed for reproducible results).
    start : "phi" or int or array_like
        Start: ``"phi"`` draws start states from the quasi-stationary distribution (then the mean
        estimates the exact MFPT); an int starts every walker in that mesh state; an int array of
        shape (n_walkers,) gives each walker's state; a float array of shape (N,) is a start
        distribution.
    max_steps : int
        Step cap; walkers alive after it are censored.
    phi : ndarray, optional
        Precomputed quasi-stationary distribution for ``start="phi"``.

    Returns
    -------
    MonteCarloResult
    """
    T = validate_transition_map(T_d)
    n = T.shape[0]
    c, stochastic = validate_choice(choice, n)
    p = validate_slope_probs(slope_probs)
    if n_walkers < 1:
        raise ValueError("n_walkers must be >= 1")
    if max_steps < 1:
        raise ValueError("max_steps must be >= 1")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    if isinstance(start, str):
        if start != "phi":
            raise ValueError(f"unknown start {start!r}")
        if phi is None:
            phi = mfpt_exact(T, c, p).phi
        state = _draw(rng, phi, n_walkers)
    elif np.ndim(start) == 0:
        s0 = int(start)
        if not 0 <= s0 < n:
            raise ValueError(f"start state {s0} is outside [0, {n})")
        state = np.full(n_walkers, s0, dtype=np.int64)
    else:
        a = np.asarray(start)
        if np.issubdtype(a.dtype, np.integer) and a.shape == (n_walkers,):
            if a.min() < 0 or a.max() >= n:
                raise ValueError("start states must lie in [0, N)")
            state = a.astype(np.int64)
        elif np.issubdtype(a.dtype, np.floating) and a.shape == (n,):
            if not np.all(np.isfinite(a)) or a.min() < 0 or a.sum() <= 0:
                raise ValueError("a start distribution must be non-negative with a positive sum")
            state = _draw(rng, a, n_walkers)
        else:
            raise ValueError("start must be 'phi', a state index, n_walkers indices or a distribution over N states")
    cdf = np.cumsum(p)
    cdf /= cdf[-1]
    Tflat = T.reshape(-1)
    steps = np.zeros(n_walkers, dtype=np.int64)
    alive_idx = np.arange(n_walkers)
    cur = state
    for t in range(1, max_steps + 1):
        j = np.searchsorted(cdf, rng.random(cur.size), side="right")
        np.minimum(j, N_SLOPES - 1, out=j)
        if stochastic:
            z = (rng.random(cur.size) < c[cur, j]).astype(np.int64)
        else:
            z = (c[cur, j] == 2).astype(np.int64)
        cur = Tflat[(cur * N_SLOPES + j) * 2 + z].astype(np.int64)
        dead = cur == n
        if dead.any():
            steps[alive_idx[dead]] = t
            keep = ~dead
            alive_idx = alive_idx[keep]
            cur = cur[keep]
            if cur.size == 0:
                break
    n_cens = int(alive_idx.size)
    steps[alive_idx] = max_steps
    mean = float(steps.mean())
    std = float(steps.std(ddof=1)) if n_walkers > 1 else 0.0
    return MonteCarloResult(mean, std, n_walkers, n_cens, max_steps, steps)


def _draw(rng, dist, k) -> np.ndarray:
    cdf = np.cumsum(np.asarray(dist, dtype=np.float64))
    cdf /= cdf[-1]
    idx = np.searchsorted(cdf, rng.random(k), side="right")
    return np.minimum(idx, cdf.size - 1).astype(np.int64)


# --------------------------------------------------------------------------------------------
# per-state mean passage times (eq. 22)
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class PassageTimes:
    """Result of :func:`passage_times`.

    Attributes
    ----------
    psi : ndarray, shape (N,)
        Mean passage time to failure from every state [steps, failing step included]; ``inf`` for
        states from which the chain can avoid failure forever with positive probability.
    mfpt : MFPTResult
        The quasi-stationary result of the finite part (``sum(phi * psi) == mfpt.mfpt``).
    sweeps : int
        Sweeps of the correction iteration.
    converged : bool
    method : str
        ``"deflated"`` or ``"fixed_point"``.
    """

    psi: np.ndarray
    mfpt: MFPTResult
    sweeps: int
    converged: bool
    method: str


def passage_times(T_d, choice, slope_probs, *, rtol: float = 1e-11, max_sweeps: int = 20000) -> PassageTimes:
    """Per-state mean passage time vector psi of eq. 22, ``(I - Q) psi = 1``, by sparse iteration.

    A plain fixed-point iteration ``psi <- 1 + Q psi`` converges like ``lambda**n`` - hopeless when
    Psi ~ 1e13 - and ``I - Q`` is as ill conditioned. The solver therefore deflates the dominant
    mode: with ``phi`` (left) and ``r`` (right) Perron vectors of ``Q``,

        psi = Psi * r / (phi . r) + y,   y = sum_n Q^n (1 - r / (phi . r)),

    where ``y`` lies in the complementary invariant subspace and its series converges at the rate of
    the *second* eigenvalue of Q (the mixing rate of the mesh), not at ``lambda``. Each sweep
    projects ``y`` onto ``phi . y = 0``. Chains with ``lambda <= 0.5`` use the plain iteration.
    Cost: a few hundred sparse products for a well-mixing mesh.

    Parameters
    ----------
    T_d, choice, slope_probs
        As :func:`mfpt_exact`.
    rtol : float
        Stop when the geometric bound of the remaining change of ``y`` (or psi) is below
        ``rtol * max(psi)``.
    max_sweeps : int
        Sweep limit of each iteration (Perron vector, correction).

    Returns
    -------
    PassageTimes
    """
    ch = transient_chain(T_d, choice, slope_probs)
    return _passage_times_chain(ch, rtol=rtol, max_sweeps=max_sweeps)


def _passage_times_chain(ch: TransientChain, *, rtol: float, max_sweeps: int) -> PassageTimes:
    """Per-state mean passage times (eq. 22) of a transient chain; see :func:`passage_times`."""
    n = ch.n_states
    Q = ch.Q
    graph = _predecessor_graph(Q)
    reach = _reaches(graph, ch.p_fail > 0)
    psi = np.full(n, math.inf)
    # states that can reach a failure-free closed set (the states that cannot reach failure) have
    # infinite passage time
    finite = ~_reaches(graph, ~reach) if not reach.all() else np.ones(n, dtype=bool)
    idx = np.flatnonzero(finite)
    if idx.size == 0:
        res = MFPTResult(math.inf, 0.0, 1.0, np.full(n, 1.0 / n), 0, True, 0.0, math.nan, "no_failure_reachable")
        return PassageTimes(psi, res, 0, True, "none")
    Qs = sp.csr_matrix(Q)[idx][:, idx] if idx.size < n else sp.csr_matrix(Q)
    ps = ch.p_fail[idx]
    qs = quasi_stationary(Qs, ps, check_reachability=False)
    if qs.lam <= 0.5 or qs.reason == "nilpotent":
        method = "fixed_point"
        sol, sweeps, converged = _psi_fixed_point(Qs, rtol, max_sweeps)
    else:
        method = "deflated"
        sol, sweeps, converged = _psi_deflated(Qs, qs, rtol, max_sweeps)
    if not converged:
        warnings.warn("passage_times did not converge; psi is approximate", RuntimeWarning, stacklevel=3)
    psi[idx] = sol
    return PassageTimes(psi, qs, sweeps, converged, method)


def _geometric_tail_small(it: int, d: float, d_prev: float, tol: float) -> bool:
    """The stopping rule of the passage-time iterations.

    ``d`` is the largest change of sweep ``it`` (1-based) and ``d_prev`` that of the sweep before
    (NaN for none). With the contraction rate ``r = min(d / d_prev, 0.99)`` (0.99 if unknown), the
    remaining change of a geometric series is at most ``d / (1 - r)``: stop when that is
    ``<= tol`` (from the third sweep on), or when ``d == 0``.
    """
    rate = min(d / d_prev, 0.99) if d_prev > 0 else 0.99
    return d == 0.0 or (it >= 3 and d / (1.0 - rate) <= tol)


def _iterate(sweep: Callable[[], float], tol: Callable[[], float], max_sweeps: int) -> tuple[int, bool]:
    """Run ``sweep()`` (returns the sweep's largest change) until :func:`_geometric_tail_small`
    with tolerance ``tol()`` holds; returns (sweeps, converged)."""
    d_prev = math.nan
    for it in range(1, max_sweeps + 1):
        d = sweep()
        if _geometric_tail_small(it, d, d_prev, tol()):
            return it, True
        d_prev = d
    return max_sweeps, False


def _psi_fixed_point(Qs, rtol: float, max_sweeps: int):
    """psi <- 1 + Q psi from psi = 1 (chains with lambda <= 1/2); returns (psi, sweeps, converged)."""
    x = np.ones(Qs.shape[0])

    def sweep():
        nonlocal x
        xn = 1.0 + Qs @ x
        d = float(np.abs(xn - x).max())
        x = xn
        return d

    sweeps, converged = _iterate(sweep, lambda: rtol * float(x.max()), max_sweeps)
    return x, sweeps, converged


def _psi_deflated(Qs, qs: MFPTResult, rtol: float, max_sweeps: int):
    """psi = Psi u + y with the dominant mode deflated (:func:`passage_times`); returns
    (psi, sweeps, converged)."""
    phi = qs.phi
    r = np.ones(Qs.shape[0])               # right Perron vector by power iteration

    def perron_sweep():
        nonlocal r
        rn = Qs @ r
        rn /= rn.max()
        d = float(np.abs(rn - r).max())
        r = rn
        return d

    sweeps_r, conv_r = _iterate(perron_sweep, lambda: rtol, max_sweeps)
    u = r / _dot(phi, r)                   # phi . u = 1
    b = np.ones(Qs.shape[0]) - u           # phi . b = 0
    y = b.copy()
    term = b.copy()
    scale = qs.mfpt * float(u.max())

    def correction_sweep():
        nonlocal term
        term = Qs @ term
        term -= u * _dot(phi, term)
        y[:] += term
        return float(np.abs(term).max())

    sweeps_y, conv_y = _iterate(correction_sweep, lambda: rtol * scale, max_sweeps)
    return qs.mfpt * u + y, sweeps_r + sweeps_y, conv_r and conv_y


# --------------------------------------------------------------------------------------------
# many terrain means
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class MFPTCurve:
    """MFPT of a policy (or of one policy per mean) over terrain means.

    Attributes
    ----------
    means_deg : ndarray (M,)
        Terrain means [deg].
    sigma_deg : float
        Terrain standard deviation [deg].
    mfpt, one_minus_lambda : ndarray (M,)
        Exact MFPT [steps] and per-step failure probability under phi.
    sweeps : ndarray of int (M,)
    converged : ndarray of bool (M,)
    """

    means_deg: np.ndarray
    sigma_deg: float
    mfpt: np.ndarray
    one_minus_lambda: np.ndarray
    sweeps: np.ndarray
    converged: np.ndarray


def mfpt_over_means(T_d, choice, means_deg=None, sigma_deg: float = 1.0, method: str = "pdf", *,
                    warm_start: bool = True, block: bool = True, rtol: float = 1e-12, phi_tol: float = 1e-10,
                    max_sweeps: int = 5000) -> MFPTCurve:
    """Exact MFPT for many terrain means N(mean, sigma^2) (Figures 4-7).

    Parameters
    ----------
    T_d : array_like of int, shape (N, 81, 2)
        Deterministic transition map.
    choice : array_like (N, 81), or sequence of M such tables, or callable
        One policy for every mean (the chain pattern and the reachability test are then built
        once), a policy per mean, or a function ``choice(mean_deg) -> table``.
    means_deg : array_like (M,), optional
        Terrain means [deg]; default ``terrain.MEANS_DEG``.
    sigma_deg : float
        Standard deviation [deg].
    method : {"pdf", "cdf"}
        Discretisation of the normal onto S (:func:`metastable.terrain.slope_probabilities`).
    warm_start : bool
        Start each power iteration from the previous mean's phi (plus 1e-6 of the uniform vector,
        so that no state is excluded). The fixed point does not depend on the start.
    block : bool
        For one policy for every mean: iterate all means side by side, one pass over the chain
        pattern per sweep serving every mean (:func:`_mfpt_block`), each mean from the uniform start
        and with its own stopping rule (``warm_start`` then does not apply). The MFPTs agree with
        the mean-by-mean iteration to the tolerances (~1e-12 relative); ``False`` gives the
        mean-by-mean iteration.
    rtol, phi_tol, max_sweeps
        See :func:`quasi_stationary`.

    Returns
    -------
    MFPTCurve
    """
    T = validate_transition_map(T_d)
    n = T.shape[0]
    means = np.asarray(terrain.MEANS_DEG if means_deg is None else means_deg, dtype=np.float64).reshape(-1)
    m = means.size
    if callable(choice):
        policy_for = lambda k, mu: choice(float(mu))
        fixed = False
    else:
        arr = None if isinstance(choice, (list, tuple)) else np.asarray(choice)
        if arr is not None and arr.ndim == 2:
            fixed = True
            c, stochastic = validate_choice(arr, n)
            pattern = _Pattern(T, c, stochastic)
        else:
            seq = list(choice) if arr is None else list(arr)
            if len(seq) != m:
                raise ValueError(f"got {len(seq)} policies for {m} means")
            fixed = False
            policy_for = lambda k, mu: seq[k]
    out = np.empty(m)
    eps = np.empty(m)
    sweeps = np.zeros(m, dtype=np.int64)
    conv = np.zeros(m, dtype=bool)
    if fixed and block:
        probs = [terrain.slope_probabilities(float(mu), sigma_deg, method) for mu in means]
        for k, res in enumerate(_mfpt_block(pattern, probs, rtol, phi_tol, max_sweeps)):
            out[k], eps[k], sweeps[k], conv[k] = res.mfpt, res.one_minus_lambda, res.sweeps, res.converged
        return MFPTCurve(means, float(sigma_deg), out, eps, sweeps, conv)
    phi_prev = None
    for k, mu in enumerate(means):
        p = terrain.slope_probabilities(float(mu), sigma_deg, method)
        if fixed:
            pat = pattern
        else:
            c, stochastic = validate_choice(policy_for(k, mu), n)
            pat = _Pattern(T, c, stochastic)
        phi0 = None
        if warm_start and phi_prev is not None:
            phi0 = phi_prev + 1e-6 / n
        res = _mfpt_pattern(pat, p, phi0, rtol, phi_tol, max_sweeps)
        out[k], eps[k], sweeps[k], conv[k] = res.mfpt, res.one_minus_lambda, res.sweeps, res.converged
        if res.reason in ("converged", "max_sweeps"):
            phi_prev = res.phi
    return MFPTCurve(means, float(sigma_deg), out, eps, sweeps, conv)
