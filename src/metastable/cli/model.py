"""Sub-commands on the model itself: step (the step map h), gait, walk (Table III), identify."""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from metastable import _validate
from metastable.cli._common import (EXIT_BAD_INPUT, EXIT_OK, CliError, add_config_argument, controller_arg,
                                    engine_from_cli, integer_arg, load_config, number_arg, parse_state,
                                    print_json, slope_rad_from_deg)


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
    state = obj["state"]
    if not isinstance(state, list) or not all(_is_number(v) for v in state):
        raise ValueError("state must be a list of 10 numbers")
    try:
        x = _validate.state([float(v) for v in state], "state")
    except OverflowError:
        raise ValueError("state has a number too large for a float") from None
    slope = obj["slope_deg"]
    if not _is_number(slope):
        raise ValueError("slope_deg must be a number")
    try:
        s = math.radians(_validate.slope_deg(float(slope), "slope_deg"))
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
    from metastable.io.safeio import PathError, check_input_file
    from metastable.dynamics.step import FAILURE_REASONS, step, step_batch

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
                        print_json({"line": m, "error": err})
                    else:
                        print_json(results[m])
    except OSError as exc:
        raise CliError(f"cannot read {a.jsonl}: {exc.strerror}") from None
    finally:
        if close:
            os.close(fd)
    return EXIT_BAD_INPUT if any_error else EXIT_OK


def cmd_step(a) -> int:
    """``metastable step``: one step of the map h (--state/--slope-deg/--controller) or many (--jsonl)."""
    from metastable.dynamics.step import step

    cfg = load_config(a.config)
    if a.jsonl is None:
        if a.state is None or a.slope_deg is None or a.controller is None:
            raise CliError("give --state, --slope-deg and --controller, or --jsonl FILE")
        res = step(parse_state(a.state), slope_rad_from_deg(a.slope_deg), controller_arg(a.controller), cfg,
                   trajectory=a.trajectory)
        print_json(_step_result_dict(res, a.trajectory))
        return 0
    return _step_jsonl(a, cfg)


# ----------------------------------------------------------------------------- gait

def cmd_gait(a) -> int:
    """``metastable gait``: a controller's period-one gait on one slope, or on every slope (--scan)."""
    from metastable.dynamics.gait import GaitNotFound, find_gait_continued

    cfg = load_config(a.config)
    if a.scan:
        return _gait_scan(a, cfg)
    if a.slope_deg is None:
        raise CliError("give --slope-deg G, or --scan for every slope of S")
    try:
        g = find_gait_continued(controller_arg(a.controller), slope_rad_from_deg(a.slope_deg), cfg)
    except GaitNotFound as exc:
        raise CliError(str(exc)) from None
    d = g.to_dict()
    print_json(d)
    return 0


def _gait_scan(a, cfg) -> int:
    from metastable.dynamics.gait import slope_scan
    from metastable.analysis.identify import format_ranges
    from metastable.terrain import SLOPES_DEG

    c = controller_arg(a.controller)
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
    print_json({"controller": c, "stable_slopes_deg": stable, "stable_ranges_deg": format_ranges(stable, 0.25),
                 "slopes": rows})
    return 0


# ----------------------------------------------------------------------------- walk
def cmd_walk(a) -> int:
    """``metastable walk``: full-model Monte Carlo walks on N(mean, sigma^2) terrain (Table III)."""
    from metastable.analysis.montecarlo import parse_controller_choice, walk_monte_carlo

    cfg = load_config(a.config)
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
    with engine_from_cli(a) as engine:
        stats = walk_monte_carlo(c, a.mean_deg, a.sigma_deg, a.runs, a.seed, a.max_steps, cfg,
                                 progress=not a.no_progress, step_fn=engine)
    d = stats.to_dict()
    d.update({"controller": c, "mean_deg": a.mean_deg, "sigma_deg": a.sigma_deg, "seed": a.seed,
              "max_steps": a.max_steps})
    print_json(d)
    return 0


# ----------------------------------------------------------------------------- identify

def cmd_identify(a) -> int:
    """``metastable identify``: the option-switch gait study, --table3, or --fit (issue F)."""
    from metastable.analysis.identify import run_study, summary_markdown
    from metastable.io.safeio import check_output_file

    if a.fit:
        return cmd_identify_fit(a)
    check_output_file(a.out, "--out")
    if a.table3:
        return _identify_table3(a)
    res = run_study(a.variants, a.out)
    print(summary_markdown(res))
    return 0


def _identify_table3(a) -> int:
    """``identify --table3``: Table III's five full-model Monte Carlo cases under each variant."""
    from metastable.analysis.identify import VARIANTS, table3_markdown, table3_variant
    from metastable.io.safeio import atomic_write_text

    if a.runs < 1 or a.max_steps < 1:
        raise CliError("--runs and --max-steps must be >= 1")
    results = []
    for name in (a.variants or list(VARIANTS)):
        results.append(table3_variant(name, VARIANTS[name], runs=a.runs, seed=a.seed, max_steps=a.max_steps))
        print(table3_markdown(results[-1:]).splitlines()[-1], file=sys.stderr, flush=True)
        atomic_write_text(a.out, json.dumps(results, indent=1))
    print(table3_markdown(results))
    return 0


def cmd_identify_fit(a) -> int:
    """``identify --fit``: evaluate the candidate readings against the paper's facts (resumable)."""
    from metastable.analysis.identify import default_fit_candidates, fit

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
    print_json({"results_file": str(out), "evaluated": len(results), "best": rows})
    return 0



