"""What every ``metastable`` sub-command shares: the error contract, argument types, loaders.

A user error raises :class:`CliError` and ends the command with one line on stderr and exit
status 2 (README.md, "Exit codes"); :func:`run_command` maps every other way a command can end
to its exit code. Values are checked by :mod:`metastable._validate`, as in the library and nodes.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys

import numpy as np


from metastable import _validate
from metastable.io.jsonio import jsonable

class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2  # documented in README.md ("Exit codes")

# A decimal number as people write it: no digit-group underscores ("1_0" is not 10), no hex.
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")


class OneLineParser(argparse.ArgumentParser):
    """argparse with the project's error contract: a bad argument is one line on stderr (no usage
    block) and exit status 2; sub-command parsers inherit it."""

    def error(self, message):
        """Report a bad argument in one line (no usage block) and exit with status 2."""
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def parse_number(text: str, name: str = "value", *, finite: bool = True) -> float:
    """A float from ``text`` or ValueError naming ``name``: plain decimal notation only (``1_0``,
    ``0x1``, empty text are refused); with ``finite`` also nan and inf."""
    t = str(text).strip()
    if not _NUMBER.fullmatch(t):
        if not finite and t.lower().lstrip("+-") in ("nan", "inf", "infinity"):
            return float(t)
        raise ValueError(f"{name} must be a finite number, got {text!r}")
    v = float(t)
    if finite and not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {text!r}")
    return v


def number_arg(text: str) -> float:
    """argparse ``type=``: a finite decimal number (see :func:`parse_number`)."""
    try:
        return parse_number(text, "the value")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def integer_arg(text: str) -> int:
    """argparse ``type=``: a decimal integer without digit-group underscores."""
    t = str(text).strip()
    if not re.fullmatch(r"[+-]?\d+", t) or len(t) > 19:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}")
    return int(t)


def load_config(path):
    """The model config of ``--config FILE`` (the default model when None); CliError if unusable."""
    from metastable.config import DEFAULT_CONFIG, ModelConfig
    from metastable.io.safeio import PathError, check_input_file

    if path is None:
        return DEFAULT_CONFIG
    try:
        check_input_file(path, "model config file")
        return ModelConfig.from_file(path)
    except UnicodeDecodeError:
        raise CliError(f"model config file {path} is not text (not UTF-8 JSON)") from None
    except (PathError, ValueError, TypeError) as exc:
        raise CliError(str(exc)) from None



def parse_state(text: str) -> np.ndarray:
    """``--state``: ten comma-separated numbers [rad, rad/s] as float64 (10,); CliError if not."""
    parts = text.replace(" ", "").split(",")
    if len(parts) != 10:
        raise CliError(f"--state must have 10 values (comma-separated numbers), got {len(parts)} field(s) "
                       f"in {text!r}")
    vals = []
    for i, p in enumerate(parts):
        try:
            vals.append(parse_number(p, "", finite=False))
        except ValueError:
            raise CliError(f"--state field {i + 1} is {p!r}, not a number (10 comma-separated numbers "
                           "expected)") from None
    try:
        return _validate.state(vals, "--state")
    except ValueError as exc:
        raise CliError(str(exc)) from None


def slope_rad_from_deg(slope_deg) -> float:
    """A user's slope [deg] as radians, within the slope set's range; CliError if not."""
    try:
        return math.radians(_validate.slope_deg(slope_deg))
    except ValueError as exc:
        raise CliError(str(exc)) from None


def controller_arg(value) -> int:
    """A user's controller as the int 1 or 2; CliError if not."""
    try:
        return _validate.controller(value)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def print_json(obj, fh=None) -> None:
    """Write ``obj`` as one line of strict JSON (non-finite floats as null) and flush."""
    fh = fh or sys.stdout
    fh.write(json.dumps(jsonable(obj), allow_nan=False) + "\n")
    fh.flush()


def engine_from_cli(a):
    """The step engine chosen by --engine/--ray-address (metastable.engine); CliError if unusable."""
    from metastable.engine import EngineError, engine_from_args

    try:
        return engine_from_args(a)
    except (ValueError, EngineError) as exc:
        raise CliError(str(exc)) from None


def add_config_argument(p, help_text="JSON file of model options (metastable.config.ModelConfig)") -> None:
    """The ``--config FILE`` option every model-dependent command takes."""
    p.add_argument("--config", metavar="FILE", help=help_text)


def run_command(prog: str, func, *args) -> int:
    """Run a command's function and turn every way it can end into an exit code (README.md).

    0 ok; 2 bad input or environment (CliError, an unusable path, a file system that refuses
    the write -- read-only, full, missing -- reported in one line); 1 anything else, also in one
    line (``METASTABLE_TRACEBACK=1`` prints the traceback as well, for bug reports).
    """
    from metastable.io.safeio import PathError, os_error_line

    try:
        return int(func(*args) or 0)
    except (CliError, PathError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BrokenPipeError:
        return EXIT_OK
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        print(f"{prog}: error: {os_error_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except MemoryError:
        print(f"{prog}: error: out of memory", file=sys.stderr)
        return EXIT_FAILED
    except Exception as exc:  # noqa: BLE001 - a bug: still one line, the traceback on request
        if os.environ.get("METASTABLE_TRACEBACK"):
            import traceback
            traceback.print_exc()
        print(f"{prog}: internal error: {type(exc).__name__}: {exc} (METASTABLE_TRACEBACK=1 shows where)",
              file=sys.stderr)
        return EXIT_FAILED
