"""The switching policies of the paper (Section V) as choice tables.

Every policy is a table ``choice`` int8 ``(N, 81)`` with values in {1, 2}: the controller used in
mesh state ``i`` when the coming slope is ``S[j]`` (``metastable.terrain.SLOPES_DEG``).

=====================  ======================================================  =====================
policy                 rule                                                    function
=====================  ======================================================  =====================
zeta_1, zeta_2         one controller always (eq. 26)                          :func:`fixed_policy`
zeta_s(gamma*)         zeta_1 if gamma < gamma*, else zeta_2 (eq. 28)          :func:`simple_policy`
zeta_s_mu              zeta_s(gamma*) with gamma* maximising the MFPT of each  :func:`threshold_search`
                       terrain mean (eq. 30)
zeta_a(gamma*)         zeta_s(gamma*), but the other controller where the      :func:`avoid_policy`
                       chosen one fails at once (eq. 31)
zeta_a_mu              zeta_a(gamma*) with the best gamma* per mean (eq. 33)   :func:`threshold_search`
zeta_o_mu              value iteration for each mean (eqs. 35-36)              :func:`value_iteration`
zeta_o(0)              zeta_o_mu of mean 0 used for every mean                 :func:`optimal_policy`
suggested (eq. 37)     zeta_o_mu of the mean where its MFPT peaks              :func:`suggested_policy`
MFPT-optimal           the undiscounted optimum (alpha -> 1 of eq. 36): most   :func:`mfpt_optimal_policy`
                       expected steps to failure from every mesh state
                       (beyond the paper, issue G part 3)
=====================  ======================================================  =====================

Thresholds gamma* are in degrees (like the paper and ``SLOPES_DEG``); the comparison
``S[j] < gamma*`` is made in degrees, where the slope grid is exact.

Ties
----
Whenever two controllers are equally good (equal values in value iteration, both next states
identical or both failing) controller 1 is chosen. Among thresholds with equal MFPT the *largest*
(the one using controller 1 on most slopes) is chosen. Both rules are deterministic.

Value iteration (eq. 36 as corrected in SPEC.md section 8)
----------------------------------------------------------
``v_i[0] = 1`` for mesh states, ``v_failure = 0`` always, and

    v_i[n+1] = 1 + alpha * sum_j Pr(gamma_j) * max_k v[T_d[i, j, k]],

with ``alpha = 0.95``. :func:`value_iteration` finds its fixed point with one of two solvers:

*Policy iteration* (``solver="policy"``, the default): evaluate a policy exactly (the linear
system ``(I - alpha Q_pi) v = 1``, by GMRES), improve it greedily (ties -> controller 1), repeat
until one Bellman sweep certifies ``alpha / (1 - alpha) * max_i |(T v)_i - v_i| <= value_tol`` (the
same contraction bound as below). Every mean starts from the solution of the previous one.
Returned: ``T v`` and the greedy policy of ``v``.

*Value iteration proper* (``solver="sweeps"``). The greedy policy of sweep n,
``pi_n[i, j] = argmax_k v[n-1][T_d[i, j, k]]`` (ties -> controller 1), is recorded at the *check
sweeps* n = ``check_every`` (default 10), ``2 check_every``, ... and ``max_sweeps``, and compared
with the previous record (``pi_0`` := controller 1 everywhere). *Stopping rule* (per terrain
mean): stop at a check sweep n if

* ``pi`` last changed at a check sweep ``<= n - patience`` (so it was identical at every check in
  ``[n - patience, n]``; default ``patience`` = 50 sweeps), **and**
* ``alpha / (1 - alpha) * max_i |v_i[n] - v_i[n-1]| <= value_tol`` (the contraction bound on the
  distance of ``v[n]`` from the fixed point; default 1e-10 steps),

otherwise stop after ``max_sweeps`` (default 1000, the paper's count). The returned policy is
``pi_n`` and the returned values ``v[n]``. With ``check_every = 1`` the policy is compared at every
sweep. From ``v[0] = 1`` the bound needs roughly 500 sweeps at the default tolerance; after 1000
sweeps (the paper) ``v`` equals the fixed point to double precision, and with the default
tolerance a greedy choice can only differ from the fixed point's where the two controllers'
values differ by less than ~1e-10 steps. ``VI_SLOTS`` (16) means iterate side by side in one
pass over a compacted ``T_d`` that leaves out the (state, slope) pairs where both controllers
fail (numba ``prange`` over states, float64, vectorised over the means); a mean that stops hands
its slot to the next pending mean. Each mean's arithmetic is independent of the others and is
the same, in the same order, as in the previous implementation (8 means per pass over the full
``T_d``, kept as the test oracle ``_value_iteration_slots``), so the results are bitwise the same
as its and do not depend on this scheduling. States may be relabelled internally for memory
locality (reverse Cuthill-McKee), which does not change a single bit of the result.

Both solvers therefore return the same policy except at near ties (the two controllers' values
within ~value_tol), and values within ~value_tol of each other; on the committed default mesh
the 65 policies of M are identical (tests/test_policies_solvers.py).

Note (SPEC.md section 8): with alpha = 0.95 value iteration maximises a discounted survival over
roughly 20 steps, not the MFPT itself.
"""

from __future__ import annotations

import collections
import dataclasses
import math

import numba as nb
import numpy as np

from metastable import terrain
from metastable.analysis import markov

N_SLOPES = terrain.N_SLOPES
DEFAULT_THRESHOLDS_DEG = np.round(np.append(terrain.SLOPES_DEG, terrain.SLOPE_MAX_DEG + terrain.SLOPE_STEP_DEG), 10)
"""Default candidate thresholds gamma* [deg]: every slope of S and one above it, so that the
search includes zeta_2 (gamma* = -10) and zeta_1 (gamma* = 10.25) themselves."""

__all__ = [
    "DEFAULT_THRESHOLDS_DEG", "fixed_policy", "simple_policy", "avoid_policy", "ThresholdSearch",
    "threshold_search", "ValueIterationResult", "value_iteration", "optimal_policy",
    "OptimalCurve", "optimal_policies", "suggested_policy", "MFPTOptimal", "mfpt_optimal_policy",
]


# --------------------------------------------------------------------------------------------
# fixed, simple and avoid-failure policies
# --------------------------------------------------------------------------------------------

def fixed_policy(n_states: int, controller: int) -> np.ndarray:
    """zeta_1 or zeta_2 (eq. 26): the same controller everywhere; int8 (N, 81)."""
    if controller not in (1, 2):
        raise ValueError(f"controller must be 1 or 2, got {controller!r}")
    if n_states < 1:
        raise ValueError("n_states must be >= 1")
    return np.full((n_states, N_SLOPES), controller, dtype=np.int8)


def _threshold_row(threshold_deg: float) -> np.ndarray:
    t = float(threshold_deg)
    if not math.isfinite(t):
        raise ValueError(f"threshold must be finite, got {threshold_deg!r} deg")
    return np.where(terrain.SLOPES_DEG < t, 1, 2).astype(np.int8)


def simple_policy(n_states: int, threshold_deg: float) -> np.ndarray:
    """zeta_s(gamma*) of eq. 28: controller 1 if the coming slope gamma < gamma*, else 2.

    Parameters
    ----------
    n_states : int
        Mesh size N.
    threshold_deg : float
        gamma* [deg]. ``-10`` gives zeta_2 everywhere, anything above 10 gives zeta_1.

    Returns
    -------
    ndarray of int8, shape (N, 81)
    """
    if n_states < 1:
        raise ValueError("n_states must be >= 1")
    return np.ascontiguousarray(np.broadcast_to(_threshold_row(threshold_deg), (n_states, N_SLOPES)))


def avoid_policy(T_d, threshold_deg: float) -> np.ndarray:
    """zeta_a(gamma*) of eq. 31: zeta_s(gamma*) unless its controller fails at once, then the other.

    Immediate failure is read from the transition map: ``T_d[i, j, k - 1] == N``. Where both
    controllers fail, eq. 31 taken literally picks the other controller; it makes no difference
    to the chain (both entries are the failure state).

    Parameters
    ----------
    T_d : array_like of int, shape (N, 81, 2)
        Deterministic transition map, failure index N.
    threshold_deg : float
        gamma* [deg].

    Returns
    -------
    ndarray of int8, shape (N, 81)
    """
    T = markov.validate_transition_map(T_d)
    n = T.shape[0]
    base = np.broadcast_to(_threshold_row(threshold_deg), (n, N_SLOPES))
    base_fails = np.where(base == 1, T[:, :, 0], T[:, :, 1]) == n
    return np.where(base_fails, 3 - base, base).astype(np.int8)


