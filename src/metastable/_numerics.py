"""Elementwise functions whose last bits do not depend on the CPU they run on.

numpy dispatches ``np.exp`` on float64 to its own SIMD implementation on CPUs with AVX-512 and to
the C library's ``exp`` elsewhere, and the two differ in the last bit for some arguments. That is
enough to change a value-iteration tie or a digest between two machines of the same cloud, so the
terrain's slope law and the kernel map's weights, from which every chain result follows, use the C
library's ``exp`` everywhere (Python's :func:`math.exp` for short arrays, the same function compiled
by numba for long ones; numba uses no vector maths library here).
"""

from __future__ import annotations

import functools
import math

import numpy as np

_SHORT = 4096


def exp(x) -> np.ndarray:
    """e**x elementwise, float64, by the C library's ``exp`` (numpy's CPU dispatch is not involved;
    the result is what this machine's libm gives, the same on machines with the same libm variant)."""
    a = np.ascontiguousarray(x, dtype=np.float64)
    if a.size <= _SHORT:
        return np.array([_exp1(v) for v in a.ravel().tolist()], dtype=np.float64).reshape(a.shape)
    out = np.empty_like(a)
    _exp_kernel()(a.reshape(-1), out.reshape(-1))
    return out


_EXP_MAX = 709.782712893384   # above this e**x overflows float64


def _exp1(v: float) -> float:
    return math.exp(v) if v <= _EXP_MAX else (math.inf if v == v else v)   # inf as np.exp, not OverflowError


@functools.cache
def _exp_kernel():
    """The numba loop, compiled on first use (importing the library does not import numba here)."""
    import numba as nb

    @nb.njit(cache=True)
    def _exp_into(x, out):
        for i in range(x.size):
            out[i] = math.exp(x[i])

    return _exp_into
