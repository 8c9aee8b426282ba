"""Terrain model of the paper: one slope per step, drawn from a discretised normal distribution.

Slope set S (eq. 16): -10..10 deg in 0.25 deg steps (81 slopes). Mean set M (eq. 25): -8..8 deg
in 0.25 deg steps (65 means). Positive slope = uphill in +x (SPEC.md section 3).

Discretisation of N(mean, sigma^2) onto S (SPEC.md section 3, *inferred*):
- ``"pdf"`` (default): the normal pdf evaluated at the grid points, renormalised over S;
- ``"cdf"``: the probability mass of the bin around each grid point (bins of width 0.25 deg
  centred on the points; the two outer bins extend to -inf and +inf).
"""

from __future__ import annotations

import math

import numpy as np

from metastable import _numerics

SLOPES_DEG = np.round(-10.0 + np.arange(81) / 4.0, 10)
"""Slope set S in degrees (eq. 16)."""
MEANS_DEG = np.round(-8.0 + np.arange(65) / 4.0, 10)
"""Mean set M in degrees (eq. 25)."""
N_SLOPES = len(SLOPES_DEG)
"""|S| = 81."""
N_MEANS = len(MEANS_DEG)
"""|M| = 65."""
SLOPE_STEP_DEG = 0.25
SLOPE_MIN_DEG = float(SLOPES_DEG[0])
SLOPE_MAX_DEG = float(SLOPES_DEG[-1])
DISCRETISATIONS = ("pdf", "cdf")


def slope_index(slope_deg) -> np.ndarray | int:
    """Index into S of the grid slope nearest to ``slope_deg`` (clipped to S's range)."""
    if isinstance(slope_deg, float) and math.isfinite(slope_deg):  # one slope (a policy decision):
        # the same float64 arithmetic and round-half-to-even as below, without numpy's overhead
        return min(max(round((slope_deg - SLOPE_MIN_DEG) / SLOPE_STEP_DEG), 0), N_SLOPES - 1)
    a = np.asarray(slope_deg, dtype=float)
    idx = np.clip(np.rint((a - SLOPE_MIN_DEG) / SLOPE_STEP_DEG), 0, len(SLOPES_DEG) - 1).astype(np.int64)
    return int(idx) if idx.ndim == 0 else idx


def snap_slope_deg(slope_deg):
    """Snap slopes (deg) to the nearest member of S, clipping to [-10, 10] deg."""
    idx = slope_index(slope_deg)
    return SLOPES_DEG[idx] if np.ndim(idx) else float(SLOPES_DEG[idx])


def slope_probabilities(mean_deg: float, sigma_deg: float, method: str = "pdf") -> np.ndarray:
    """Pr(gamma = s) for every s in S when slopes are N(mean_deg, sigma_deg^2), shape (81,).

    Parameters
    ----------
    mean_deg, sigma_deg : float
        Mean and standard deviation of the slope distribution in degrees; ``sigma_deg > 0``.
    method : {"pdf", "cdf"}
        Discretisation, see the module docstring.
    """
    if not (math.isfinite(mean_deg) and math.isfinite(sigma_deg)):
        raise ValueError("mean_deg and sigma_deg must be finite")
    if sigma_deg <= 0:
        raise ValueError(f"sigma_deg must be > 0, got {sigma_deg}")
    if method == "pdf":
        z = (SLOPES_DEG - mean_deg) / sigma_deg
        w = _numerics.exp(-0.5 * z * z)   # the C library's exp: the same bits on every CPU
    elif method == "cdf":
        from scipy.special import ndtr

        edges = np.concatenate(([-np.inf], SLOPES_DEG[:-1] + SLOPE_STEP_DEG / 2, [np.inf]))
        w = np.diff(ndtr((edges - mean_deg) / sigma_deg))
    else:
        raise ValueError(f"unknown discretisation {method!r}; expected one of {DISCRETISATIONS}")
    total = w.sum()
    if total <= 0:
        raise ValueError(f"N({mean_deg}, {sigma_deg}^2) puts no mass on the slope set")
    return w / total


def sample_slope_indices(rng: np.random.Generator, mean_deg: float, sigma_deg: float, n: int,
                         method: str = "pdf") -> np.ndarray:
    """Draw ``n`` slope indices into S from the discretised distribution (same law as the chain)."""
    p = slope_probabilities(mean_deg, sigma_deg, method)
    return rng.choice(len(SLOPES_DEG), size=n, p=p)