@dataclasses.dataclass
class ThresholdSearch:
    """Result of :func:`threshold_search` (zeta_s_mu or zeta_a_mu).

    Attributes
    ----------
    kind : {"simple", "avoid"}
    thresholds_deg : ndarray (K,)
        Candidate gamma* [deg].
    means_deg : ndarray (M,)
        Terrain means [deg].
    sigma_deg : float
    mfpt : ndarray (K, M)
        Exact MFPT of every candidate at every mean [steps].
    best_threshold_deg : ndarray (M,)
        gamma* maximising the MFPT at each mean (ties -> largest gamma*).
    best_mfpt : ndarray (M,)
        The MFPT of zeta_s_mu / zeta_a_mu at each mean.
    """

    kind: str
    thresholds_deg: np.ndarray
    means_deg: np.ndarray
    sigma_deg: float
    mfpt: np.ndarray
    best_threshold_deg: np.ndarray
    best_mfpt: np.ndarray

    def policy(self, T_d, mean_deg: float) -> np.ndarray:
        """The choice table of this search at one of its means."""
        k = _mean_index(self.means_deg, mean_deg)
        thr = float(self.best_threshold_deg[k])
        T = markov.validate_transition_map(T_d)
        return simple_policy(T.shape[0], thr) if self.kind == "simple" else avoid_policy(T, thr)


def _mean_index(means, mean_deg) -> int:
    means = np.asarray(means)
    k = int(np.argmin(np.abs(means - float(mean_deg))))
    if abs(means[k] - float(mean_deg)) > 1e-9:
        raise ValueError(f"mean {mean_deg} deg is not one of the computed means")
    return k


def threshold_search(T_d, kind: str = "simple", means_deg=None, sigma_deg: float = 1.0,
                     thresholds_deg=None, method: str = "pdf", *, progress: bool = False,
                     **mfpt_kwargs) -> ThresholdSearch:
    """zeta_s_mu (eq. 30) or zeta_a_mu (eq. 33): the best threshold gamma* for every terrain mean.

    For every candidate gamma* the policy is fixed, so its MFPT over all means is one call of
    :func:`metastable.analysis.markov.mfpt_over_means` (chain pattern built once, phi warm-started).

    Parameters
    ----------
    T_d : array_like of int, shape (N, 81, 2)
        Deterministic transition map.
    kind : {"simple", "avoid"}
        zeta_s(gamma*) or zeta_a(gamma*) candidates.
    means_deg : array_like (M,), optional
        Terrain means [deg]; default ``terrain.MEANS_DEG``.
    sigma_deg : float
        Terrain standard deviation [deg].
    thresholds_deg : array_like (K,), optional
        Candidate gamma* [deg]; default :data:`DEFAULT_THRESHOLDS_DEG` (82 values).
    method : {"pdf", "cdf"}
        Discretisation of the slope distribution.
    progress : bool
        Show a tqdm bar (stderr) over the candidates.
    **mfpt_kwargs
        Passed to :func:`metastable.analysis.markov.mfpt_over_means`.

    Returns
    -------
    ThresholdSearch

    Notes
    -----
    Cost: K x M exact MFPT evaluations (82 x 65 = 5330 at the defaults; ~0.3-1 s each at
    N = 139k on this machine), so pass a coarser ``thresholds_deg`` for a quick look.
    """
    if kind not in ("simple", "avoid"):
        raise ValueError(f"kind must be 'simple' or 'avoid', got {kind!r}")
    T = markov.validate_transition_map(T_d)
    n = T.shape[0]
    means = np.asarray(terrain.MEANS_DEG if means_deg is None else means_deg, dtype=np.float64).reshape(-1)
    thr = np.asarray(DEFAULT_THRESHOLDS_DEG if thresholds_deg is None else thresholds_deg,
                     dtype=np.float64).reshape(-1)
    if thr.size == 0:
        raise ValueError("thresholds_deg must not be empty")
    table = np.empty((thr.size, means.size))
    it = range(thr.size)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"zeta_{kind[0]}(gamma*)", unit="gamma*")
    for k in it:
        c = simple_policy(n, thr[k]) if kind == "simple" else avoid_policy(T, thr[k])
        table[k] = markov.mfpt_over_means(T, c, means, sigma_deg, method, **mfpt_kwargs).mfpt
    # argmax with ties -> largest threshold: search the reversed candidate list (thresholds sorted)
    order = np.argsort(thr, kind="stable")[::-1]
    best_in_order = np.argmax(table[order], axis=0)
    best = order[best_in_order]
    return ThresholdSearch(kind, thr, means, float(sigma_deg), table, thr[best],
                           table[best, np.arange(means.size)])


# --------------------------------------------------------------------------------------------
# value iteration (optimal policies, eqs. 35-36)
# --------------------------------------------------------------------------------------------
#
# Layout: the validated problem (:class:`_VIProblem`), the stopping rule as pure functions
# (:func:`_check_sweeps`, :func:`_stopping_rule`), the per-mean outputs (:class:`_VIOutputs`), then
# the implementation (numba kernels over a compacted T_d and :class:`_Columns`, the means that
# iterate side by side) and :func:`value_iteration` on top. At the end the previous implementation,
# kept as the test oracle (:func:`_value_iteration_slots`).


@dataclasses.dataclass
class ValueIterationResult:
    """Result of :func:`value_iteration` for one or more terrain means.

    Attributes
    ----------
    means_deg : ndarray (M,) or None
        Terrain means [deg] when built from means (None for explicit slope distributions).
    values : ndarray (M, N)
        Final values v[n] of the mesh states [discounted steps].
    sweeps : ndarray of int (M,)
        Sweeps performed.
    stopped_early : ndarray of bool (M,)
        True if the stopping rule fired before ``max_sweeps``.
    policy_stable_sweeps : ndarray of int (M,)
        Sweeps since the greedy policy was last seen to change, at the end.
    value_bound : ndarray (M,)
        ``alpha / (1 - alpha) * max|v[n] - v[n-1]|`` at the end [steps].
    alpha, value_tol : float
    patience, check_every, max_sweeps, n_states : int
    """

    means_deg: np.ndarray | None
    values: np.ndarray
    sweeps: np.ndarray
    stopped_early: np.ndarray
    policy_stable_sweeps: np.ndarray
    value_bound: np.ndarray
    alpha: float
    value_tol: float
    patience: int
    check_every: int
    max_sweeps: int
    n_states: int
    _packed: list = dataclasses.field(repr=False, default_factory=list)

    def __len__(self) -> int:
        return self.values.shape[0]

    def choice(self, k: int = 0) -> np.ndarray:
        """Greedy policy of the k-th mean (int8 (N, 81) in {1, 2}); stored bit-packed."""
        bits = np.unpackbits(self._packed[k], count=self.n_states * N_SLOPES)
        return (bits.reshape(self.n_states, N_SLOPES) + 1).astype(np.int8)

    def choice_for_mean(self, mean_deg: float) -> np.ndarray:
        """Greedy policy of the mean ``mean_deg`` [deg] (one of ``means_deg``), int8 (N, 81)."""
        if self.means_deg is None:
            raise ValueError("this result was computed for explicit slope distributions")
        return self.choice(_mean_index(self.means_deg, mean_deg))


def _locality_order(T: np.ndarray) -> np.ndarray:
    """Reverse Cuthill-McKee order of the (symmetrised) transition graph, for cache locality.

    Returns int64 (N,): new position -> old state.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    n = T.shape[0]
    dst = T.reshape(n, -1)
    ok = dst < n
    rows = np.broadcast_to(np.arange(n, dtype=np.int32)[:, None], dst.shape)[ok]
    A = sp.csr_matrix((np.ones(rows.size, np.int8), (rows, dst[ok])), shape=(n, n))
    A = (A + A.T).tocsr()
    return reverse_cuthill_mckee(A, symmetric_mode=True).astype(np.int64)


def _relabel(T: np.ndarray, order: np.ndarray) -> np.ndarray:
    """T_d in the labels of ``order`` (new position -> old state); failure stays N."""
    n = T.shape[0]
    inv = np.empty(n, np.int64)
    inv[order] = np.arange(n)
    Tw = T[order]
    return np.where(Tw < n, inv[np.minimum(Tw, n - 1)], n).astype(np.int32)


def _spread(T: np.ndarray, rows: int = 20000) -> float:
    """Mean |target index - source index| over (a sample of) the non-failing transitions."""
    n = T.shape[0]
    sel = np.linspace(0, n - 1, min(n, rows)).astype(np.int64)
    t = T[sel].reshape(sel.size, -1).astype(np.int64)
    ok = t < n
    return float(np.abs(t - sel[:, None])[ok].mean()) if ok.any() else 0.0


@dataclasses.dataclass(frozen=True)
class _VIProblem:
    """Validated inputs of value iteration.

    Attributes
    ----------
    T : int32 (N, 81, 2)
        Transition map as given (failure index N).
    P : float64 (M, 81)
        Slope distribution of every mean (or explicit distribution).
    means : float64 (M,) or None
        Terrain means [deg], None for explicit distributions.
    order : int64 (N,) or None
        Internal relabelling (new position -> old state), None if the labels are kept.
    Tw : int32 (N, 81, 2)
        ``T`` in the internal labels.
    alpha : float
        Discount factor of eq. 36.
    max_sweeps, patience, check_every : int
    value_tol : float
        Tolerance of the contraction bound [steps].
    """

    T: np.ndarray
    P: np.ndarray
    means: np.ndarray | None
    order: np.ndarray | None
    Tw: np.ndarray
    alpha: float
    max_sweeps: int
    value_tol: float
    patience: int
    check_every: int

    @property
    def n(self) -> int:
        return self.T.shape[0]

    @property
    def m(self) -> int:
        return self.P.shape[0]

    @property
    def factor(self) -> float:
        """alpha / (1 - alpha): the contraction bound's factor on max|v[n] - v[n-1]|."""
        return self.alpha / (1.0 - self.alpha)


def _vi_setup(T_d, slope_probs, means_deg, sigma_deg, method, alpha, max_sweeps, value_tol, patience,
              check_every, reorder) -> _VIProblem:
    """Validate the arguments of :func:`value_iteration` (same names) into a :class:`_VIProblem`."""
    T = markov.validate_transition_map(T_d)
    n = T.shape[0]
    if not (0.0 < alpha < 1.0):
        raise ValueError(f"alpha must lie in (0, 1), got {alpha}")
    if max_sweeps < 1 or patience < 0 or value_tol < 0 or check_every < 1:
        raise ValueError("need max_sweeps >= 1, patience >= 0, value_tol >= 0, check_every >= 1")
    if slope_probs is not None:
        P = np.atleast_2d(np.asarray(slope_probs, dtype=np.float64))
        P = np.stack([markov.validate_slope_probs(row) for row in P])
        means = None
    else:
        means = np.asarray(terrain.MEANS_DEG if means_deg is None else means_deg, dtype=np.float64).reshape(-1)
        P = np.stack([terrain.slope_probabilities(float(mu), sigma_deg, method) for mu in means])
    order = None
    Tw = T
    if reorder not in (True, False, "auto"):
        raise ValueError(f"reorder must be True, False or 'auto', got {reorder!r}")
    if reorder and n > 1:
        order = _locality_order(T)                 # new position -> old state
        Tw = _relabel(T, order)
        if reorder == "auto" and _spread(Tw) >= _spread(T):
            order, Tw = None, T
    return _VIProblem(T, P, means, order, Tw, float(alpha), int(max_sweeps), float(value_tol), int(patience),
                      int(check_every))


def _check_sweeps(local: np.ndarray, check_every: int, max_sweeps: int) -> np.ndarray:
    """Which columns record the greedy policy at their sweep ``local`` (bool, like ``local``).

    The check sweeps of the stopping rule are n = check_every, 2 check_every, ... and max_sweeps.
    """
    return (local % check_every == 0) | (local == max_sweeps)


def _stopping_rule(local, last_change, diff, prob: _VIProblem) -> tuple[np.ndarray, np.ndarray]:
    """The stopping rule of eq. 36 (module docstring) at a check sweep, per column.

    Parameters
    ----------
    local : int (K,)
        Sweep n of each column.
    last_change : int (K,)
        Check sweep at which the column's greedy policy last changed (0 = never).
    diff : float (K,)
        max_i |v_i[n] - v_i[n-1]| of each column [steps].
    prob : _VIProblem

    Returns
    -------
    stop : bool (K,)
        The rule fired: policy unchanged for ``patience`` sweeps and
        ``alpha / (1 - alpha) * diff <= value_tol``.
    done : bool (K,)
        ``stop`` or the sweep limit reached.
    """
    stop = ((prob.value_tol > 0) & (local - last_change >= prob.patience)
            & (prob.factor * diff <= prob.value_tol))
    return stop, stop | (local >= prob.max_sweeps)


class _VIOutputs:
    """Per-mean results of value iteration as the means finish, in the caller's state labels."""

    def __init__(self, prob: _VIProblem, progress: bool):
        m, n = prob.m, prob.n
        self.prob = prob
        self.values = np.empty((m, n))
        self.sweeps = np.zeros(m, dtype=np.int64)
        self.early = np.zeros(m, dtype=bool)
        self.stable = np.zeros(m, dtype=np.int64)
        self.bound = np.zeros(m)
        self.packed: list = [None] * m
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=m, desc="value iteration", unit="mean")

    def store(self, k: int, v: np.ndarray, greedy2: np.ndarray, sweeps: int, early: bool, stable: int):
        """Record mean k: values v (N,) and greedy bits (uint8 (N, 81), 1 = controller 2), in the
        internal labels; sweeps done, whether the rule fired early, sweeps since the last change."""
        order = self.prob.order
        if order is not None:
            v_out = np.empty(self.prob.n)
            v_out[order] = v
            b_out = np.empty_like(greedy2)
            b_out[order] = greedy2
        else:
            v_out, b_out = v.copy(), greedy2
        self.values[k] = v_out
        self.sweeps[k] = sweeps
        self.early[k] = early
        self.stable[k] = stable
        self.packed[k] = np.packbits(b_out.reshape(-1))
        if self.bar is not None:
            self.bar.update(1)

    def result(self) -> ValueIterationResult:
        """The :class:`ValueIterationResult` of every mean (closes the progress bar)."""
        if self.bar is not None:
            self.bar.close()
        p = self.prob
        return ValueIterationResult(p.means, self.values, self.sweeps, self.early, self.stable, self.bound,
                                    p.alpha, p.value_tol, p.patience, p.check_every, p.max_sweeps, p.n,
                                    self.packed)


# All means in one pass over a compacted T_d (the default since issue 9). Per state i the list of
# the slopes where at least one controller survives, in slope order: (j, a, b) with a, b the next
# states of controllers 1 and 2; where one of them fails the survivor stands in for both
# (max(v_fail, v) = max(0, v) = v since every mesh value is >= 1), and ``force2`` marks the
# entries where controller 1 fails and 2 survives (the greedy choice is then 2). Slopes where both
# fail would add P * 0 = +0.0 to the sum, which leaves every bit of it unchanged, so they are
# dropped. Every value is therefore computed with the same operations in the same order as in
# :func:`_vi_sweep` (acc += P[j] * max(x, y) over the surviving j ascending, then 1 + alpha * acc):
# the result is bitwise that of :func:`_value_iteration_slots`.

SOLVERS = ("sweeps", "policy")
"""Solvers of :func:`value_iteration`: eq. 36's sweeps, or policy iteration (same optimum)."""
VI_SLOTS = 16     # means iterated side by side in one pass (a stopped mean's slot takes the next)
_VI_CHUNKS = 256   # row chunks of the parallel sweeps (each has its own scratch and partial maxima)


@nb.njit(cache=True)
def _vi_entries(T):
    """Compacted T_d: (ptr int64 (N + 1), slope uint8 (E,), a int32 (E,), b int32 (E,), force2 bool (E,)).

    Entries of state i are ``ptr[i]:ptr[i + 1]``, one per slope where a controller survives.
    """
    n = T.shape[0]
    ns = T.shape[1]
    ptr = np.zeros(n + 1, np.int64)
    for i in range(n):
        c = 0
        for j in range(ns):
            if T[i, j, 0] < n or T[i, j, 1] < n:
                c += 1
        ptr[i + 1] = ptr[i] + c
    ne = ptr[n]
    slope = np.empty(ne, np.uint8)
    ea = np.empty(ne, np.int32)
    eb = np.empty(ne, np.int32)
    force2 = np.zeros(ne, np.bool_)
    e = 0
    for i in range(n):
        for j in range(ns):
            a = T[i, j, 0]
            b = T[i, j, 1]
            if a < n or b < n:
                if a == n:
                    a = b
                    force2[e] = True
                elif b == n:
                    b = a
                slope[e] = j
                ea[e] = a
                eb[e] = b
                e += 1
    return ptr, slope, ea, eb, force2


@nb.njit(parallel=True, cache=True)
def _vi_sweep_all(ptr, slope, ea, eb, P, V, Vnew, alpha, dpart):
    """One sweep of eq. 36 for every column of V (float64 (N + 1, K), row N = failure = 0).

    P : (81, K) slope probabilities of the columns. dpart : (chunks, K) <- per chunk of rows the
    largest |Vnew - V| of each column [steps].
    """
    n = ptr.size - 1
    K = V.shape[1]
    nchunk = dpart.shape[0]
    step = (n + nchunk - 1) // nchunk
    for t in nb.prange(nchunk):
        acc = np.empty(K)
        for c in range(K):
            dpart[t, c] = 0.0
        for i in range(t * step, min(n, (t + 1) * step)):
            for c in range(K):
                acc[c] = 0.0
            for e in range(ptr[i], ptr[i + 1]):
                j = slope[e]
                a = ea[e]
                b = eb[e]
                for c in range(K):
                    acc[c] += P[j, c] * max(V[a, c], V[b, c])
            for c in range(K):
                v = 1.0 + alpha * acc[c]
                d = abs(v - V[i, c])
                if d > dpart[t, c]:
                    dpart[t, c] = d
                Vnew[i, c] = v
    for c in range(K):
        Vnew[n, c] = 0.0


@nb.njit(parallel=True, cache=True)
def _vi_sweep_all_greedy(ptr, slope, ea, eb, force2, P, V, Vnew, alpha, dpart, cols, rec, bits, cpart):
    """:func:`_vi_sweep_all` that also records the greedy choices of V (ties -> controller 1).

    cols : int64 (K,), the bit position of each column; rec : bool (K,), the columns to record.
    bits : uint8 (N, 81, W); bit p of ``bits[i, j, p >> 3]`` (p = cols[c]) is set if controller 2
    is strictly better for column c; only the bits of the recorded columns are rewritten.
    cpart : int64 (chunks, W) <- per chunk the OR of the bits that changed.
    """
    n = ptr.size - 1
    K = V.shape[1]
    ns = bits.shape[1]
    W = bits.shape[2]
    nchunk = dpart.shape[0]
    step = (n + nchunk - 1) // nchunk
    keep = np.full(W, 255, np.int64)
    for c in range(K):
        if rec[c]:
            keep[cols[c] >> 3] &= 255 - (1 << (cols[c] & 7))
    for t in nb.prange(nchunk):
        acc = np.empty(K)
        nbits = np.empty((ns, W), np.int64)
        for c in range(K):
            dpart[t, c] = 0.0
        for w in range(W):
            cpart[t, w] = 0
        for i in range(t * step, min(n, (t + 1) * step)):
            for j in range(ns):
                for w in range(W):
                    nbits[j, w] = bits[i, j, w] & keep[w]
            for c in range(K):
                acc[c] = 0.0
            for e in range(ptr[i], ptr[i + 1]):
                j = slope[e]
                a = ea[e]
                b = eb[e]
                f2 = force2[e]
                for c in range(K):
                    x = V[a, c]
                    y = V[b, c]
                    if rec[c] and (f2 or y > x):
                        nbits[j, cols[c] >> 3] |= 1 << (cols[c] & 7)
                    acc[c] += P[j, c] * max(x, y)
            for j in range(ns):
                for w in range(W):
                    old = np.int64(bits[i, j, w])
                    cpart[t, w] |= old ^ nbits[j, w]
                    bits[i, j, w] = np.uint8(nbits[j, w])
            for c in range(K):
                v = 1.0 + alpha * acc[c]
                d = abs(v - V[i, c])
                if d > dpart[t, c]:
                    dpart[t, c] = d
                Vnew[i, c] = v
    for c in range(K):
        Vnew[n, c] = 0.0


