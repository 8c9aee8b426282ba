"""JSON helpers shared by the tools that write results for people and programs."""

from __future__ import annotations

import math

import numpy as np


def jsonable(obj):
    """``obj`` made strict-JSON-safe, recursively.

    Non-finite floats (JSON has no NaN or infinity) become None; numpy scalars become Python
    numbers and booleans; dicts, lists and tuples are converted element by element (tuples become
    lists). Anything else is returned as it is.
    """
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj
