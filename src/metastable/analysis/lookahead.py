"""Policies that see the coming slope through noise (paper Section VII, issue G).

The terrain node tells the policy the slope of the coming step plus Gaussian noise,
``observed = clip(true + N(0, sigma_n^2), [-10, 10] deg)``, and the policy node snaps the
observed value to the nearest slope of S before it looks its controller up. So a policy is a
table over (mesh state, *observed* slope) and, on the chain, the controller of a step is random
given the true slope. This module gives

- :func:`observation_matrix`: L[s, o] = Pr(observed slope o | true slope s), both on S;
- :func:`noisy_choice`: what a table does under that noise, Pr(controller 2 | state, true slope):
  the chain of a policy under lookahead noise is the chain of this stochastic choice;
- :func:`robust_value_iteration`: eq. 36 with the controller chosen from the observation, the
  expectation over the true slope taken given it (Bayes: prior over S times L, as the node
  draws them); with ``sigma_n = 0`` it is the ordinary optimal policy;
- :func:`robust_policy` and :func:`suggested_robust_policy` (eq. 37 on top).

Slopes are in degrees at this interface because S and the noise are defined in degrees
(eq. 16); no angle enters the dynamics here.
"""

from __future__ import annotations

import math
import sys

import numba as nb
import numpy as np
from scipy.special import ndtr

from metastable import terrain
from metastable.analysis.markov import validate_choice, validate_slope_probs

N_SLOPES = terrain.N_SLOPES


def observation_matrix(sigma_n_deg: float) -> np.ndarray:
    """L[s, o] = Pr(the policy is told slope S[o] | the true slope is S[s]), shape (81, 81).

    The told value is ``clip(S[s] + sigma_n * N(0, 1), -10, 10)`` snapped to the nearest slope
    of S, so o's bin is [S[o] - 0.125, S[o] + 0.125] deg, the two end bins reaching to -inf and
    +inf. Rows sum to 1; ``sigma_n_deg = 0`` gives the identity.

    Parameters
    ----------
    sigma_n_deg : float
        Standard deviation of the lookahead noise [deg], >= 0.
    """
    s = float(sigma_n_deg)
    if not math.isfinite(s) or s < 0:
        raise ValueError(f"lookahead noise must be finite and >= 0 deg, got {sigma_n_deg!r}")
    if s == 0.0:
        return np.eye(N_SLOPES)
    half = terrain.SLOPE_STEP_DEG / 2
    edges = np.concatenate(([-np.inf], terrain.SLOPES_DEG[:-1] + half, [np.inf]))
    cdf = ndtr((edges[None, :] - terrain.SLOPES_DEG[:, None]) / s)     # (81, 82)
    L = np.diff(cdf, axis=1)
    return L / L.sum(axis=1, keepdims=True)


def _check_observation_matrix(L) -> np.ndarray:
    L = np.ascontiguousarray(L, dtype=np.float64)
    if L.shape != (N_SLOPES, N_SLOPES):
        raise ValueError(f"an observation matrix must have shape ({N_SLOPES}, {N_SLOPES}), got {L.shape}")
    if not np.all(np.isfinite(L)) or L.min() < 0 or np.max(np.abs(L.sum(axis=1) - 1.0)) > 1e-9:
        raise ValueError("an observation matrix must hold probabilities whose rows sum to 1")
    return L


def noisy_choice(choice, sigma_n_deg: float | None = None, *, observation=None) -> np.ndarray:
    """Pr(controller 2 | mesh state, true slope) of a table read through lookahead noise.

    ``choice`` (N, 81) is indexed by the observed slope (controllers 1/2, or float Pr(2)); the
    result, float (N, 81), is indexed by the true slope: entry (i, s) = sum_o L[s, o]
    Pr(2 | i, o). Give either ``sigma_n_deg`` or an ``observation`` matrix (see
    :func:`observation_matrix`). Pass it as a choice to any chain function.
    """
    L = observation_matrix(sigma_n_deg) if observation is None else _check_observation_matrix(observation)
    c, stochastic = validate_choice(choice, np.shape(choice)[0])
    p2 = c if stochastic else (c == 2).astype(np.float64)
    return np.clip(p2 @ L.T, 0.0, 1.0)


@nb.njit(cache=True)
def _robust_sweep(succ, weight, J, lo, hi, V, Vnew, alpha, act, q):
    """One sweep of eq. 36 with the controller chosen per observed slope.

    v_i <- 1 + alpha * sum_o max_c sum_s J[s, o] sum_m weight[i, s, c, m] v[succ[i, s, c, m]],
    with J[s, o] = Pr(s) L[s, o] the joint law of (true, observed) slope; ``lo[o]:hi[o]`` are the
    true slopes with J[s, o] > 0. Ties go to controller 1.
    """
    n, ns, _, K = succ.shape
    for i in range(n):
        for s in range(ns):
            for c in range(2):
                e = 0.0
                for m in range(K):
                    w = weight[i, s, c, m]
                    if w > 0.0:
                        e += w * V[succ[i, s, c, m]]
                q[s, c] = e
        tot = 0.0
        for o in range(ns):
            best = -1.0
            bk = 0
            for c in range(2):
                e = 0.0
                for s in range(lo[o], hi[o]):
                    e += J[s, o] * q[s, c]
                if e > best:
                    best = e
                    bk = c
            act[i, o] = bk + 1
            tot += best
        Vnew[i] = 1.0 + alpha * tot
    Vnew[n] = 0.0


