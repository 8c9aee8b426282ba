"""JSON helpers shared by the tools that write results for people and programs."""

from __future__ import annotations

import json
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


def file_metadata(raw, where: str, file_format: str, error: type) -> dict:
    """The JSON metadata stored in a file of ``file_format`` (a mesh, a policy table), as a dict.

    ``raw`` is the stored string (or 0-d array of it); ``where`` names the file in messages. Raises
    ``error`` (the format's own exception class) when the text is not JSON, is nested too deeply to
    parse, is not an object, or says another format.
    """
    try:
        meta = json.loads(str(raw))
    except json.JSONDecodeError as exc:
        raise error(f"{where}: metadata is not valid JSON ({exc.msg})") from None
    except (RecursionError, ValueError):
        raise error(f"{where}: metadata is not valid JSON") from None
    if not isinstance(meta, dict) or meta.get("format") != file_format:
        raise error(f"{where}: not a {file_format} file")
    return meta