class _Columns:
    """The means that iterate side by side in :func:`value_iteration`, one column each.

    Column c holds the values ``V[:, c]`` (float64 (N + 1, K), row N = failure = 0) of the mean
    ``mean[c]`` after ``local[c]`` sweeps, its slope distribution ``P[:, c]`` and the bit position
    ``pos[c]`` of its greedy choices in ``bits`` (uint8 (N, 81, W); bit set = controller 2).
    A column whose mean finishes takes the next pending mean (:meth:`load`) or leaves (:meth:`keep`).
    """

    def __init__(self, prob: _VIProblem, width: int):
        n = prob.n
        self.prob = prob
        self.entries = _vi_entries(prob.Tw)
        self.nchunk = max(1, min(_VI_CHUNKS, n))
        self.V = np.ones((n + 1, width))
        self.V[n] = 0.0
        self.Vn = np.empty_like(self.V)
        self.P = np.empty((N_SLOPES, width))
        self.bits = np.zeros((n, N_SLOPES, (width + 7) // 8), dtype=np.uint8)     # pi_0 = controller 1
        self.pos = np.arange(width, dtype=np.int64)
        self.mean = np.full(width, -1, dtype=np.int64)
        self.local = np.zeros(width, dtype=np.int64)
        self.last_change = np.zeros(width, dtype=np.int64)
        self.dpart = np.empty((self.nchunk, width))
        self.cpart = np.zeros((self.nchunk, self.bits.shape[2]), dtype=np.int64)

    @property
    def width(self) -> int:
        return self.pos.size

    def load(self, c: int, k: int):
        """Start mean k in column c: v[0] = 1 (eq. 35), pi_0 = controller 1, no sweeps yet."""
        n = self.prob.n
        self.mean[c] = k
        self.V[:n, c] = 1.0
        self.V[n, c] = 0.0
        self.P[:, c] = self.prob.P[k]
        p = int(self.pos[c])
        self.bits[:, :, p >> 3] &= np.uint8(255 - (1 << (p & 7)))
        self.local[c] = 0
        self.last_change[c] = 0

    def sweep(self, rec: np.ndarray) -> np.ndarray:
        """One sweep of eq. 36 for every column, recording the greedy choices of the columns in
        ``rec``; returns max_i |v_i[n] - v_i[n-1]| per column [steps]."""
        ptr, slope, ea, eb, force2 = self.entries
        alpha = self.prob.alpha
        if rec.any():
            _vi_sweep_all_greedy(ptr, slope, ea, eb, force2, self.P, self.V, self.Vn, alpha, self.dpart,
                                 self.pos, rec, self.bits, self.cpart)
        else:
            _vi_sweep_all(ptr, slope, ea, eb, self.P, self.V, self.Vn, alpha, self.dpart)
        self.V, self.Vn = self.Vn, self.V
        return self.dpart.max(axis=0)

    def changed(self) -> np.ndarray:
        """bool (K,): whether a column's greedy choices changed in the last recording sweep."""
        orbits = np.bitwise_or.reduce(self.cpart, axis=0)
        return ((orbits[self.pos >> 3] >> (self.pos & 7)) & 1).astype(bool)

    def column(self, c: int) -> tuple[np.ndarray, np.ndarray]:
        """Values (N,) and greedy bits (uint8 (N, 81)) of column c, internal labels."""
        p = int(self.pos[c])
        return self.V[:self.prob.n, c], ((self.bits[:, :, p >> 3] >> (p & 7)) & 1).astype(np.uint8)

    def keep(self, live: np.ndarray):
        """Drop the columns not in ``live`` (bool (K,)) from the pass."""
        self.pos, self.mean = self.pos[live], self.mean[live]
        self.local, self.last_change = self.local[live], self.last_change[live]
        self.V = np.ascontiguousarray(self.V[:, live])
        self.Vn = np.empty_like(self.V)
        self.P = np.ascontiguousarray(self.P[:, live])
        self.dpart = np.empty((self.nchunk, self.width))


def value_iteration(T_d, slope_probs=None, *, means_deg=None, sigma_deg: float = 1.0,
                    method: str = "pdf", alpha: float = 0.95, max_sweeps: int = 1000,
                    value_tol: float = 1e-10, patience: int = 50, check_every: int = 10,
                    reorder="auto", progress: bool = False, solver: str = "policy") -> ValueIterationResult:
    """Optimal switching zeta_o_mu: the fixed point of eq. 36 (as corrected in SPEC.md section 8).

    ``v_i[0] = 1``, ``v_failure = 0``, ``v_i[n+1] = 1 + alpha sum_j Pr(gamma_j) max_k v[T_d[i, j, k]]``.

    Two solvers reach the same fixed point and certify it the same way (the contraction bound
    ``alpha / (1 - alpha) max_i |v_i[n] - v_i[n-1]| <= value_tol``):

    * ``solver="policy"`` (default): policy iteration (section comment above
      :func:`_policy_iteration`), every mean started from the previous one's solution. Returns
      ``v[n] = T v`` and the greedy policy of ``v`` once the bound holds; ``sweeps`` counts passes
      over T_d (Bellman sweeps and GMRES products), ``policy_stable_sweeps`` the passes since the
      policy last changed; ``patience`` and ``check_every`` do not apply. The policies are those
      of ``"sweeps"`` except where the two controllers' values differ by less than ~value_tol
      (near ties, where both are optimal to that accuracy); the values agree to ~value_tol. About
      5-10x faster than ``"sweeps"`` on large meshes.
    * ``solver="sweeps"``: value iteration proper, eq. 36 sweep after sweep, with the stopping
      rule below; bitwise reproducible and independent of which means are computed together.

    Stopping rule of ``"sweeps"``:
the greedy policy ``pi_n`` (the argmax used by sweep n, i.e. greedy for
    ``v[n-1]``, ties -> controller 1) is recorded at the check sweeps n = ``check_every``,
    ``2 check_every``, ... and ``max_sweeps``; ``pi_0`` is "controller 1 everywhere". Iteration stops
    at a check sweep n when ``pi`` last changed (relative to the previous check) at a check sweep
    ``<= n - patience`` and ``alpha / (1 - alpha) * max_i |v_i[n] - v_i[n-1]| <= value_tol``;
    otherwise after ``max_sweeps`` sweeps. With ``check_every = 1`` the policy is compared at every
    sweep. Returned: ``v[n]`` and ``pi_n``.

    Implementation of ``"sweeps"``: :data:`VI_SLOTS` means iterate side by side in one pass over a compacted T_d
    that leaves out the (state, slope) pairs where both controllers fail (exactly: they add +0.0
    to the sum); a mean that stops hands its slot to the next pending one. Every mean's arithmetic
    is the same as in the previous implementation (:func:`_value_iteration_slots`, 8 means per pass
    over the full T_d) in the same order, so values and policies are bitwise the same as its, and do
    not depend on which means run together.

    Parameters
    ----------
    T_d : array_like of int, shape (N, 81, 2)
        Deterministic transition map, failure index N.
    slope_probs : array_like (81,) or (M, 81), optional
        Explicit slope distributions; otherwise built from ``means_deg`` and ``sigma_deg``.
    means_deg : array_like (M,), optional
        Terrain means [deg] (default ``terrain.MEANS_DEG`` when ``slope_probs`` is None).
    sigma_deg : float
        Terrain standard deviation [deg].
    method : {"pdf", "cdf"}
        Discretisation of the normal onto S.
    alpha : float
        Discount factor, 0 < alpha < 1.
    max_sweeps : int
        Sweep limit (the paper: 1000); for ``"policy"`` the limit of passes over T_d per mean.
    value_tol : float
        Tolerance of the contraction bound [steps]; 0 disables early stopping.
    patience : int
        Sweeps over which the greedy policy must not have changed (``"sweeps"`` only).
    check_every : int
        Sweeps between two recordings of the greedy policy (``"sweeps"`` only; a recording sweep
        costs about 2.5 plain sweeps).
    reorder : bool or "auto"
        Relabel the states internally in reverse Cuthill-McKee order of the transition graph for
        memory locality; ``"auto"`` does so only if that shortens the mean index distance of the
        transitions. ``"sweeps"``: results are bitwise identical either way.
    progress : bool
        Show a tqdm bar (stderr) over the means.
    solver : {"policy", "sweeps"}
        See above.

    Returns
    -------
    ValueIterationResult
        ``result.choice(k)`` is the policy of the k-th mean; values in discounted steps.

    Notes
    -----
    Memory per slot: 16 bytes per state (two value arrays) plus 81 bits per state for the greedy
    choices, about 0.1 GB for 16 slots on 139k states.
    """
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    prob = _vi_setup(T_d, slope_probs, means_deg, sigma_deg, method, alpha, max_sweeps, value_tol, patience,
                     check_every, reorder)
    out = _VIOutputs(prob, progress)
    (_policy_iteration if solver == "policy" else _value_iteration_sweeps)(prob, out)
    return out.result()


def _value_iteration_sweeps(prob: _VIProblem, out: _VIOutputs):
    """:func:`value_iteration`'s ``solver="sweeps"``: eq. 36 sweep after sweep with its stopping
    rule, :data:`VI_SLOTS` means side by side (:class:`_Columns`); a mean that stops hands its
    column to the next pending one. Stores every mean's result in ``out``."""
    pending = collections.deque(range(prob.m))
    cols = _Columns(prob, max(1, min(prob.m, VI_SLOTS)))
    for c in range(cols.width):
        cols.load(c, pending.popleft())
    while cols.width:
        cols.local += 1
        rec = _check_sweeps(cols.local, prob.check_every, prob.max_sweeps)
        diff = cols.sweep(rec)
        out.bound[cols.mean] = prob.factor * diff
        if not rec.any():
            continue
        changed = rec & cols.changed()
        cols.last_change[changed] = cols.local[changed]
        stop, done = _stopping_rule(cols.local, cols.last_change, diff, prob)
        stop &= rec
        done &= rec
        for c in np.flatnonzero(done):
            local = int(cols.local[c])
            out.store(int(cols.mean[c]), *cols.column(c), local, bool(stop[c]) and local < prob.max_sweeps,
                      local - int(cols.last_change[c]))
            if pending:
                cols.load(c, pending.popleft())
                done[c] = False
        if done.any():
            cols.keep(~done)


# --------------------------------------------------------------------------------------------
# policy iteration: the same optimum as value iteration, in a few exact policy evaluations
# --------------------------------------------------------------------------------------------
#
# Value iteration from v = 1 needs ~500 sweeps for the contraction bound to reach 1e-10 steps
# (it converges like alpha^n whatever the chain). Policy iteration (Howard) alternates
#
#   evaluation   v_pi = (I - alpha Q_pi)^-1 1       (GMRES with iterative refinement)
#   improvement  pi <- greedy(v_pi)                  (one Bellman sweep, ties -> controller 1)
#
# until the Bellman sweep's contraction bound alpha / (1 - alpha) max|T v - v| is <= value_tol:
# the same certificate as value iteration's stopping rule, so v is within value_tol of the fixed
# point of eq. 36 and the greedy policy is value iteration's except where the two controllers'
# values differ by less than ~value_tol. GMRES needs a few tens of products with Q_pi even on a
# slowly mixing mesh (its slow modes are few), evaluations are inexact until the last ones
# (:data:`_EVAL_REDUCTION`), and every mean starts from the previous mean's solution. Each product
# and sweep is one pass over the compacted T_d of :func:`_vi_entries`, in the same internal labels
# as value iteration. Greedy choices always take a surviving controller, so the compacted entries
# (the survivor standing in for a failing controller) describe Q_pi exactly.


def _kernel_pair(fn):
    """(serial, parallel) numba compilations of ``fn`` (written with ``nb.prange``): the serial one
    serves small chains, where waking a thread pool costs more than the work."""
    return nb.njit(cache=True)(fn), nb.njit(parallel=True, cache=True)(fn)


def _bellman_greedy(ptr, slope, ea, eb, force2, p, v, alpha, out, tgt, row_gap):
    """One sweep of eq. 36 for one mean, with its greedy policy.

    v, out : float64 (N + 1,), row N = failure = 0; out <- T v [discounted steps].
    tgt : int32 (E,) <- per compacted entry, the next state under the greedy choice (controller 2
    if strictly better, ties -> 1; always a surviving controller).
    row_gap : float64 (N,) <- per state, the largest |v[b] - v[a]| [steps] among the entries whose
    next state changed, -1 if none changed.
    """
    n = ptr.size - 1
    for i in nb.prange(n):
        acc = 0.0
        g = -1.0
        for e in range(ptr[i], ptr[i + 1]):
            a = ea[e]
            b = eb[e]
            x = v[a]
            y = v[b]
            t = b if force2[e] or y > x else a
            if t != tgt[e]:
                g = max(g, abs(y - x))
                tgt[e] = t
            acc += p[slope[e]] * max(x, y)
        row_gap[i] = g
        out[i] = 1.0 + alpha * acc
    out[n] = 0.0


def _policy_residual(ptr, slope, tgt, p, v, alpha, out):
    """out <- 1 - (v - alpha Q_pi v): the residual of the policy's evaluation, with ``tgt`` the next
    state of every compacted entry under the policy (v of length N + 1, v[N] = 0)."""
    n = ptr.size - 1
    for i in nb.prange(n):
        acc = 0.0
        for e in range(ptr[i], ptr[i + 1]):
            acc += p[slope[e]] * v[tgt[e]]
        out[i] = 1.0 - (v[i] - alpha * acc)


def _policy_apply(ptr, slope, tgt, p, x, alpha, out):
    """out <- (I - alpha Q_pi) x for the policy given by ``tgt`` (x of length N + 1, x[N] = 0)."""
    n = ptr.size - 1
    for i in nb.prange(n):
        acc = 0.0
        for e in range(ptr[i], ptr[i + 1]):
            acc += p[slope[e]] * x[tgt[e]]
        out[i] = x[i] - alpha * acc


_BELLMAN = _kernel_pair(_bellman_greedy)
_RESIDUAL = _kernel_pair(_policy_residual)
_APPLY = _kernel_pair(_policy_apply)
_PARALLEL_FROM = 20000     # states from which the parallel kernels are used


class _PolicyEvaluator:
    """Solves (I - alpha Q_pi) v = 1 (the value of a policy, eq. 36 without the max) by GMRES with
    iterative refinement, over the compacted T_d; counts its passes over T_d."""

    def __init__(self, entries, alpha: float):
        self.ptr, self.slope, self.ea, self.eb, self.force2 = entries
        self.n = self.ptr.size - 1
        self.alpha = alpha
        par = self.n >= _PARALLEL_FROM
        self.bellman, self.residual, self.apply = (k[par] for k in (_BELLMAN, _RESIDUAL, _APPLY))
        self.passes = 0
        self._x = np.zeros(self.n + 1)
        self._y = np.empty(self.n)
        self._gap = np.empty(self.n)

    def sweep(self, p, v, out, tgt) -> tuple[bool, float]:
        """Bellman sweep with greedy choices (:func:`_bellman_greedy`); returns (whether a choice
        changed, the largest |v[b] - v[a]| [steps] among the changed ones)."""
        self.passes += 1
        self.bellman(self.ptr, self.slope, self.ea, self.eb, self.force2, p, v, self.alpha, out, tgt, self._gap)
        g = float(self._gap.max()) if self.n else -1.0
        return g >= 0.0, g

    def solve(self, p, tgt, v, tol: float, max_passes: int, reduction: float = 0.0) -> float:
        """Improve ``v`` (float64 (N + 1,), v[N] = 0) in place towards the value of the policy ``tgt`` until
        max |residual| <= max(tol, reduction * its initial value) [steps] or ``max_passes`` passes;
        returns the final max |residual|.

        Iterative refinement: the residual r = 1 - (I - alpha Q_pi) v is computed directly and the
        correction solved by :func:`_gmres` to a relative :data:`_GMRES_RTOL`.
        """
        n = self.n
        r = np.empty(n)

        def matvec(x):
            self.passes += 1
            self._x[:n] = x
            self.apply(self.ptr, self.slope, tgt, p, self._x, self.alpha, self._y)
            return self._y

        start = self.passes
        goal = None
        while True:
            self.passes += 1
            self.residual(self.ptr, self.slope, tgt, p, v, self.alpha, r)
            res = float(np.abs(r).max())
            if goal is None:
                goal = max(tol, reduction * res)
            left = max_passes - (self.passes - start) - 1      # one pass kept for the next residual
            if res <= goal or left <= 0:
                return res
            v[:n] += _gmres(matvec, r, min(_GMRES_RESTART, left), _GMRES_RTOL)


def _gmres(matvec, b: np.ndarray, m: int, rtol: float) -> np.ndarray:
    """x with ||b - A x||_2 <= rtol ||b||_2 (or the best of m steps): GMRES from x = 0, no restart.

    ``matvec(x)`` returns A x (the result may be overwritten by the next call). Arnoldi with
    classical Gram-Schmidt done twice (CGS2, :func:`_orthogonalise`), Givens rotations for the
    least-squares problem. The inner products are summed over fixed chunks of rows in a fixed
    order (no BLAS): the result does not depend on the number of threads.
    """
    n = b.size
    par = n >= _PARALLEL_FROM
    orth, combine = _ORTHOGONALISE[par], _COMBINE[par]
    basis = np.empty((m + 1, n))
    basis[0] = b
    h = np.empty(m + 1)
    beta = orth(basis, 0, basis[0], h)       # ||b|| (nothing to orthogonalise against)
    if beta == 0.0 or m < 1:
        return np.zeros(n)
    basis[0] /= beta
    H = np.zeros((m + 1, m))
    g = np.zeros(m + 1)
    g[0] = beta
    cs = np.zeros(m)
    sn = np.zeros(m)
    k = 0
    for j in range(m):
        w = basis[j + 1]
        w[:] = matvec(basis[j])
        hn = orth(basis, j + 1, w, h)
        H[:j + 1, j] = h[:j + 1]
        H[j + 1, j] = hn
        for i in range(j):                                   # the previous rotations
            a, c = H[i, j], H[i + 1, j]
            H[i, j] = cs[i] * a + sn[i] * c
            H[i + 1, j] = -sn[i] * a + cs[i] * c
        a, c = H[j, j], H[j + 1, j]
        d = math.hypot(a, c)
        cs[j], sn[j] = (a / d, c / d) if d > 0 else (1.0, 0.0)
        H[j, j] = d
        H[j + 1, j] = 0.0
        g[j + 1] = -sn[j] * g[j]
        g[j] = cs[j] * g[j]
        k = j + 1
        if abs(g[j + 1]) <= rtol * beta or hn <= 1e-14 * beta:
            break
        w /= hn
    y = np.zeros(k)
    for i in range(k - 1, -1, -1):                             # back substitution
        if H[i, i] != 0.0:
            y[i] = (g[i] - float(np.sum(H[i, i + 1:k] * y[i + 1:k]))) / H[i, i]
    x = np.empty(n)
    combine(basis, y, x)
    return x


_CHUNKS = 64   # row chunks of the inner products (fixed: the sums do not depend on the threads)


def _orthogonalise(basis, j, w, h):
    """CGS2: w <- w - V (V^T w), twice, V = basis[:j]; h[:j] <- the sum of both projections;
    returns ||w||_2. Sums over :data:`_CHUNKS` fixed chunks of rows, added in order."""
    n = w.size
    step = (n + _CHUNKS - 1) // _CHUNKS
    part = np.zeros((_CHUNKS, j + 1))
    for i in range(j):
        h[i] = 0.0
    for rep in range(2 if j > 0 else 0):
        for t in nb.prange(_CHUNKS):
            for i in range(j):
                part[t, i] = 0.0
            for r in range(t * step, min(n, (t + 1) * step)):
                wr = w[r]
                for i in range(j):
                    part[t, i] += basis[i, r] * wr
        proj = np.zeros(j)
        for t in range(_CHUNKS):
            for i in range(j):
                proj[i] += part[t, i]
        for r in nb.prange(n):
            acc = w[r]
            for i in range(j):
                acc -= proj[i] * basis[i, r]
            w[r] = acc
        for i in range(j):
            h[i] += proj[i]
    for t in nb.prange(_CHUNKS):
        acc = 0.0
        for r in range(t * step, min(n, (t + 1) * step)):
            acc += w[r] * w[r]
        part[t, j] = acc
    tot = 0.0
    for t in range(_CHUNKS):
        tot += part[t, j]
    return math.sqrt(tot)


def _combine(basis, y, x):
    """x <- sum_i y[i] basis[i] (the GMRES correction)."""
    k = y.size
    for r in nb.prange(x.size):
        acc = 0.0
        for i in range(k):
            acc += y[i] * basis[i, r]
        x[r] = acc


_ORTHOGONALISE = _kernel_pair(_orthogonalise)
_COMBINE = _kernel_pair(_combine)

_GMRES_RTOL = 1e-6      # reduction of the residual per refinement step
_GMRES_RESTART = 40     # Krylov dimension of one refinement step


def _policy_iteration(prob: _VIProblem, out: _VIOutputs):
    """:func:`value_iteration`'s ``solver="policy"``: policy iteration for every mean, each started
    from the previous mean's values (from eq. 35's v = 1 for the first).

    Per mean: greedy policy of v; then repeatedly evaluate it (inexactly: the residual reduced by
    :data:`_EVAL_REDUCTION`, never below the final tolerance) and improve it by a Bellman sweep,
    until the sweep's contraction bound ``alpha / (1 - alpha) max|T v - v|`` is <= value_tol (the
    same certificate as value iteration's) or ``max_sweeps`` passes over T_d. Returned per mean:
    ``T v`` (v[n]), greedy(v) (pi_n), passes, whether the bound was reached, passes since the
    policy last changed, the bound.
    """
    n = prob.n
    entries = _vi_entries(prob.Tw)
    ptr, slope, ea, eb, force2 = entries
    ev = _PolicyEvaluator(entries, prob.alpha)
    # the final evaluations' residual tolerance: half of what the contraction bound allows
    tol = 0.5 * prob.value_tol / prob.factor
    v = np.ones(n + 1)
    v[n] = 0.0
    tv = np.empty(n + 1)
    tgt = ea.copy()                     # pi_0 = controller 1 (the survivor where it fails)
    for k in range(prob.m):
        p = prob.P[k]
        ev.passes = 0
        changed, _ = ev.sweep(p, v, tv, tgt)
        last_change = ev.passes if changed else 0
        stop = False
        while ev.passes + 2 <= prob.max_sweeps:             # an evaluation pass and a sweep at least
            ev.solve(p, tgt, v, tol, prob.max_sweeps - ev.passes - 1, _EVAL_REDUCTION)
            changed, _ = ev.sweep(p, v, tv, tgt)
            if changed:
                last_change = ev.passes
            bound = prob.factor * float(np.abs(tv[:n] - v[:n]).max())
            if prob.value_tol > 0 and bound <= prob.value_tol:
                stop = True
                break
        out.bound[k] = prob.factor * float(np.abs(tv[:n] - v[:n]).max())
        out.store(k, tv[:n], _entry_bits(ptr, slope, ea, eb, force2, tgt), ev.passes, stop,
                  ev.passes - last_change)
        v[:] = tv


_EVAL_REDUCTION = 1e-3   # an evaluation reduces the residual of its policy by this factor


@nb.njit(cache=True)
def _entry_bits(ptr, slope, ea, eb, force2, tgt):
    """The policy of next states ``tgt`` per compacted entry -> uint8 (N, 81), 1 = controller 2
    (where both controllers fail, or both lead to the same state: 0, as value iteration records)."""
    n = ptr.size - 1
    bits = np.zeros((n, N_SLOPES), np.uint8)
    for i in range(n):
        for e in range(ptr[i], ptr[i + 1]):
            if force2[e] or (tgt[e] == eb[e] and ea[e] != eb[e]):
                bits[i, slope[e]] = 1
    return bits


# The previous implementation, kept as the test oracle of :func:`value_iteration`
# (tests/test_policies.py compares the two bit for bit) and as the baseline of
# benchmarks/bench_markov.py. Its kernels work on blocks of exactly 8 means (a shorter block is
# padded with frozen columns, which are copied unchanged) over the full T_d. Both evaluate every
# value with the same operations in the same order (acc += P * max(x, y) over j = 0..80, then
# 1 + alpha * acc), so a sweep with the greedy choices is bitwise identical to one without them.
# V, Vnew: float64 (N + 1, 8), row N = failure state = 0; act: bool (8,).

MAX_BLOCK = 8  # means per pass over T_d: the greedy choices of a block fit in one uint8 per (i, j)


@nb.njit(parallel=True, cache=True)
def _vi_sweep(T, P, V, Vnew, act, alpha):
    """One sweep of eq. 36 for the active columns of a block of 8 (frozen columns copied)."""
    n = T.shape[0]
    ns = T.shape[1]
    for i in nb.prange(n):
        acc = np.zeros(MAX_BLOCK)
        for j in range(ns):
            a = T[i, j, 0]
            b = T[i, j, 1]
            for c in range(MAX_BLOCK):
                acc[c] += P[j, c] * max(V[a, c], V[b, c])
        for c in range(MAX_BLOCK):
            Vnew[i, c] = 1.0 + alpha * acc[c] if act[c] else V[i, c]
    for c in range(MAX_BLOCK):
        Vnew[n, c] = 0.0


@nb.njit(parallel=True, cache=True)
def _vi_sweep_greedy(T, P, V, Vnew, act, upd, alpha, bits, changed):
    """:func:`_vi_sweep` that also records the greedy choices of V (the policy this sweep uses).

    bits : uint8 (N, 81), bit c = controller 2 is strictly better for mean c (ties -> 1); only
    the bits of the columns in ``upd`` (bool (8,)) are updated. changed : uint8 (N,), bit c set if
    a choice of mean c in row i differs from the previous content of ``bits``.
    """
    n = T.shape[0]
    ns = T.shape[1]
    am = 0
    for c in range(MAX_BLOCK):
        if upd[c]:
            am |= 1 << c
    keep = 255 - am
    for i in nb.prange(n):
        acc = np.zeros(MAX_BLOCK)
        ch = 0
        for j in range(ns):
            a = T[i, j, 0]
            b = T[i, j, 1]
            g = 0
            for c in range(MAX_BLOCK):
                x = V[a, c]
                y = V[b, c]
                g |= np.int64(y > x) << c
                acc[c] += P[j, c] * max(x, y)
            old = np.int64(bits[i, j])
            new = (g & am) | (old & keep)
            ch |= new ^ old
            bits[i, j] = np.uint8(new)
        changed[i] = np.uint8(ch)
        for c in range(MAX_BLOCK):
            Vnew[i, c] = 1.0 + alpha * acc[c] if act[c] else V[i, c]
    for c in range(MAX_BLOCK):
        Vnew[n, c] = 0.0


@nb.njit(parallel=True, cache=True)
def _max_abs_diff_cols(A, B, out):
    """out[c] = max_i |A[i, c] - B[i, c]| (no allocation per row)."""
    n, K = A.shape
    nchunk = 64
    part = np.zeros((nchunk, K))
    step = (n + nchunk - 1) // nchunk
    for t in nb.prange(nchunk):
        lo = t * step
        hi = min(n, lo + step)
        for i in range(lo, hi):
            for c in range(K):
                d = abs(A[i, c] - B[i, c])
                if d > part[t, c]:
                    part[t, c] = d
    for c in range(K):
        out[c] = 0.0
        for t in range(nchunk):
            if part[t, c] > out[c]:
                out[c] = part[t, c]


def _value_iteration_slots(T_d, slope_probs=None, *, means_deg=None, sigma_deg: float = 1.0,
                           method: str = "pdf", alpha: float = 0.95, max_sweeps: int = 1000,
                           value_tol: float = 1e-10, patience: int = 50, check_every: int = 10,
                           reorder="auto", progress: bool = False) -> ValueIterationResult:
    """Test oracle: the previous implementation of :func:`value_iteration`, 8 means per pass over T_d.

    Not used by the library. ``tests/test_policies.py`` compares :func:`value_iteration` with it
    (same arguments, bitwise the same result) and ``benchmarks/bench_markov.py`` times it as the
    baseline. Same equations, stopping rule, arguments and result as :func:`value_iteration`
    (eqs. 35-36): eight means iterate side by side in one pass over the full ``T_d``; a mean that
    stops hands its slot to the next one (a slot left without a mean is frozen); every mean's
    arithmetic is independent of the others, so the results do not depend on this scheduling.
    """
    prob = _vi_setup(T_d, slope_probs, means_deg, sigma_deg, method, alpha, max_sweeps, value_tol, patience,
                     check_every, reorder)
    n = prob.n
    out = _VIOutputs(prob, progress)
    pending = collections.deque(range(prob.m))
    bits = np.zeros((n, N_SLOPES), dtype=np.uint8)
    changed = np.zeros(n, dtype=np.uint8)
    diff = np.empty(MAX_BLOCK)
    V = np.ones((n + 1, MAX_BLOCK))
    V[n] = 0.0
    Vn = np.empty_like(V)
    Pb = np.repeat(prob.P[:1].T, MAX_BLOCK, axis=1).copy()   # (81, 8)
    act = np.zeros(MAX_BLOCK, dtype=np.bool_)
    slot_mean = np.full(MAX_BLOCK, -1, dtype=np.int64)
    local = np.zeros(MAX_BLOCK, dtype=np.int64)
    last_change = np.zeros(MAX_BLOCK, dtype=np.int64)
    for c in range(MAX_BLOCK):
        act[c] = bool(pending)
        if pending:
            k = slot_mean[c] = pending.popleft()
            Pb[:, c] = prob.P[k]
    while act.any():
        local[act] += 1
        upd = act & _check_sweeps(local, prob.check_every, prob.max_sweeps)
        if upd.any():
            _vi_sweep_greedy(prob.Tw, Pb, V, Vn, act, upd, prob.alpha, bits, changed)
            anych = int(np.bitwise_or.reduce(changed))
        else:
            _vi_sweep(prob.Tw, Pb, V, Vn, act, prob.alpha)
        _max_abs_diff_cols(Vn, V, diff)
        V, Vn = Vn, V
        out.bound[slot_mean[act]] = prob.factor * diff[act]
        if not upd.any():
            continue
        for c in np.flatnonzero(upd & ((anych >> np.arange(MAX_BLOCK)) & 1).astype(bool)):
            last_change[c] = local[c]
        stop, done = _stopping_rule(local, last_change, diff, prob)
        for c in np.flatnonzero(upd & done):
            out.store(int(slot_mean[c]), V[:n, c], ((bits >> c) & 1).astype(np.uint8), int(local[c]),
                      bool(stop[c]) and local[c] < prob.max_sweeps, int(local[c] - last_change[c]))
            # the slot takes the next mean (v = 1, pi_0 = controller 1) or is frozen
            act[c] = bool(pending)
            slot_mean[c] = -1
            if pending:
                k = slot_mean[c] = pending.popleft()
                V[:n, c] = 1.0
                V[n, c] = 0.0
                Pb[:, c] = prob.P[k]
                np.bitwise_and(bits, np.uint8(255 - (1 << c)), out=bits)
                local[c] = 0
                last_change[c] = 0
    return out.result()


def optimal_policy(T_d, mean_deg: float = 0.0, sigma_deg: float = 1.0, method: str = "pdf",
                   **vi_kwargs) -> np.ndarray:
    """zeta_o_mu of one terrain mean; with ``mean_deg = 0`` this is the paper's zeta_o(0).

    Keyword arguments go to :func:`value_iteration`. Returns int8 (N, 81).
    """
    res = value_iteration(T_d, means_deg=[mean_deg], sigma_deg=sigma_deg, method=method, **vi_kwargs)
    return res.choice(0)


@dataclasses.dataclass
class OptimalCurve:
    """zeta_o_mu over the terrain means, with the MFPT of each mean's own optimal policy.

    Attributes
    ----------
    vi : ValueIterationResult
        Value iteration of every mean (``vi.choice(k)`` = policy of mean k).
    mfpt : ndarray (M,)
        Exact MFPT of zeta_o_mu at its own mean [steps] (Figure 7).
    peak_index : int
        Index of the mean where ``mfpt`` is largest (first one on ties).
    """

    vi: ValueIterationResult
    mfpt: np.ndarray
    peak_index: int

    @property
    def means_deg(self) -> np.ndarray:
        """The terrain means [deg] of the curve (those value iteration ran for)."""
        return self.vi.means_deg

    @property
    def peak_mean_deg(self) -> float:
        """gamma_peak of eq. 37 [deg]."""
        return float(self.vi.means_deg[self.peak_index])


def optimal_policies(T_d, means_deg=None, sigma_deg: float = 1.0, method: str = "pdf", *,
                     progress: bool = False, vi_kwargs: dict | None = None,
                     mfpt_kwargs: dict | None = None) -> OptimalCurve:
    """zeta_o_mu for every mean and its exact MFPT at that mean (Figure 7, Table IV).

    Parameters
    ----------
    T_d : array_like of int, shape (N, 81, 2)
    means_deg : array_like (M,), optional
        Default ``terrain.MEANS_DEG``.
    sigma_deg : float
    method : {"pdf", "cdf"}
    progress : bool
        tqdm bars on stderr.
    vi_kwargs, mfpt_kwargs : dict, optional
        Passed to :func:`value_iteration` and :func:`metastable.analysis.markov.mfpt_over_means`.
    """
    T = markov.validate_transition_map(T_d)
    means = np.asarray(terrain.MEANS_DEG if means_deg is None else means_deg, dtype=np.float64).reshape(-1)
    vi = value_iteration(T, means_deg=means, sigma_deg=sigma_deg, method=method, progress=progress,
                         **(vi_kwargs or {}))
    curve = markov.mfpt_over_means(T, lambda mu: vi.choice_for_mean(mu), means, sigma_deg, method,
                                   **(mfpt_kwargs or {}))
    peak = int(np.argmax(curve.mfpt))
    return OptimalCurve(vi, curve.mfpt, peak)


def suggested_policy(T_d, optimal: OptimalCurve | None = None, sigma_deg: float = 1.0,
                     method: str = "pdf", **kwargs) -> tuple[np.ndarray, float]:
    """The suggested policy of eq. 37: zeta_o_mu at gamma_peak, the mean where its MFPT peaks.

    Parameters
    ----------
    T_d : array_like of int, shape (N, 81, 2)
    optimal : OptimalCurve, optional
        A previous :func:`optimal_policies` result (computed here if None, with ``**kwargs``).

    Returns
    -------
    choice : ndarray of int8 (N, 81)
    gamma_peak_deg : float
    """
    if optimal is None:
        optimal = optimal_policies(T_d, sigma_deg=sigma_deg, method=method, **kwargs)
    return optimal.vi.choice(optimal.peak_index), optimal.peak_mean_deg


# --------------------------------------------------------------------------------------------
# the undiscounted optimum: most expected steps to failure (beyond the paper, issue G part 3)
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class MFPTOptimal:
    """Result of :func:`mfpt_optimal_policy`.

    Attributes
    ----------
    choice : ndarray of int8 (N, 81)
        The policy (controllers 1/2).
    psi : ndarray (N,)
        Its mean passage time to failure from every mesh state (eq. 22) [steps, failing step
        included]; ``inf`` where failure can be avoided forever.
    iterations : int
        Policy evaluations performed.
    changes : list of int
        Choices changed by each improvement (the last one 0 if converged).
    converged : bool
        No improvement was left (at the resolution ``resolution``).
    resolution : float
        [steps] the smallest gain of passage time an improvement had to exceed.
    """

    choice: np.ndarray
    psi: np.ndarray
    iterations: int
    changes: list
    converged: bool
    resolution: float


def _next_passage_times(model, psi: np.ndarray) -> np.ndarray:
    """(N, 81, 2): the mean passage time of the next state of every (state, slope, controller)
    entry, expected over its successors; failure counts 0."""
    ext = np.append(psi, 0.0)
    if isinstance(model, np.ndarray):
        return ext[model]
    nxt = ext[model.succ]                                      # (N, 81, 2, K)
    return np.where(model.weight > 0, nxt * model.weight, 0.0).sum(axis=3)


def mfpt_optimal_policy(T_d, slope_probs, *, start=None, max_iterations: int = 100, rtol: float = 1e-11,
                        gain_rtol: float = 1e-9) -> MFPTOptimal:
    """The policy maximising the mean number of steps to failure from every mesh state.

    The undiscounted limit (alpha -> 1) of eq. 36: psi_i = 1 + sum_j Pr(gamma_j) max_k
    psi[T_d[i, j, k]], psi_failure = 0, solved by policy iteration on the absorbing chain
    (Howard; eq. 22 for the evaluation). Discounting is not a stable route: Psi reaches 1e13
    steps on good meshes, and no double-precision alpha resolves that. Each evaluation is
    :func:`metastable.analysis.markov.passage_times`' deflated solve (the dominant mode split off, so
    psi of 1e13 steps is accurate to ~``rtol`` of its largest value); each improvement switches an
    entry to the other controller only where that gains more than the evaluation can resolve,
    ``gain_rtol`` relative to the entry's value plus ``rtol`` times the largest finite psi
    (otherwise it keeps its choice: near failure, where passage times of a few steps sit beside
    1e13, the start policy's choice stands). Iteration stops when no entry improves.

    Parameters
    ----------
    T_d : array_like (N, 81, 2) or metastable.analysis.transitions.TransitionMap
        The paper's deterministic map, or a stochastic successor map (``kernel:H`` etc.), where
        an entry's value is the expectation over its successors.
    slope_probs : array_like (81,)
        Pr(gamma = S[j]).
    start : array_like (N, 81), optional
        Start policy; default: the discounted optimum zeta_o (eq. 36, alpha = 0.95) of this
        chain, so that the result is zeta_o improved where discounting left steps unclaimed.
    max_iterations : int
        Limit of policy evaluations.
    rtol : float
        Relative tolerance of each evaluation (:func:`metastable.analysis.markov.passage_times`).
    gain_rtol : float
        Relative gain an improvement must exceed.

    Returns
    -------
    MFPTOptimal
    """
    from metastable.analysis.transitions import TransitionMap, value_iteration_map

    p = markov.validate_slope_probs(slope_probs)
    if isinstance(T_d, TransitionMap):
        model = T_d
        n = model.n_states

        def chain(c):
            return model.chain(c, p)
        if start is None:
            start, _ = value_iteration_map(model, p)
    else:
        model = markov.validate_transition_map(T_d)
        n = model.shape[0]

        def chain(c):
            return markov.transient_chain(model, c, p)
        if start is None:
            start = value_iteration(model, p).choice(0)
    c, stochastic = markov.validate_choice(start, n)
    if stochastic:
        raise ValueError("the start policy must be deterministic (controllers 1 and 2)")
    c = c.copy()
    changes: list = []
    psi = np.full(n, math.inf)
    resolution = 0.0
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):
        psi = markov._passage_times_chain(chain(c), rtol=rtol, max_sweeps=20000).psi
        finite = psi[np.isfinite(psi)]
        resolution = rtol * float(finite.max()) if finite.size else 0.0
        q = _next_passage_times(model, psi)                      # (N, 81, 2)
        cur = np.where(c == 2, q[:, :, 1], q[:, :, 0])
        other = np.where(c == 2, q[:, :, 0], q[:, :, 1])
        with np.errstate(invalid="ignore"):
            better = (other > cur * (1.0 + gain_rtol) + resolution) | (np.isinf(other) & ~np.isinf(cur))
        changes.append(int(better.sum()))
        if not better.any():
            converged = True
            break
        c[better] = 3 - c[better]
    return MFPTOptimal(c, psi, it, changes, converged, resolution)