def robust_value_iteration(tmap, slope_probs, sigma_n_deg: float | None = None, *, observation=None,
                           alpha: float = 0.95, sweeps: int = 1000, tol: float = 0.0):
    """The optimal policy of eq. 36 when the controller is chosen from a noisy lookahead.

    Parameters
    ----------
    tmap : metastable.transitions.TransitionMap
        The chain's successor distributions (``TransitionMap.from_deterministic(T_d)`` for the
        paper's map).
    slope_probs : (81,) array
        Prior Pr(gamma = s) of the true slope over S.
    sigma_n_deg : float, optional
        Lookahead noise [deg]; or give ``observation`` (an (81, 81) matrix L[s, o]).
    alpha : float
        Discount of eq. 36, in (0, 1].
    sweeps, tol
        At most ``sweeps`` sweeps from v = 1 (eq. 35), fewer once the largest change <= ``tol``.

    Returns
    -------
    choice : int8 (N, 81)
        Controller per (mesh state, *observed* slope); an observation of probability 0 gets 1.
    values : (N,)
        The discounted values v_i.
    """
    from metastable.analysis.transitions import check_value_iteration_arguments, iterate_sweeps

    check_value_iteration_arguments(alpha, sweeps)
    L = observation_matrix(sigma_n_deg) if observation is None else _check_observation_matrix(observation)
    p = validate_slope_probs(slope_probs)
    J = np.ascontiguousarray(p[:, None] * L)
    support = J > 0
    lo = np.where(support.any(axis=0), support.argmax(axis=0), 0).astype(np.int64)
    hi = np.where(support.any(axis=0), N_SLOPES - support[::-1].argmax(axis=0), 0).astype(np.int64)
    n = tmap.n_states
    V = np.ones(n + 1)
    V[n] = 0.0
    act = np.empty((n, N_SLOPES), np.int8)
    q = np.empty((N_SLOPES, 2))
    V = iterate_sweeps(lambda v, v_new: _robust_sweep(tmap.succ, tmap.weight, J, lo, hi, v, v_new, float(alpha),
                                                      act, q), V, sweeps, tol)
    return act, V[:n].copy()


def robust_policy(tmap, mean_deg: float, sigma_deg: float, sigma_n_deg: float, *, alpha: float = 0.95,
                  sweeps: int = 1000, discretisation: str = "pdf") -> np.ndarray:
    """zeta_r(mean): the robust optimal policy for terrain N(mean, sigma^2) [deg] and noise sigma_n [deg]."""
    probs = terrain.slope_probabilities(mean_deg, sigma_deg, discretisation)
    choice, _ = robust_value_iteration(tmap, probs, sigma_n_deg, alpha=alpha, sweeps=sweeps)
    return choice


def suggested_robust_policy(tmap, sigma_deg: float, sigma_n_deg: float, means_deg=None, *, alpha: float = 0.95,
                            sweeps: int = 1000, discretisation: str = "pdf", progress: bool = False):
    """Eq. 37 for noisy lookahead: the robust zeta_r(mu) at the mean of M where its MFPT peaks.

    Each candidate's MFPT is that of its chain *under the noise* (:func:`noisy_choice`).
    Returns (choice int8 (N, 81), gamma_peak_deg, {mean: MFPT}).
    """
    from metastable.analysis.transitions import mfpt_on_map

    means = terrain.MEANS_DEG if means_deg is None else np.asarray(means_deg, dtype=float)
    L = observation_matrix(sigma_n_deg)
    best, curve, phi = (-1.0, None, None), {}, None
    it = means
    if progress:
        from tqdm import tqdm

        it = tqdm(means, desc="robust zeta_r over M", unit="mean", file=sys.stderr, leave=False)
    for m in it:
        probs = terrain.slope_probabilities(float(m), sigma_deg, discretisation)
        choice, _ = robust_value_iteration(tmap, probs, observation=L, alpha=alpha, sweeps=sweeps)
        res = mfpt_on_map(tmap, noisy_choice(choice, observation=L), probs, phi0=phi)
        phi = res.phi
        curve[float(m)] = float(res.mfpt)
        if res.mfpt > best[0]:
            best = (float(res.mfpt), choice, float(m))
    return best[1], best[2], curve


__all__ = ["observation_matrix", "noisy_choice", "robust_value_iteration", "robust_policy",
           "suggested_robust_policy"]
