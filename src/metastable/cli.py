"""The ``metastable`` command line.

Every sub-command has ``--help``. Controllers are named 1 and 2 as in the paper; slopes are in
degrees at this edge and radians inside the library. Bad input exits with status 2 and a one-line
message naming the problem.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from pathlib import Path

import numpy as np


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2  # documented in README.md ("Exit codes")

# A decimal number as people write it: no digit-group underscores ("1_0" is not 10), no hex.
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")


class OneLineParser(argparse.ArgumentParser):
    """argparse with the project's error contract: a bad argument is one line on stderr (no usage
    block) and exit status 2; sub-command parsers inherit it."""

    def error(self, message):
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


def _load_config(path):
    from .config import DEFAULT_CONFIG, ModelConfig
    from .safeio import PathError, check_input_file

    if path is None:
        return DEFAULT_CONFIG
    try:
        check_input_file(path, "model config file")
        return ModelConfig.from_file(path)
    except UnicodeDecodeError:
        raise CliError(f"model config file {path} is not text (not UTF-8 JSON)") from None
    except (PathError, ValueError, TypeError) as exc:
        raise CliError(str(exc)) from None


def _parse_state(text: str) -> np.ndarray:
    from .step import validate_state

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
        return validate_state(vals, "--state")
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _slope_rad(slope_deg) -> float:
    from .terrain import validate_slope_deg

    try:
        return math.radians(validate_slope_deg(slope_deg))
    except (TypeError, ValueError) as exc:
        raise CliError(str(exc)) from None


def _controller(value) -> int:
    from .control import validate_controller

    try:
        return validate_controller(value)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def jsonable(obj):
    """Replace non-finite floats (no JSON for them) by None, recursively; numpy scalars to Python."""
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


def _print_json(obj, fh=None):
    fh = fh or sys.stdout
    fh.write(json.dumps(jsonable(obj), allow_nan=False) + "\n")
    fh.flush()


def _step_result_dict(res, trajectory: bool) -> dict:
    d = res.to_dict()
    if trajectory:
        d["post_impact_state"] = None if res.post_impact_state is None else [float(v) for v in res.post_impact_state]
        tr = res.trajectory or {}
        d["trajectory"] = {k: np.asarray(v).tolist() for k, v in tr.items()}
    return d


# ----------------------------------------------------------------------------- step

JSONL_MAX_LINE_BYTES = 1 << 20   # a request is ~300 bytes; longer lines are refused, not parsed
JSONL_BATCH = 256                # requests simulated together (all cores) at most


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _jsonl_request(line):
    """(state, slope [rad], controller) of one request line, or ValueError with the reason.

    ``line`` is the line's bytes (or text). Whatever the line holds -- invalid UTF-8, deep
    nesting, a 400-digit integer, NaN -- the answer is a value or a ValueError, never another
    exception.
    """
    if isinstance(line, bytes):
        try:
            line = line.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ValueError(f"line is not valid UTF-8 (byte {exc.start})") from None
    try:
        obj = json.loads(line)
    except json.JSONDecodeError as exc:
        raise ValueError(f"malformed JSON: {exc.msg}") from None
    except RecursionError:
        raise ValueError("malformed JSON: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise ValueError(f"malformed JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ValueError("each line must be a JSON object with keys state, slope_deg, controller")
    missing = [k for k in ("state", "slope_deg", "controller") if k not in obj]
    if missing:
        raise ValueError(f"missing key(s) {missing}")
    from .step import validate_state
    from .terrain import validate_slope_deg

    state = obj["state"]
    if not isinstance(state, list) or not all(_is_number(v) for v in state):
        raise ValueError("state must be a list of 10 numbers")
    try:
        x = validate_state([float(v) for v in state], "state")
    except OverflowError:
        raise ValueError("state has a number too large for a float") from None
    slope = obj["slope_deg"]
    if not _is_number(slope):
        raise ValueError("slope_deg must be a number")
    try:
        s = math.radians(validate_slope_deg(float(slope)))
    except OverflowError:
        raise ValueError(f"slope_deg {slope} is outside the slope set [-10, 10] deg") from None
    c = obj["controller"]
    if not isinstance(c, int) or isinstance(c, bool) or c not in (1, 2):
        raise ValueError(f"unknown controller {c!r}; expected 1 or 2")
    return x, s, c


def _jsonl_lines(fd: int):
    """Lines (bytes, without the newline) of a file descriptor as they arrive; only b"\\n" ends a
    line (U+2028 inside a string does not). Yields lists: every complete line available at once,
    so a slow producer gets its answers line by line. Over-long lines come as None."""
    buf = b""
    skipping = False  # inside an over-long line: drop bytes up to its newline
    while True:
        chunk = os.read(fd, 1 << 16)
        if not chunk:
            if buf or skipping:
                yield [None if skipping else buf]
            return
        buf += chunk
        out = []
        while True:
            i = buf.find(b"\n")
            if i < 0:
                break
            out.append(None if skipping else buf[:i])
            skipping = False
            buf = buf[i + 1:]
        if len(buf) > JSONL_MAX_LINE_BYTES:
            buf, skipping = b"", True
        if out:
            yield out


def _step_jsonl(a, cfg) -> int:
    """``step --jsonl``: one answer line per request line, in order, streamed as lines arrive."""
    from .safeio import PathError, check_input_file
    from .step import FAILURE_REASONS, step, step_batch

    if a.jsonl == "-":
        fd, close = sys.stdin.buffer.fileno(), False
    else:
        try:
            fd, close = os.open(check_input_file(a.jsonl, "--jsonl file"), os.O_RDONLY), True
        except PathError as exc:
            raise CliError(str(exc)) from None
        except OSError as exc:
            raise CliError(f"cannot read {a.jsonl}: {exc.strerror}") from None
    n = 0
    any_error = False
    try:
        for lines in _jsonl_lines(fd):
            for b0 in range(0, len(lines), JSONL_BATCH):
                batch = []
                for line in lines[b0:b0 + JSONL_BATCH]:
                    n += 1
                    if line is None:
                        batch.append((n, None, f"line longer than {JSONL_MAX_LINE_BYTES} bytes"))
                    elif line.strip():
                        try:
                            batch.append((n, _jsonl_request(line), None))
                        except ValueError as exc:
                            batch.append((n, None, str(exc)))
                good = [r for r in batch if r[1] is not None]
                results = {}
                if good and not a.trajectory:
                    X = np.array([r[1][0] for r in good])
                    S = np.array([r[1][1] for r in good])
                    C = np.array([r[1][2] for r in good])
                    nxt, codes, dur, lengths = step_batch(X, S, C, cfg)
                    for k, (m, _, _) in enumerate(good):
                        failed = bool(codes[k] != 0)
                        results[m] = {"failed": failed, "reason": FAILURE_REASONS[int(codes[k])] if failed else None,
                                      "next_state": None if failed else [float(v) for v in nxt[k]],
                                      "duration_s": float(dur[k]), "step_length_m": float(lengths[k])}
                elif good:
                    for m, (x, s, c), _ in good:
                        results[m] = _step_result_dict(step(x, s, c, cfg, trajectory=True), True)
                for m, req, err in batch:
                    if req is None:
                        any_error = True
                        _print_json({"line": m, "error": err})
                    else:
                        _print_json(results[m])
    except OSError as exc:
        raise CliError(f"cannot read {a.jsonl}: {exc.strerror}") from None
    finally:
        if close:
            os.close(fd)
    return EXIT_BAD_INPUT if any_error else EXIT_OK


def cmd_step(a) -> int:
    from .step import step

    cfg = _load_config(a.config)
    if a.jsonl is None:
        if a.state is None or a.slope_deg is None or a.controller is None:
            raise CliError("give --state, --slope-deg and --controller, or --jsonl FILE")
        res = step(_parse_state(a.state), _slope_rad(a.slope_deg), _controller(a.controller), cfg,
                   trajectory=a.trajectory)
        _print_json(_step_result_dict(res, a.trajectory))
        return 0
    return _step_jsonl(a, cfg)


# ----------------------------------------------------------------------------- gait

def cmd_gait(a) -> int:
    from .gait import GaitNotFound, find_gait_continued

    cfg = _load_config(a.config)
    if a.scan:
        return _gait_scan(a, cfg)
    if a.slope_deg is None:
        raise CliError("give --slope-deg G, or --scan for every slope of S")
    try:
        g = find_gait_continued(_controller(a.controller), _slope_rad(a.slope_deg), cfg)
    except GaitNotFound as exc:
        raise CliError(str(exc)) from None
    d = g.to_dict()
    _print_json(d)
    return 0


def _gait_scan(a, cfg) -> int:
    from .gait import slope_scan
    from .identify import _ranges
    from .terrain import SLOPES_DEG

    c = _controller(a.controller)
    gaits = slope_scan(c, np.deg2rad(SLOPES_DEG), cfg)
    rows = []
    for s, g in zip(SLOPES_DEG, gaits):
        row = {"slope_deg": float(s), "found": g is not None}
        if g is not None:
            row.update({"valid": g.valid, "stable": g.stable, "failure_reason": g.failure_reason,
                        "step_length_m": g.step_length_m, "step_time_s": g.step_time_s,
                        "speed_mps": g.speed_mps, "spectral_radius": g.spectral_radius,
                        "max_friction_ratio": g.max_friction_ratio})
        rows.append(row)
    stable = [r["slope_deg"] for r in rows if r.get("stable")]
    _print_json({"controller": c, "stable_slopes_deg": stable, "stable_ranges_deg": _ranges(stable, 0.25),
                 "slopes": rows})
    return 0


# ----------------------------------------------------------------------------- walk

def _engine(a):
    """The step engine chosen by --engine/--ray-address (metastable.engine); CliError if unusable."""
    from .engine import EngineError, engine_from_args

    try:
        return engine_from_args(a)
    except (ValueError, EngineError) as exc:
        raise CliError(str(exc)) from None


def cmd_walk(a) -> int:
    from .montecarlo import parse_controller_choice, walk_monte_carlo

    cfg = _load_config(a.config)
    try:
        c = parse_controller_choice(a.controller)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if not math.isfinite(a.mean_deg) or abs(a.mean_deg) > 10:
        raise CliError(f"--mean-deg must be within [-10, 10], got {a.mean_deg}")
    if not math.isfinite(a.sigma_deg) or a.sigma_deg < 0:
        raise CliError(f"--sigma-deg must be >= 0, got {a.sigma_deg}")
    if a.runs < 1 or a.max_steps < 1:
        raise CliError("--runs and --max-steps must be >= 1")
    with _engine(a) as engine:
        stats = walk_monte_carlo(c, a.mean_deg, a.sigma_deg, a.runs, a.seed, a.max_steps, cfg,
                                 progress=not a.no_progress, step_fn=engine)
    d = stats.to_dict()
    d.update({"controller": c, "mean_deg": a.mean_deg, "sigma_deg": a.sigma_deg, "seed": a.seed,
              "max_steps": a.max_steps})
    _print_json(d)
    return 0


# ----------------------------------------------------------------------------- identify

def cmd_identify(a) -> int:
    from .identify import run_study, summary_markdown
    from .safeio import check_output_file

    if a.fit:
        return cmd_identify_fit(a)
    check_output_file(a.out, "--out")
    res = run_study(a.variants, a.out)
    print(summary_markdown(res))
    return 0


def cmd_identify_fit(a) -> int:
    """``identify --fit``: evaluate the candidate readings against the paper's facts (resumable)."""
    from .identify import default_fit_candidates, fit

    if a.runs < 1 or a.max_steps < 1:
        raise CliError("--runs and --max-steps must be >= 1")
    if a.candidates:
        try:
            cands = json.loads(Path(a.candidates).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise CliError(f"--candidates {a.candidates}: cannot read a JSON list of candidates ({exc})") from None
        if not isinstance(cands, list) or not all(isinstance(c, dict) for c in cands):
            raise CliError(f"--candidates {a.candidates} must hold a JSON list of objects (ModelConfig changes)")
    else:
        cands = default_fit_candidates()
    out = Path(a.out if a.out != "identification.json" else "identification_fit.jsonl")
    results = fit(cands, out, runs=a.runs, seed=a.seed, max_steps=a.max_steps, progress=not a.no_progress)
    rows = [{"changes": r["changes"], "objective": r["objective"], "initial_set_size": r.get("initial_set_size"),
             "table3": [t["mean_steps"] for t in r.get("table3", [])]} for r in results[:a.top]]
    _print_json({"results_file": str(out), "evaluated": len(results), "best": rows})
    return 0


# ----------------------------------------------------------------------------- inspect

def cmd_inspect(a) -> int:
    from .recording import inspect_main

    return int(inspect_main(a.args) or 0)


# ----------------------------------------------------------------------------- parser

def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .engine import add_engine_arguments

    ap = OneLineParser(prog="metastable", description="Switching policies for metastable walking "
                                 "of a five-link biped: step map, gaits, Monte Carlo, meshing, MFPT, policies.")
    ap.add_argument("--version", action="version", version=f"metastable {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    def add_config(p):
        p.add_argument("--config", metavar="FILE", help="JSON file of model options (metastable.config.ModelConfig)")

    p = sub.add_parser("step", help="one step of the full-model map x[n+1] = h(x[n], slope, controller)",
                       description="One step of the full-model map. Prints one JSON object per step.")
    p.add_argument("--state", metavar="Q1,...,DQ5", help="pre-impact state: 10 comma-separated values [rad, rad/s]")
    p.add_argument("--slope-deg", type=number_arg, metavar="G", help="slope of the step [deg], in [-10, 10]")
    p.add_argument("--controller", metavar="{1,2}", help="controller 1 or 2")
    p.add_argument("--jsonl", metavar="FILE", help="read one request per line ({state, slope_deg, controller}); '-' = stdin")
    p.add_argument("--trajectory", action="store_true",
                   help="add post_impact_state and the swing phase at every integrator step (t, q, dq, ddq, u, grf)")
    add_config(p)
    p.set_defaults(func=cmd_step)

    p = sub.add_parser("gait", help="period-one gait of a controller on a constant slope",
                       description="Fixed point of the step map by walking and Newton's method; prints JSON.")
    p.add_argument("--controller", required=True, metavar="{1,2}")
    p.add_argument("--slope-deg", type=number_arg, metavar="G")
    p.add_argument("--scan", action="store_true",
                   help="every slope of S by continuation: prints the stable slopes and per-slope gaits")
    add_config(p)
    p.set_defaults(func=cmd_gait)

    p = sub.add_parser("walk", help="full-model Monte Carlo: steps to failure on random terrain",
                       description="Steps to failure (including the failing step) when each step's slope is "
                       "N(mean, sigma^2) deg snapped to the slope set. Prints JSON; progress on stderr.")
    p.add_argument("--controller", required=True, metavar="{1,2,random}")
    p.add_argument("--mean-deg", type=number_arg, required=True, metavar="M")
    p.add_argument("--sigma-deg", type=number_arg, required=True, metavar="S")
    p.add_argument("--runs", type=integer_arg, default=100, metavar="N")
    p.add_argument("--seed", type=integer_arg, default=0, metavar="K")
    p.add_argument("--max-steps", type=integer_arg, default=100_000, metavar="L", help="censoring limit per run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config(p)
    add_engine_arguments(p)
    p.set_defaults(func=cmd_walk)

    from .identify import VARIANTS

    p = sub.add_parser("identify", help="model identification study (gaits of every model variant)",
                       description="Scan the named model variants and both controllers' gaits over constant slopes.")
    p.add_argument("--out", default="identification.json", metavar="FILE")
    p.add_argument("--variants", nargs="*", choices=sorted(VARIANTS))
    p.add_argument("--fit", action="store_true",
                   help="identification as estimation: score candidate readings of the published parameters "
                   "against the paper's facts (flat gaits, |P_i| = 65, Table III); resumable, results as JSON lines "
                   "in --out (default identification_fit.jsonl)")
    p.add_argument("--candidates", metavar="FILE", help="with --fit: JSON list of ModelConfig changes to score "
                   "(default: the built-in search of docs/model_identification.md)")
    p.add_argument("--runs", type=integer_arg, default=100, metavar="N", help="with --fit: walks per Table III case")
    p.add_argument("--seed", type=integer_arg, default=2013, metavar="K")
    p.add_argument("--max-steps", type=integer_arg, default=3000, metavar="L", help="with --fit: censoring limit per walk")
    p.add_argument("--top", type=integer_arg, default=5, metavar="N", help="with --fit: candidates to print")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_identify)

    p = sub.add_parser("inspect", help="read a walk recording (MCAP / rosbag2 folder / run folder) back",
                       description="Per-step table (step, state, slope, choice, fall) of a recorded walk; "
                       "--plot FILE renders joint angles, slope and controller over steps. All options: "
                       "metastable inspect RECORDING --help.", add_help=False)
    p.add_argument("args", nargs=argparse.REMAINDER, help="RECORDING [--plot out.png] [--json] [--all] [--limit N]")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("replay", help="publish a walk recording back onto live ROS topics (with /clock)",
                       description="metastable replay RECORDING [--rate R]: every recorded message, paced by "
                       "sim time. All options: metastable replay RECORDING --help.", add_help=False)
    p.add_argument("args", nargs=argparse.REMAINDER, help="RECORDING [--rate R] [--namespace NS] ...")

    for register in _extra_commands():
        register(sub)
    return ap


def _extra_commands():
    """Sub-commands of the offline pipeline and the recording tools, registered when present."""
    regs = []
    try:
        from .pipeline_cli import register as reg_pipeline
        regs.append(reg_pipeline)
    except ImportError:
        pass
    return regs


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["inspect"]:  # the recording reader has its own parser (and --help)
        from .recording import inspect_main

        return run_command("metastable inspect", inspect_main, argv[1:])
    if argv[:1] == ["replay"]:  # publishes to ROS: lives in the node stack (metastable_launch.replay)
        try:
            from metastable_launch.replay import main as replay_main
        except ImportError as exc:
            print(f"metastable replay: error: the ROS node stack is not installed ({exc}); "
                  "run scripts/setup.sh", file=sys.stderr)
            return EXIT_BAD_INPUT
        return run_command("metastable replay", replay_main, argv[1:])
    ap = build_parser()
    try:
        a = ap.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a bad argument (already reported in one line)
        return int(exc.code or 0)
    return run_command(f"metastable {a.command}", a.func, a)


def run_command(prog: str, func, *args) -> int:
    """Run a command's function and turn every way it can end into an exit code (README.md).

    0 ok; 2 bad input or environment (CliError, an unusable path, a file system that refuses
    the write -- read-only, full, missing -- reported in one line); 1 anything else, also in one
    line (``METASTABLE_TRACEBACK=1`` prints the traceback as well, for bug reports).
    """
    from .safeio import PathError, os_error_line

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


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
