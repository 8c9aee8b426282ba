"""The one place where user-facing values are checked: states, slopes, controllers, batches.

The library, the command line and the ROS nodes all call these functions, so a value is accepted
or refused the same way wherever it enters, with one message naming the problem. Each function
returns the value in the library's own representation (float64 arrays, radians, the integer
controllers 1 and 2) or raises :class:`ValueError`.

Tolerance: a slope may exceed the slope set's range [-10, 10] deg by at most
:data:`SLOPE_TOL_DEG` (float round-off of a degree/radian conversion), never more.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from metastable.terrain import SLOPE_MAX_DEG, SLOPE_MIN_DEG

STATE_DIM = 10
"""Length of a state x = [q1..q5, dq1..dq5] (SPEC.md section 2)."""
CONTROLLERS = (1, 2)
"""The controllers zeta_1 and zeta_2 as named in the paper."""
SLOPE_TOL_DEG = 1e-9
"""How far [deg] a slope may lie outside [-10, 10] deg and still count as inside (round-off)."""

__all__ = ["STATE_DIM", "CONTROLLERS", "SLOPE_TOL_DEG", "state", "states", "slope_deg", "slope_rad",
           "slopes_rad", "slopes_deg", "controller", "controllers", "step_batch_arguments"]


def state(value, name: str = "pre-impact state") -> np.ndarray:
    """A state x = [q1..q5 [rad], dq1..dq5 [rad/s]] as float64 of shape (10,).

    Parameters
    ----------
    value : array_like
        Ten finite numbers.
    name : str
        What the value is, for the error message.

    Raises
    ------
    ValueError
        Not ten numbers, or a non-finite entry (the message lists its positions).
    """
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {STATE_DIM} numbers (q1..q5 [rad], dq1..dq5 [rad/s])") from None
    if a.ndim != 1 or a.shape[0] != STATE_DIM:
        raise ValueError(f"{name} must have {STATE_DIM} values (q1..q5, dq1..dq5), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = [i for i in range(STATE_DIM) if not math.isfinite(a[i])]
        raise ValueError(f"{name} has non-finite values at positions {bad}")
    return a


def states(value, name: str = "states") -> np.ndarray:
    """States as a C-contiguous float64 array of shape (K, 10); non-finite rows are allowed.

    Batch kernels return NaN rows for failed steps and accept them back (they fail at once), so
    only the shape is checked here.
    """
    try:
        a = np.ascontiguousarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (K, {STATE_DIM}) array of numbers") from None
    if a.ndim != 2 or a.shape[1] != STATE_DIM:
        raise ValueError(f"{name} must have shape (K, {STATE_DIM}), got {a.shape}")
    return a


def _number(value, name: str, unit: str) -> float:
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a number [{unit}], got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number [{unit}], got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r} {unit}")
    return v


def _check_range_deg(deg: float, name: str, rad: float | None = None) -> None:
    if deg < SLOPE_MIN_DEG - SLOPE_TOL_DEG or deg > SLOPE_MAX_DEG + SLOPE_TOL_DEG:
        shown = f"{deg:g} deg" if rad is None else f"{deg:g} deg ({rad:g} rad)"
        raise ValueError(f"{name} {shown} is outside the slope set's range "
                         f"[{SLOPE_MIN_DEG:g}, {SLOPE_MAX_DEG:g}] deg")


def slope_deg(value, name: str = "slope") -> float:
    """A slope gamma [deg] (positive uphill) as float, within the slope set's range (eq. 16)."""
    v = _number(value, name, "deg")
    _check_range_deg(v, name)
    return v


def slope_rad(value, name: str = "slope") -> float:
    """A slope gamma [rad] (positive uphill) as float, within the slope set's range (eq. 16)."""
    v = _number(value, name, "rad")
    _check_range_deg(math.degrees(v), name, v)
    return v


def _slopes(value, n: int, name: str, unit: str) -> np.ndarray:
    try:
        a = np.ascontiguousarray(np.broadcast_to(np.asarray(value, dtype=float), (n,)))
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or {n} numbers [{unit}]") from None
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite and within the slope set's range "
                         f"[{SLOPE_MIN_DEG:g}, {SLOPE_MAX_DEG:g}] deg")
    deg = np.degrees(a) if unit == "rad" else a
    if np.any(deg < SLOPE_MIN_DEG - SLOPE_TOL_DEG) or np.any(deg > SLOPE_MAX_DEG + SLOPE_TOL_DEG):
        worst = float(deg[np.argmax(np.abs(deg))])
        raise ValueError(f"{name} must be within the slope set's range [{SLOPE_MIN_DEG:g}, "
                         f"{SLOPE_MAX_DEG:g}] deg; {worst:g} deg is outside the slope set")
    return a


def slopes_rad(value, n: int, name: str = "slopes_rad") -> np.ndarray:
    """Slopes [rad] as a C-contiguous float64 array of shape (n,) (a scalar broadcasts)."""
    return _slopes(value, n, name, "rad")


def slopes_deg(value, n: int, name: str = "slopes_deg") -> np.ndarray:
    """Slopes [deg] as a C-contiguous float64 array of shape (n,) (a scalar broadcasts)."""
    return _slopes(value, n, name, "deg")


def controller(value) -> int:
    """A controller as the int 1 or 2 (zeta_1, zeta_2).

    Accepted: the integers 1 and 2 (Python or numpy), floats equal to them, and text naming them
    as a decimal number (``"2"``, ``"2.0"``). Refused, with the value in the message: anything
    else, including booleans and 1.5.
    """
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"unknown controller {value!r}: controller must be 1 or 2")
    if isinstance(value, numbers.Integral):
        c = int(value)
    else:
        try:
            f = float(value.strip() if isinstance(value, str) else value)
        except (TypeError, ValueError, AttributeError):
            raise ValueError(f"unknown controller {value!r}: controller must be 1 or 2") from None
        if not math.isfinite(f) or f != int(f):
            raise ValueError(f"unknown controller {value!r}: controller must be 1 or 2")
        c = int(f)
    if c not in CONTROLLERS:
        raise ValueError(f"unknown controller {value!r}: controller must be 1 or 2")
    return c


def controllers(value, n: int, name: str = "controllers") -> np.ndarray:
    """Controllers as a C-contiguous array of shape (n,), every entry 1 or 2 (a scalar broadcasts)."""
    a = np.ascontiguousarray(np.broadcast_to(np.asarray(value), (n,)))
    if not np.all(np.isin(a, CONTROLLERS)):
        bad = sorted(set(np.unique(a).tolist()) - set(CONTROLLERS))
        raise ValueError(f"{name} must be 1 or 2, got {bad}")
    return a


def step_batch_arguments(states_, slopes_rad_, controllers_):
    """The arguments of a batch of steps: (X (K, 10), slopes (K,) [rad], controllers (K,))."""
    X = states(states_)
    K = X.shape[0]
    return X, slopes_rad(slopes_rad_, K), controllers(controllers_, K)