# ----------------------------------------------------------------------------- precompile

def cmd_precompile(a) -> int:
    """``precompile``: load (compiling on first use) the kernels a walk's simulator needs."""
    import time

    from metastable import online
    from metastable.config import ModelConfig
    from metastable.viewer import robot

    t0 = time.perf_counter()
    config, path = None, None
    if a.policy is None:  # the model the walk simulates is the table's (its start gait is cached per model)
        path = next((c for c in online.default_policy_candidates() if c.is_file()), None)
    elif a.policy != "none":
        path = Path(a.policy)
    if path is not None:
        from metastable.io.policy_table import PolicyTableError, load_policy_table

        try:
            mc = load_policy_table(path, build_index=False).metadata.get("model_config")
        except PolicyTableError as exc:
            raise CliError(str(exc)) from None
        config = ModelConfig.from_dict(mc) if isinstance(mc, dict) else None
    session = online.SimulatorSession.from_gait(1, 0.0, config, trajectory=True)
    t_gait = time.perf_counter() - t0
    t_step = session.warm_up()
    t_motion = robot.load_kernels()
    from metastable import walk_kernels_marker

    cache = os.environ.get("NUMBA_CACHE_DIR", "")
    marker = walk_kernels_marker()
    if os.path.isdir(os.path.dirname(marker)):  # numba made it: the kernels are on disk
        try:
            Path(marker).write_text(json.dumps({"finished": time.time()}) + "\n")
        except OSError as exc:
            print(f"metastable precompile: warning: cannot write {marker} ({exc})", file=sys.stderr)
            marker = None
    else:
        marker = None
    print_json({"numba_cache": cache, "marker": marker, "start_gait_s": round(t_gait, 3), "step_map_s": round(t_step, 3),
                "motion_sampler_s": round(t_motion, 3), "total_s": round(time.perf_counter() - t0, 3)})
    return EXIT_OK


def register(sub) -> None:
    """Add step, gait, walk, identify and precompile to the sub-command parsers ``sub``."""
    from metastable.analysis.identify import VARIANTS
    from metastable.engine import add_engine_arguments

    p = sub.add_parser("step", help="one step of the full-model map x[n+1] = h(x[n], slope, controller)",
                       description="One step of the full-model map. Prints one JSON object per step.")
    p.add_argument("--state", metavar="Q1,...,DQ5", help="pre-impact state: 10 comma-separated values [rad, rad/s]")
    p.add_argument("--slope-deg", type=number_arg, metavar="G", help="slope of the step [deg], in [-10, 10]")
    p.add_argument("--controller", metavar="{1,2}", help="controller 1 or 2")
    p.add_argument("--jsonl", metavar="FILE", help="read one request per line ({state, slope_deg, controller}); '-' = stdin")
    p.add_argument("--trajectory", action="store_true",
                   help="add post_impact_state and the swing phase at every integrator step (t, q, dq, ddq, u, grf)")
    add_config_argument(p)
    p.set_defaults(func=cmd_step)

    p = sub.add_parser("gait", help="period-one gait of a controller on a constant slope",
                       description="Fixed point of the step map by walking and Newton's method; prints JSON.")
    p.add_argument("--controller", required=True, metavar="{1,2}")
    p.add_argument("--slope-deg", type=number_arg, metavar="G")
    p.add_argument("--scan", action="store_true",
                   help="every slope of S by continuation: prints the stable slopes and per-slope gaits")
    add_config_argument(p)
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
    add_config_argument(p)
    add_engine_arguments(p)
    p.set_defaults(func=cmd_walk)

    p = sub.add_parser("precompile", help="compile (once per source change) the numba kernels a walk's simulator uses",
                       description="Load the step map's and the motion sampler's numba kernels, compiling them "
                       "into numba's cache when the sources changed (about a minute), and the start gait of the "
                       "policy table's model. scripts/setup.sh runs it, so that the first walk starts at once. "
                       "Prints the times as JSON.")
    p.add_argument("--policy", metavar="PATH", help="policy table whose model the walk simulates (default: the "
                   "default table; 'none' = the default model)")
    p.set_defaults(func=cmd_precompile)

    p = sub.add_parser("identify", help="model identification study (gaits of every model variant)",
                       description="Scan the named model variants and both controllers' gaits over constant slopes.")
    p.add_argument("--out", default="identification.json", metavar="FILE")
    p.add_argument("--variants", nargs="*", choices=sorted(VARIANTS))
    p.add_argument("--fit", action="store_true",
                   help="identification as estimation: score candidate readings of the published parameters "
                   "against the paper's facts (flat gaits, |P_i| = 65, Table III); resumable, results as JSON lines "
                   "in --out (default identification_fit.jsonl)")
    p.add_argument("--table3", action="store_true",
                   help="run Table III's five full-model Monte Carlo cases under each variant instead of the gait "
                   "scan (results as JSON in --out, a markdown table on stdout)")
    p.add_argument("--candidates", metavar="FILE", help="with --fit: JSON list of ModelConfig changes to score "
                   "(default: the built-in search of docs/model_identification.md)")
    p.add_argument("--runs", type=integer_arg, default=100, metavar="N", help="with --fit or --table3: walks per Table III case")
    p.add_argument("--seed", type=integer_arg, default=2013, metavar="K")
    p.add_argument("--max-steps", type=integer_arg, default=3000, metavar="L", help="with --fit or --table3: censoring limit per walk")
    p.add_argument("--top", type=integer_arg, default=5, metavar="N", help="with --fit: candidates to print")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_identify)
