"""Two-step lookahead (paper Section VII, issue G): the policy sees gamma[n] and gamma[n+1].

With the next slope known too, the decision for step n depends on (x[n], gamma[n], gamma[n+1])
and the chain's state is augmented by the slope already known: (mesh state i, gamma[n] = S[s]).
With W(i, s) the discounted value of standing at i knowing the current slope, eq. 36 becomes

    W(i, s) = 1 + alpha * sum_{s'} Pr(s') max_c sum_m w[i, s, c, m] W(succ[i, s, c, m], s'),
    W(failure, .) = 0,

and the policy is the argmax, a table ``choice[i, s, s']`` (int8 (N, 81, 81); ties go to
controller 1). Its passage times live on the augmented chain of N x 81 states, where
(i, s) goes to (j, s') with probability Pr(s') w[i, s, c(i, s, s'), m]. Cost: one sweep is
N * 81 * 81 * 2 * K multiply-adds; the table N * 6561 bytes (5.2 MB for 791 states, 0.9 GB for
the paper's 139,241); the augmented chain N * 81 * 81 * K non-zeros.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
import scipy.sparse as sp

from metastable import terrain
from metastable.analysis.markov import TransientChain, validate_slope_probs

N_SLOPES = terrain.N_SLOPES


@nb.njit(cache=True, parallel=True)
def _two_step_sweep(succ, weight, p, W, Wnew, alpha, act):
    """One sweep of the two-step eq. 36 (module docstring); W, Wnew (N + 1, 81), row N = failure."""
    n, ns, _, K = succ.shape
    for i in nb.prange(n):
        e = np.empty((2, ns))
        for s in range(ns):
            e[:, :] = 0.0
            for c in range(2):
                for m in range(K):
                    w = weight[i, s, c, m]
                    if w > 0.0:
                        j = succ[i, s, c, m]
                        for s2 in range(ns):
                            e[c, s2] += w * W[j, s2]
            tot = 0.0
            for s2 in range(ns):
                if e[1, s2] > e[0, s2]:
                    act[i, s, s2] = 2
                    tot += p[s2] * e[1, s2]
                else:
                    act[i, s, s2] = 1
                    tot += p[s2] * e[0, s2]
            Wnew[i, s] = 1.0 + alpha * tot
    for s in range(ns):
        Wnew[n, s] = 0.0


def two_step_value_iteration(tmap, slope_probs, *, alpha: float = 0.95, sweeps: int = 1000, tol: float = 0.0):
    """The optimal policy with a two-step lookahead (module docstring).

    Parameters
    ----------
    tmap : metastable.transitions.TransitionMap
        Successor distributions (``TransitionMap.from_deterministic(T_d)`` for the paper's map).
    slope_probs : (81,) array
        Pr(gamma = s) over S; slopes are independent from step to step.
    alpha : float
        Discount of eq. 36, in (0, 1].
    sweeps, tol
        At most ``sweeps`` sweeps from W = 1, fewer once the largest change is <= ``tol``.

    Returns
    -------
    choice : int8 (N, 81, 81)
        Controller for (mesh state, current slope, next slope).
    values : (N, 81)
        W(i, s).
    """
    from metastable.analysis.transitions import check_value_iteration_arguments, iterate_sweeps

    check_value_iteration_arguments(alpha, sweeps)
    p = validate_slope_probs(slope_probs)
    n = tmap.n_states
    W = np.ones((n + 1, N_SLOPES))
    W[n] = 0.0
    act = np.empty((n, N_SLOPES, N_SLOPES), np.int8)
    W = iterate_sweeps(lambda w, w_new: _two_step_sweep(tmap.succ, tmap.weight, p, w, w_new, float(alpha), act),
                       W, sweeps, tol)
    return act, W[:n].copy()


def validate_two_step_choice(choice, n_states: int) -> np.ndarray:
    """A two-step table as int8 (N, 81, 81) of controllers 1 and 2, or ValueError naming the problem."""
    c = np.asarray(choice)
    if c.shape != (n_states, N_SLOPES, N_SLOPES):
        raise ValueError(f"a two-step choice must have shape ({n_states}, {N_SLOPES}, {N_SLOPES}), got {c.shape}")
    if not np.issubdtype(c.dtype, np.integer) or not np.all((c == 1) | (c == 2)):
        raise ValueError("a two-step choice must hold only the controllers 1 and 2")
    return np.ascontiguousarray(c, dtype=np.int8)


@nb.njit(cache=True)
def _augmented_rows(succ, weight, p, choice, indices, data, p_fail):
    n, ns, _, K = succ.shape
    k = 0
    for i in range(n):
        for s in range(ns):
            row = i * ns + s
            for s2 in range(ns):
                c = choice[i, s, s2] - 1
                ps = p[s2]
                for m in range(K):
                    w = ps * weight[i, s, c, m]
                    j = succ[i, s, c, m]
                    if j == n:
                        p_fail[row] += w
                        indices[k] = 0
                        data[k] = 0.0
                    else:
                        indices[k] = j * ns + s2
                        data[k] = w
                    k += 1


def augmented_chain(tmap, choice, slope_probs) -> TransientChain:
    """The chain of a two-step policy on (mesh state, known slope): N * 81 transient states.

    State (i, s) has index ``i * 81 + s``; Q and the failure probabilities as in eq. 20.
    """
    n = tmap.n_states
    c = validate_two_step_choice(choice, n)
    p = validate_slope_probs(slope_probs)
    K = tmap.k
    rows = n * N_SLOPES
    per_row = N_SLOPES * K
    indices = np.empty(rows * per_row, np.int32)
    data = np.empty(rows * per_row)
    p_fail = np.zeros(rows)
    _augmented_rows(tmap.succ, tmap.weight, p, c, indices, data, p_fail)
    indptr = np.arange(0, rows * per_row + 1, per_row, dtype=np.int64)
    Q = sp.csr_matrix((data, indices, indptr), shape=(rows, rows))
    Q.sum_duplicates()
    Q.eliminate_zeros()
    return TransientChain(Q, p_fail)


def two_step_passage_times(tmap, choice, slope_probs) -> np.ndarray:
    """Mean steps to failure (the failing step counted) psi(i, s) from every augmented state, (N, 81)."""
    from metastable.analysis.markov import _passage_times_chain

    ch = augmented_chain(tmap, choice, slope_probs)
    pt = _passage_times_chain(ch, rtol=1e-11, max_sweeps=20000)
    return pt.psi.reshape(tmap.n_states, N_SLOPES)


def two_step_passage_time_from(tmap, choice, slope_probs, start_index: int) -> float:
    """Mean steps to failure from mesh state ``start_index`` before its first slope is drawn."""
    p = validate_slope_probs(slope_probs)
    psi = two_step_passage_times(tmap, choice, p)[int(start_index)]
    finite = p > 0
    return float(np.dot(p[finite], psi[finite])) if np.all(np.isfinite(psi[finite])) else math.inf


def two_step_prediction(tmap, choice, slope_probs, start_index: int, n_steps: int) -> tuple[float, np.ndarray]:
    """(mean steps to failure, survival curve Pr(walking after n steps), n = 0..n_steps) from
    mesh state ``start_index`` before its first slope is drawn, under a two-step table."""
    from metastable.analysis.markov import _passage_times_chain

    p = validate_slope_probs(slope_probs)
    ch = augmented_chain(tmap, choice, p)
    psi = _passage_times_chain(ch, rtol=1e-11, max_sweeps=20000).psi.reshape(tmap.n_states, N_SLOPES)
    row = psi[int(start_index)]
    finite = p > 0
    mean = float(np.dot(p[finite], row[finite])) if np.all(np.isfinite(row[finite])) else math.inf
    pi = np.zeros(ch.Q.shape[0])
    pi[int(start_index) * N_SLOPES:(int(start_index) + 1) * N_SLOPES] = p
    QT = ch.Q.T.tocsr()
    surv = np.empty(int(n_steps) + 1)
    surv[0] = 1.0
    for t in range(1, int(n_steps) + 1):
        pi = QT @ pi
        surv[t] = float(pi.sum())
    return mean, np.minimum(surv, 1.0)


def one_step_as_two_step(choice) -> np.ndarray:
    """A one-step table (N, 81) as a two-step one that ignores the next slope, (N, 81, 81)."""
    c = np.asarray(choice, dtype=np.int8)
    return np.ascontiguousarray(np.broadcast_to(c[:, :, None], c.shape + (N_SLOPES,)))


__all__ = ["two_step_value_iteration", "augmented_chain", "two_step_passage_times", "two_step_passage_time_from",
           "two_step_prediction", "one_step_as_two_step", "validate_two_step_choice"]
