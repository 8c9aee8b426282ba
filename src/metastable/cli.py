"""The ``metastable`` command line.

Every sub-command has ``--help``. Controllers are named 1 and 2 as in the paper; slopes are in
degrees at this edge and radians inside the library. Bad input exits with status 2 and a one-line
message naming the problem.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def _load_config(path):
    from .config import DEFAULT_CONFIG, ModelConfig

    if path is None:
        return DEFAULT_CONFIG
    try:
        return ModelConfig.from_file(path)
    except (ValueError, TypeError) as exc:
        raise CliError(str(exc)) from None


def _parse_state(text: str) -> np.ndarray:
    from .step import validate_state

    parts = [p for p in text.replace(" ", "").split(",") if p != ""]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise CliError(f"--state must be 10 comma-separated numbers, got {text!r}") from None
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

def _jsonl_request(line: str):
    try:
        obj = json.loads(line)
    except json.JSONDecodeError as exc:
        raise ValueError(f"malformed JSON: {exc.msg}") from None
    if not isinstance(obj, dict):
        raise ValueError("each line must be a JSON object with keys state, slope_deg, controller")
    missing = [k for k in ("state", "slope_deg", "controller") if k not in obj]
    if missing:
        raise ValueError(f"missing key(s) {missing}")
    from .control import validate_controller
    from .step import validate_state
    from .terrain import validate_slope_deg

    state = obj["state"]
    if not isinstance(state, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in state):
        raise ValueError("state must be a list of 10 numbers")
    x = validate_state(state, "state")
    if isinstance(obj["slope_deg"], bool) or not isinstance(obj["slope_deg"], (int, float)):
        raise ValueError("slope_deg must be a number")
    s = math.radians(validate_slope_deg(obj["slope_deg"]))
    c = validate_controller(obj["controller"])
    return x, s, c


def cmd_step(a) -> int:
    from .step import FAILURE_REASONS, step, step_batch

    cfg = _load_config(a.config)
    if a.jsonl is None:
        if a.state is None or a.slope_deg is None or a.controller is None:
            raise CliError("give --state, --slope-deg and --controller, or --jsonl FILE")
        res = step(_parse_state(a.state), _slope_rad(a.slope_deg), _controller(a.controller), cfg,
                   trajectory=a.trajectory)
        _print_json(_step_result_dict(res, a.trajectory))
        return 0
    if a.jsonl == "-":
        lines = sys.stdin.read().splitlines()
    else:
        try:
            with open(a.jsonl) as fh:
                lines = fh.read().splitlines()
        except OSError as exc:
            raise CliError(f"cannot read {a.jsonl}: {exc.strerror}") from None
    requests = []
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            requests.append((n, _jsonl_request(line), None))
        except ValueError as exc:
            requests.append((n, None, str(exc)))
    good = [r for r in requests if r[1] is not None]
    results = {}
    if good and not a.trajectory:
        X = np.array([r[1][0] for r in good])
        S = np.array([r[1][1] for r in good])
        C = np.array([r[1][2] for r in good])
        nxt, codes, dur, lengths = step_batch(X, S, C, cfg)
        for k, (n, _, _) in enumerate(good):
            failed = bool(codes[k] != 0)
            results[n] = {"failed": failed, "reason": FAILURE_REASONS[int(codes[k])] if failed else None,
                          "next_state": None if failed else [float(v) for v in nxt[k]],
                          "duration_s": float(dur[k]), "step_length_m": float(lengths[k])}
    elif good:
        for n, (x, s, c), _ in good:
            results[n] = _step_result_dict(step(x, s, c, cfg, trajectory=True), True)
    for n, req, err in requests:
        if req is None:
            _print_json({"line": n, "error": err})
        else:
            _print_json(results[n])
    return 0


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
    stats = walk_monte_carlo(c, a.mean_deg, a.sigma_deg, a.runs, a.seed, a.max_steps, cfg,
                             progress=not a.no_progress)
    d = stats.to_dict()
    d.update({"controller": c, "mean_deg": a.mean_deg, "sigma_deg": a.sigma_deg, "seed": a.seed,
              "max_steps": a.max_steps})
    _print_json(d)
    return 0


# ----------------------------------------------------------------------------- identify

def cmd_identify(a) -> int:
    from .identify import run_study, summary_markdown

    if a.fit:
        return cmd_identify_fit(a)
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

    ap = argparse.ArgumentParser(prog="metastable", description="Switching policies for metastable walking "
                                 "of a five-link biped: step map, gaits, Monte Carlo, meshing, MFPT, policies.")
    ap.add_argument("--version", action="version", version=f"metastable {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    def add_config(p):
        p.add_argument("--config", metavar="FILE", help="JSON file of model options (metastable.config.ModelConfig)")

    p = sub.add_parser("step", help="one step of the full-model map x[n+1] = h(x[n], slope, controller)",
                       description="One step of the full-model map. Prints one JSON object per step.")
    p.add_argument("--state", metavar="Q1,...,DQ5", help="pre-impact state: 10 comma-separated values [rad, rad/s]")
    p.add_argument("--slope-deg", type=float, metavar="G", help="slope of the step [deg], in [-10, 10]")
    p.add_argument("--controller", metavar="{1,2}", help="controller 1 or 2")
    p.add_argument("--jsonl", metavar="FILE", help="read one request per line ({state, slope_deg, controller}); '-' = stdin")
    p.add_argument("--trajectory", action="store_true",
                   help="add post_impact_state and the swing phase at every integrator step (t, q, dq, ddq, u, grf)")
    add_config(p)
    p.set_defaults(func=cmd_step)

    p = sub.add_parser("gait", help="period-one gait of a controller on a constant slope",
                       description="Fixed point of the step map by walking and Newton's method; prints JSON.")
    p.add_argument("--controller", required=True, metavar="{1,2}")
    p.add_argument("--slope-deg", type=float, metavar="G")
    p.add_argument("--scan", action="store_true",
                   help="every slope of S by continuation: prints the stable slopes and per-slope gaits")
    add_config(p)
    p.set_defaults(func=cmd_gait)

    p = sub.add_parser("walk", help="full-model Monte Carlo: steps to failure on random terrain",
                       description="Steps to failure (including the failing step) when each step's slope is "
                       "N(mean, sigma^2) deg snapped to the slope set. Prints JSON; progress on stderr.")
    p.add_argument("--controller", required=True, metavar="{1,2,random}")
    p.add_argument("--mean-deg", type=float, required=True, metavar="M")
    p.add_argument("--sigma-deg", type=float, required=True, metavar="S")
    p.add_argument("--runs", type=int, default=100, metavar="N")
    p.add_argument("--seed", type=int, default=0, metavar="K")
    p.add_argument("--max-steps", type=int, default=100_000, metavar="L", help="censoring limit per run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config(p)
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
    p.add_argument("--runs", type=int, default=100, metavar="N", help="with --fit: walks per Table III case")
    p.add_argument("--seed", type=int, default=2013, metavar="K")
    p.add_argument("--max-steps", type=int, default=3000, metavar="L", help="with --fit: censoring limit per walk")
    p.add_argument("--top", type=int, default=5, metavar="N", help="with --fit: candidates to print")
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

        return int(inspect_main(argv[1:]) or 0)
    if argv[:1] == ["replay"]:  # publishes to ROS: lives in the node stack (metastable_launch.replay)
        try:
            from metastable_launch.replay import main as replay_main
        except ImportError as exc:
            print(f"metastable replay: error: the ROS node stack is not installed ({exc}); "
                  "run scripts/setup.sh", file=sys.stderr)
            return 2
        return int(replay_main(argv[1:]) or 0)
    ap = build_parser()
    a = ap.parse_args(argv)
    try:
        return a.func(a)
    except CliError as exc:
        print(f"metastable {a.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
