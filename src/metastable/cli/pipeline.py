"""Sub-commands of the offline pipeline: mesh, mfpt, policy, report, export.

    metastable mesh   --d-max D --out DIR            Algorithm 1 (two passes), checkpointed, resumable
    metastable mfpt   --mesh DIR/mesh.npz --policy 1|2|random|simple:G|avoid:G|FILE --mean-deg M
    metastable policy --mesh ... --kind optimal --mean-deg 0 --out table.npz
    metastable report --mesh ... --out DIR [--simulation FILE]
    metastable export --mesh ... --kind suggested --out policies/default.npz
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from metastable import paper, terrain
from metastable.cli import _common as cli
from metastable.io.safeio import check_output_dir, check_output_file


def _load_mesh(path, cfg):
    from metastable.analysis.mesh import MeshError, load_mesh

    try:
        return load_mesh(path, expected_model_hash=cfg.model_hash())
    except MeshError as exc:
        raise cli.CliError(str(exc)) from None
    except (ValueError, TypeError, KeyError, IndexError, AttributeError) as exc:  # arrays of odd shapes/types
        raise cli.CliError(f"mesh {path} is not a usable mesh file ({type(exc).__name__}: {exc})") from None


def _note(command: str):
    return lambda text: print(f"metastable {command}: note: {text}", file=sys.stderr, flush=True)


def _check_terrain_args(a) -> None:
    """--mean-deg, --sigma-deg (and --walkers) as the chain's slope law needs them: one line if not."""
    if not -10.0 <= a.mean_deg <= 10.0:
        raise cli.CliError(f"--mean-deg must be within [-10, 10], got {a.mean_deg:g}")
    if not a.sigma_deg > 0:
        raise cli.CliError(f"--sigma-deg must be > 0, got {a.sigma_deg:g}")
    if getattr(a, "walkers", 0) < 0:
        raise cli.CliError(f"--walkers must be >= 0, got {a.walkers}")


def _threshold(spec: str) -> float:
    """G of simple:G / avoid:G, a slope in degrees within [-10, 10.25]."""
    text = spec.split(":", 1)[1]
    try:
        g = cli.parse_number(text, f"the threshold of {spec.split(':', 1)[0]}:G")
    except ValueError as exc:
        raise cli.CliError(str(exc)) from None
    if not -10.0 <= g <= 10.25:
        raise cli.CliError(f"the threshold of {spec!r} must be within [-10, 10.25] deg")
    return g


# ----------------------------------------------------------------------------- mesh

def cmd_mesh(a) -> int:
    """``metastable mesh``: Algorithm 1 (two passes), checkpointed and resumable, into ``--out``."""
    from metastable.dynamics.gait import initial_mesh_states
    from metastable.analysis.mesh import (RAW_SCRATCH_NAME, MeshError, raw_successors_path, save_mesh, save_raw_successors,
                                          two_pass_mesh)
    cfg = cli.load_config(a.config)
    if not (a.d_max > 0 and math.isfinite(a.d_max)):
        raise cli.CliError(f"--d-max must be a positive number, got {a.d_max}")
    if a.d_max_first is not None and not a.d_max_first > 0:
        raise cli.CliError(f"--d-max-first must be a positive number, got {a.d_max_first}")
    if a.initial_steps < 1 or a.max_states < 1 or not a.checkpoint_every > 0:
        raise cli.CliError("--initial-steps, --max-states and --checkpoint-every must be positive")
    engine = cli.engine_from_cli(a)   # before any work: a bad --ray-address fails in seconds, not after the initial set
    out = check_output_dir(a.out, "--out folder", note=_note("mesh"))
    t0 = time.time()
    init_file = out / "initial_states.npz"
    if init_file.exists():
        with np.load(init_file, allow_pickle=False) as z:
            P0 = z["states"]
    else:
        print("initial set P_i: walking 100 steps per (controller, slope of S) ...", file=sys.stderr, flush=True)
        P0, meta = initial_mesh_states(cfg, steps=a.initial_steps)
        np.savez(init_file, states=P0)
    print(f"initial set: {len(P0)} states ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    with engine:
        try:
            first, final = two_pass_mesh(P0, a.d_max, cfg, d_max_first=a.d_max_first, checkpoint_dir=out, weights=a.weights,
                                         progress=not a.no_progress, max_states=a.max_states,
                                         checkpoint_every_s=a.checkpoint_every, step_fn=engine,
                                         keep_raw_successors=not a.no_raw_successors)
        except MeshError as exc:
            raise cli.CliError(str(exc)) from None
        final.metadata["engine"] = engine.describe()
    final.metadata["initial_set_size"] = int(len(P0))
    final.metadata["total_wall_s"] = round(time.time() - t0, 1)
    save_mesh(out / "mesh_pass1.npz", first)
    p = save_mesh(out / "mesh.npz", final)
    if final.raw_next is not None:
        try:
            save_raw_successors(raw_successors_path(p), final.raw_next, cfg.model_hash(), source="mesh build")
            (out / RAW_SCRATCH_NAME).unlink(missing_ok=True)
        except OSError as exc:
            print(f"could not save the raw successors beside the mesh: {exc}", file=sys.stderr)
    cli.print_json({"mesh": str(p), "n_states": final.n_states, "d_max": final.d_max,
                     "first_pass_states": first.n_states, "wall_s": final.metadata["total_wall_s"],
                     "step_simulations_per_s": final.metadata["step_simulations_per_s"],
                     "failure_fraction": final.metadata["failure_fraction"],
                     "candidate_outcomes": final.metadata["candidate_outcomes"], "engine": final.metadata["engine"]})
    print("candidate outcomes (share of state x slope x controller simulations): " +
          ", ".join(f"{k} {v:.2%}" for k, v in final.metadata["candidate_outcomes"].items()), file=sys.stderr)
    return 0


# ----------------------------------------------------------------------------- policies

def _policy_from_spec(spec: str, mesh, mean_deg: float, sigma_deg: float):
    """Build a choice table from a short spec; returns (choice, description)."""
    from metastable.analysis import policies

    n = mesh.n_states
    if spec in ("1", "2"):
        return policies.fixed_policy(n, int(spec)), f"fixed zeta_{spec}"
    if spec == "random":
        return np.full((n, terrain.N_SLOPES), 0.5), "random (each controller with probability 1/2)"
    if spec.startswith("simple:"):
        g = _threshold(spec)
        return policies.simple_policy(n, g), f"simple threshold zeta_s({g:g})"
    if spec.startswith("avoid:"):
        g = _threshold(spec)
        return policies.avoid_policy(mesh.T_d, g), f"avoid-failure zeta_a({g:g})"
    if spec == "simple_mu" or spec == "avoid_mu":
        kind = spec.split("_")[0]
        res = policies.threshold_search(mesh.T_d, kind, [mean_deg], sigma_deg)
        return res.policy(mesh.T_d, mean_deg), f"zeta_{kind[0]}mu (gamma* = {res.best_threshold_deg[0]:g})"
    if spec == "optimal":
        return policies.optimal_policy(mesh.T_d, mean_deg, sigma_deg), f"optimal zeta_o(mean {mean_deg:g})"
    if spec == "suggested":
        choice, peak = policies.suggested_policy(mesh.T_d, sigma_deg=sigma_deg)
        return choice, f"suggested (eq. 37): optimal at gamma_peak = {peak:g}"
    if spec == "mfpt-optimal":
        from metastable.terrain import slope_probabilities

        res = policies.mfpt_optimal_policy(mesh.T_d, slope_probabilities(mean_deg, sigma_deg))
        return res.choice, f"MFPT-optimal (undiscounted) for mean {mean_deg:g}"
    p = Path(spec)
    if p.suffix == ".npz":
        from metastable.io.policy_table import PolicyTableError, load_policy_table

        try:
            t = load_policy_table(p)
        except PolicyTableError as exc:
            raise cli.CliError(str(exc)) from None
        except (ValueError, TypeError, KeyError, IndexError, AttributeError) as exc:
            raise cli.CliError(f"policy table {p} is not usable ({type(exc).__name__}: {exc})") from None
        if t.mesh_states.shape != mesh.states.shape or not np.array_equal(t.mesh_states, mesh.states):
            raise cli.CliError(f"policy table {p} was made for another mesh")
        return t.choice, t.metadata.get("policy_kind") or str(p)
    raise cli.CliError(f"unknown policy {spec!r}; use 1, 2, random, simple:G, avoid:G, simple_mu, avoid_mu, "
                       "optimal, suggested, mfpt-optimal or a policy-table .npz")


def cmd_mfpt(a) -> int:
    """``metastable mfpt``: a policy's MFPT from the chain (eq. 22 exact, eq. 24 by eigenvalue)."""
    from metastable.analysis import markov
    _check_terrain_args(a)
    cfg = cli.load_config(a.config)
    mesh = _load_mesh(a.mesh, cfg)
    method = getattr(a, "transitions", None) or "paper"
    if method != "paper":
        return _mfpt_on_map(a, mesh, method, cfg)
    choice, desc = _policy_from_spec(a.policy, mesh, a.mean_deg, a.sigma_deg)
    probs = terrain.slope_probabilities(a.mean_deg, a.sigma_deg, a.discretisation)
    t0 = time.perf_counter()
    exact = markov.mfpt_exact(mesh.T_d, choice, probs)
    t_exact = time.perf_counter() - t0
    out = {"policy": desc, "mean_deg": a.mean_deg, "sigma_deg": a.sigma_deg, "n_states": mesh.n_states,
           "mfpt_exact": exact.mfpt, "one_minus_lambda": exact.one_minus_lambda, "sweeps": exact.sweeps,
           "exact_time_s": t_exact}
    if not a.no_eigs:
        e = markov.mfpt_eigs(mesh.T_d, choice, probs)
        out["mfpt_estimation2"] = e.mfpt
        out["lambda2"] = float(np.real(e.lambda2))
    if a.walkers:
        mc = markov.mfpt_monte_carlo(mesh.T_d, choice, probs, n_walkers=a.walkers, rng=a.seed)
        out.update({"mfpt_estimation1": mc.mean, "estimation1_std": mc.std, "estimation1_censored": mc.n_censored})
    cli.print_json(out)
    return 0


def _mfpt_on_map(a, mesh, method, cfg) -> int:
    """``mfpt --transitions knn:K|kernel:H|cell:K``: the exact MFPT on a stochastic map."""
    from metastable.analysis.transitions import mfpt_on_map
    tmap = _transition_map(mesh, a.mesh, method, cfg, True)
    choice, desc = _policy_on_map(a.policy, mesh, tmap, a.mean_deg, a.sigma_deg, True)
    probs = terrain.slope_probabilities(a.mean_deg, a.sigma_deg, a.discretisation)
    t0 = time.perf_counter()
    res = mfpt_on_map(tmap, choice, probs)
    cli.print_json({"policy": desc, "transitions": tmap.method, "mean_deg": a.mean_deg, "sigma_deg": a.sigma_deg,
                     "n_states": mesh.n_states, "mfpt_exact": res.mfpt, "one_minus_lambda": res.one_minus_lambda,
                     "sweeps": res.sweeps, "exact_time_s": time.perf_counter() - t0})
    return 0


def cmd_policy(a) -> int:
    """``metastable policy``: a switching policy on the mesh, saved as a policy table (.npz)."""
    from metastable.io.policy_table import save_policy_table
    _check_terrain_args(a)
    out = check_output_file(a.out, "--out")
    if out.suffix != ".npz":
        check_output_file(out.with_suffix(out.suffix + ".npz") if out.suffix else out.with_suffix(".npz"), "--out")
    cfg = cli.load_config(a.config)
    mesh = _load_mesh(a.mesh, cfg)
    method = getattr(a, "transitions", None) or "paper"
    predict = getattr(a, "predict_transitions", None) or method
    from metastable.analysis.transitions import parse_method

    try:
        parse_method(predict)
    except ValueError as exc:
        raise cli.CliError(f"--predict-transitions: {exc}") from None
    noise = getattr(a, "lookahead_noise_deg", 0.0)
    if not (math.isfinite(noise) and noise >= 0):
        raise cli.CliError(f"--lookahead-noise-deg must be finite and >= 0, got {noise:g}")
    if a.kind in ROBUST_KINDS:
        tmap = _transition_map(mesh, a.mesh, method, cfg, True)
        choice, desc = _robust_on_map(a.kind, tmap, a.mean_deg, a.sigma_deg, noise, True)
    elif a.kind == "two_step" and noise == 0:
        from metastable.analysis.two_step import two_step_value_iteration

        tmap = _transition_map(mesh, a.mesh, method, cfg, True)
        probs = terrain.slope_probabilities(a.mean_deg, a.sigma_deg)
        choice, _ = two_step_value_iteration(tmap, probs, tol=1e-9)
        desc = f"two-step optimal zeta_o2(mean {a.mean_deg:g}) on {tmap.method}"
    elif noise > 0:
        raise cli.CliError(f"--lookahead-noise-deg is for the kinds {', '.join(ROBUST_KINDS)}, not {a.kind!r}")
    elif method == "paper":
        choice, desc = _policy_from_spec(a.kind, mesh, a.mean_deg, a.sigma_deg)
    else:
        tmap = _transition_map(mesh, a.mesh, method, cfg, True)
        choice, desc = _policy_on_map(a.kind, mesh, tmap, a.mean_deg, a.sigma_deg, True)
    if choice.dtype.kind == "f":
        raise cli.CliError("a random policy cannot be written as a table")
    p = save_policy_table(a.out, mesh.states, mesh.weights_r, choice,
                          {"policy_kind": desc, "mean_deg": a.mean_deg, "sigma_deg": a.sigma_deg, "d_max": mesh.d_max,
                           "mesh_file": str(a.mesh), "transitions": method, "prediction_transitions": predict,
                           "lookahead_noise_deg": noise}, cfg)
    cli.print_json({"policy_table": str(p), "policy_kind": desc, "n_states": mesh.n_states,
                     "controller_2_fraction": float(np.mean(choice == 2))})
    return 0


def cmd_export(a) -> int:
    """``metastable export``: ``policy`` with the suggested policy (eq. 37) as the default kind."""
    a.kind = a.kind or "suggested"
    return cmd_policy(a)


def cmd_report(a) -> int:
    """``metastable report``: Tables III-IV and Figures 4-7 (PNG, CSV, markdown) into ``--out``."""
    from metastable.analysis.report import compute_curves, table3, write_report
    if a.walkers < 1 or a.simulate < 0:
        raise cli.CliError("--walkers must be >= 1 and --simulate >= 0")
    if a.thresholds_step is not None and not a.thresholds_step > 0:
        raise cli.CliError(f"--thresholds-step must be > 0, got {a.thresholds_step:g}")
    cfg = cli.load_config(a.config)
    sim = _read_simulation(a.simulation) if a.simulation else None
    out_dir = check_output_dir(a.out, "--out folder", note=_note("report"))
    mesh = _load_mesh(a.mesh, cfg)
    if a.extended:
        return _report_extended(a, mesh, cfg, out_dir)
    if sim is None and a.simulate:
        from metastable.analysis.montecarlo import walk_monte_carlo

        sim = []
        for ctrl, mean, sigma, *_ in paper.TABLE_III:
            st = walk_monte_carlo(ctrl, mean, sigma, a.simulate, 2013, 20_000, cfg, progress=not a.no_progress)
            sim.append({"mean_steps": st.mean_steps, "std_steps": st.std_steps})
    rows = table3(mesh.T_d, sim, walkers=a.walkers)
    thr = None if a.thresholds_step is None else np.round(np.arange(-10, 10.25 + 1e-9, a.thresholds_step), 6)
    res = compute_curves(mesh.T_d, sigma_deg=1.0, thresholds_deg=thr, progress=not a.no_progress)
    out = write_report(res, out_dir, rows, {"file": str(a.mesh), "n_states": mesh.n_states, "d_max": mesh.d_max,
                                          "metadata": mesh.metadata})
    print((out / "report.md").read_text())
    return 0


def _report_extended(a, mesh, cfg, out_dir) -> int:
    """``report --extended``: the extended Table IV and the Fig. 7-style plot (issue G)."""
    from metastable.analysis.report import extended_curves, write_extended

    if not (a.means_step > 0 and math.isfinite(a.means_step)):
        raise cli.CliError(f"--means-step must be a positive number of degrees, got {a.means_step:g}")
    if not (math.isfinite(a.lookahead_noise_deg) and a.lookahead_noise_deg >= 0):
        raise cli.CliError(f"--lookahead-noise-deg must be finite and >= 0, got {a.lookahead_noise_deg:g}")
    validated = []
    for path in a.validated or []:
        validated += _read_validated(path)
    tmap = _transition_map(mesh, a.mesh, a.transitions, cfg, not a.no_progress)
    means = terrain.MEANS_DEG[::max(1, int(round(a.means_step / terrain.SLOPE_STEP_DEG)))]
    res = extended_curves(tmap, means, 1.0, a.lookahead_noise_deg, progress=not a.no_progress)
    out = write_extended(res, out_dir, validated)
    print((out / "extended_table_iv.md").read_text())
    return 0


def _read_validated(path) -> list:
    """Full-model rows for the extended Table IV: JSON lines, each with ``policy_row`` (a row name of
    ``EXTENDED_POLICIES``) and the ``simulated`` object of ``metastable validate --json``."""
    from metastable.io.safeio import PathError, check_input_file

    try:
        text = check_input_file(path, "--validated file").read_text()
    except (PathError, UnicodeDecodeError) as exc:
        raise cli.CliError(f"--validated {path}: {exc}") from None
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
            rows.append({"policy_row": str(r["policy_row"]), **{k: r["simulated"][k] for k in
                         ("falls", "walker_steps", "rate_mfpt", "rate_ci_low", "rate_ci_high")}})
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise cli.CliError(f"--validated {path} line {n}: not a validate row with policy_row ({exc})") from None
    return rows


def _read_simulation(path) -> list:
    """The Table III "Simulation" rows of ``--simulation FILE``: a list of objects with mean_steps
    and std_steps (numbers), as ``metastable identify`` writes them ({"rows": [...]} or a
    list whose first element is that)."""
    from metastable.io.safeio import PathError, check_input_file

    where = f"--simulation {path}"
    try:
        data = json.loads(check_input_file(path, "--simulation file").read_bytes().decode("utf-8"))
    except PathError as exc:
        raise cli.CliError(str(exc)) from None
    except OSError as exc:
        raise cli.CliError(f"cannot read {where}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise cli.CliError(f"{where} is not UTF-8 text") from None
    except (ValueError, RecursionError) as exc:
        raise cli.CliError(f"{where} is not valid JSON ({exc})") from None
    if isinstance(data, list):
        data = data[0] if data else None
    rows = data.get("rows") if isinstance(data, dict) else None
    n = len(paper.TABLE_III)
    if not isinstance(rows, list) or len(rows) != n:
        raise cli.CliError(f"{where} must hold \"rows\": a list of {n} objects (the rows of Table III)")
    for i, r in enumerate(rows):
        if not isinstance(r, dict):
            raise cli.CliError(f"{where}: row {i} must be an object with mean_steps and std_steps")
        for k in ("mean_steps", "std_steps"):
            v = r.get(k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise cli.CliError(f"{where}: row {i} {k} must be a finite number, got {v!r}")
    return rows


# ----------------------------------------------------------------------------- transitions, validate

def _transition_map(mesh, mesh_path, method: str, cfg, progress: bool):
    """The mesh's transition map by ``method``; non-paper maps are cached beside the mesh file."""
    from metastable.analysis.transitions import build_transition_map, load_transition_map, parse_method, save_transition_map

    try:
        name, k = parse_method(method)
    except ValueError as exc:
        raise cli.CliError(str(exc)) from None
    if name == "paper":
        return build_transition_map(mesh, cfg, "paper")
    cache = Path(mesh_path).with_name(Path(mesh_path).stem + f".transitions-{name}{k:g}.npz")
    if cache.exists():
        try:
            return load_transition_map(cache, cfg.model_hash(), mesh.n_states)
        except ValueError as exc:
            print(f"ignoring cached transition map: {exc}", file=sys.stderr)
    tmap = build_transition_map(mesh, cfg, method, progress=progress, raw=_raw_successors(mesh, mesh_path, cfg, progress))
    try:
        save_transition_map(cache, tmap, cfg.model_hash(), mesh.n_states)
    except OSError as exc:
        print(f"could not cache the transition map at {cache}: {exc}", file=sys.stderr)
    return tmap


def _raw_successors(mesh, mesh_path, cfg, progress: bool):
    """The mesh's raw (unsnapped) successors, cached beside the mesh file (one pass of N x 162
    step simulations, reused by every knn/kernel/cell map)."""
    from metastable.analysis.mesh import MeshError, load_raw_successors, raw_successors_path, save_raw_successors
    from metastable.analysis.transitions import raw_successors

    cache = raw_successors_path(mesh_path)
    if cache.exists():
        try:
            return load_raw_successors(cache, cfg.model_hash(), mesh.n_states)
        except MeshError as exc:
            print(f"ignoring stale raw successors: {exc}", file=sys.stderr)
    raw, _ = raw_successors(mesh, cfg, progress=progress)
    try:
        save_raw_successors(cache, raw, cfg.model_hash(), source="re-simulation")
    except OSError as exc:
        print(f"could not cache the raw successors at {cache}: {exc}", file=sys.stderr)
    return raw


def _policy_on_map(spec: str, mesh, tmap, mean_deg: float, sigma_deg: float, progress: bool):
    """Like :func:`_policy_from_spec`, with optimal/suggested computed on a stochastic map."""
    from metastable.analysis.transitions import optimal_on_map, suggested_on_map

    if tmap.method == "paper" or spec not in ("optimal", "suggested", "mfpt-optimal"):
        if tmap.method != "paper" and spec.split(":")[0] in ("avoid", "simple_mu", "avoid_mu"):
            raise cli.CliError(f"policy {spec!r} is defined on the paper's deterministic map only; "
                                  "use --transitions paper")
        return _policy_from_spec(spec, mesh, mean_deg, sigma_deg)
    if spec == "optimal":
        return optimal_on_map(tmap, mean_deg, sigma_deg), f"optimal zeta_o(mean {mean_deg:g}) on {tmap.method}"
    if spec == "mfpt-optimal":
        from metastable.analysis.policies import mfpt_optimal_policy
        from metastable.terrain import slope_probabilities

        res = mfpt_optimal_policy(tmap, slope_probabilities(mean_deg, sigma_deg))
        return res.choice, f"MFPT-optimal (undiscounted) for mean {mean_deg:g} on {tmap.method}"
    choice, peak, _ = suggested_on_map(tmap, sigma_deg, progress=progress)
    return choice, f"suggested (eq. 37) on {tmap.method}: optimal at gamma_peak = {peak:g}"


ROBUST_KINDS = ("robust", "robust_suggested")
"""Policy kinds chosen from a noisy lookahead (metastable.analysis.lookahead)."""


def _robust_on_map(kind: str, tmap, mean_deg: float, sigma_deg: float, noise_deg: float, progress: bool):
    """The robust policy (at --mean-deg) or its eq. 37 form for lookahead noise ``noise_deg``."""
    from metastable.analysis.lookahead import robust_policy, suggested_robust_policy

    if kind == "robust":
        return (robust_policy(tmap, mean_deg, sigma_deg, noise_deg),
                f"robust zeta_r(mean {mean_deg:g}, lookahead noise {noise_deg:g} deg) on {tmap.method}")
    choice, peak, _ = suggested_robust_policy(tmap, sigma_deg, noise_deg, progress=progress)
    return choice, (f"suggested robust (eq. 37, lookahead noise {noise_deg:g} deg) on {tmap.method}: "
                    f"zeta_r at gamma_peak = {peak:g}")


def cmd_validate(a) -> int:
    """``metastable validate``: the chain's MFPT prediction against closed-loop full-model walks."""
    from metastable.io.policy_table import PolicyTableError, load_policy_table
    from metastable.analysis.validation import jsonable, plot_survival, validate_policy
    if a.walkers < 1:
        raise cli.CliError(f"--walkers must be a positive integer, got {a.walkers}")
    if a.max_steps < 1:
        raise cli.CliError(f"--max-steps must be a positive integer, got {a.max_steps}")
    for name in ("mean_deg", "sigma_deg", "lookahead_noise_deg"):
        v = getattr(a, name)
        if v is not None and not math.isfinite(v):
            raise cli.CliError(f"--{name.replace('_', '-')} must be finite, got {v}")
    if a.sigma_deg is not None and a.sigma_deg <= 0:
        raise cli.CliError(f"--sigma-deg must be > 0, got {a.sigma_deg}")
    if a.lookahead_noise_deg is not None and a.lookahead_noise_deg < 0:
        raise cli.CliError(f"--lookahead-noise-deg must be >= 0, got {a.lookahead_noise_deg}")
    for opt, path in (("--plot", a.plot), ("--suite", a.suite)):  # outputs checked before the walks
        if path:
            check_output_file(path, opt)
    table = None
    if a.table:
        try:
            table = load_policy_table(a.table)
        except (PolicyTableError, OSError, ValueError) as exc:
            raise cli.CliError(str(exc)) from None
    if table is not None and a.config is None:
        from metastable.config import ModelConfig

        try:
            cfg = ModelConfig.from_dict(table.metadata.get("model_config", {}))
        except (TypeError, ValueError) as exc:
            raise cli.CliError(f"policy table {a.table}: its model_config is unusable ({exc})") from None
    else:
        cfg = cli.load_config(a.config)
    if table is not None and table.metadata.get("model_hash") != cfg.model_hash():
        raise cli.CliError(f"policy table {a.table} was built for model {table.metadata.get('model_hash')!r}, "
                           f"not {cfg.model_hash()!r} (hash mismatch)")
    meta = table.metadata if table is not None else {}
    mesh_path = a.mesh or meta.get("mesh_file")
    if not mesh_path:
        raise cli.CliError("--mesh is needed (the chain's prediction comes from the mesh's transition map)")
    if not a.mesh and not Path(mesh_path).exists():
        raise cli.CliError(f"the mesh of policy table {a.table}, {mesh_path}, is not on this machine (meshes "
                           "larger than ~25 MB are not in git): rebuild it with the command in policies/README.md "
                           "or docs/mesh_fidelity.md, or name it with --mesh")
    mesh = _load_mesh(mesh_path, cfg)
    mean = a.mean_deg if a.mean_deg is not None else float(meta.get("mean_deg", 0.0))
    sigma = a.sigma_deg if a.sigma_deg is not None else float(meta.get("sigma_deg", 1.0))
    # the chain the table's promise is computed on (tables before 2026-12-16: the one it was optimised on)
    method = a.transitions or meta.get("prediction_transitions") or meta.get("transitions") or "paper"
    noise = a.lookahead_noise_deg
    if noise is None:  # the table's design noise, else none
        noise = float(meta.get("lookahead_noise_deg", 0.0))
    tmap = _transition_map(mesh, mesh_path, method, cfg, not a.no_progress)
    if table is not None:
        if table.mesh_states.shape != mesh.states.shape or not np.array_equal(table.mesh_states, mesh.states):
            raise cli.CliError(f"policy table {a.table} was made for another mesh than {mesh_path}")
        choice, desc = table.choice, str(table.metadata.get("policy_kind") or a.table)
    else:
        if not a.policy:
            raise cli.CliError("give a policy table file or --policy 1|2|random|simple:G|optimal|suggested")
        choice, desc = _policy_on_map(a.policy, mesh, tmap, mean, sigma, not a.no_progress)
    start = None
    if a.start_state:
        start = cli.parse_state(a.start_state)
    with cli.engine_from_cli(a) as engine:
        if a.suite:
            return _run_suite(a, mesh, mesh_path, tmap, choice, desc, cfg, start, engine)
        try:
            res = validate_policy(mesh, tmap, choice, cfg, mean_deg=mean, sigma_deg=sigma, walkers=a.walkers,
                                  max_steps=a.max_steps, seed=a.seed, start_state=start,
                                  lookahead_noise_deg=noise, discretisation=a.discretisation,
                                  progress=not a.no_progress, policy_name=desc, step_fn=engine)
        except ValueError as exc:
            raise cli.CliError(str(exc)) from None
    if a.plot:
        plot_survival(res, a.plot)
    out = jsonable(res)
    if a.json:
        cli.print_json(out)
    else:
        sim = out["simulated"]
        lb = "≥ " if sim["lower_bound"] else ""
        told = f", lookahead noise {noise:g} deg" if noise > 0 else ""
        print(f"policy {desc} on N({mean:g}, {sigma:g}^2) deg{told}, transitions {tmap.method}, {mesh.n_states} states")
        print(f"  chain:      MFPT {out['predicted_mfpt']:.6g} steps from mesh state {out['start_mesh_index']} "
              f"(distance {out['start_distance']:.3g})")
        print(f"  full model: mean {lb}{sim['mean_steps']:.6g} steps [{sim['ci_low']:.4g}, {sim['ci_high']:.4g}], "
              f"{sim['runs']} walkers, {sim['censored']} censored at {a.max_steps}, {sim['falls']} falls in "
              f"{sim['walker_steps']} walker-steps (rate estimate {sim['rate_mfpt']:.4g})")
        print(f"  verdict:    {out['verdict']} (ratio chain/model {out['ratio']:.3g}, {out['verdict_detail']['mode']})")
    return 0


def _run_suite(a, mesh, mesh_path, tmap, choice, desc, cfg, start, engine=None) -> int:
    from metastable.analysis.validation import suite_markdown, validation_suite
    if choice.dtype.kind == "f":
        raise cli.CliError("--suite needs a deterministic policy (a table or 1, 2, simple:G, optimal, suggested)")
    try:
        rows = validation_suite(mesh, tmap, choice, cfg, walkers=a.walkers, max_steps=a.max_steps,
                                design_walkers=a.design_walkers, seed=a.seed, start_state=start, table_name=desc,
                                progress=not a.no_progress, log=sys.stderr, step_fn=engine)
    except ValueError as exc:
        raise cli.CliError(str(exc)) from None
    meta = {"mesh": str(mesh_path), "table": str(a.table or ""), "n_states": mesh.n_states, "d_max": mesh.d_max, "transitions": tmap.method,
            "policy": desc, "walkers": a.walkers, "max_steps": a.max_steps, "seed": a.seed}
    Path(a.suite).write_text(json.dumps(cli.jsonable({"suite": meta, "rows": rows}), indent=1) + "\n")
    print(suite_markdown(rows))
    return 0


# ----------------------------------------------------------------------------- registration

def register(sub) -> None:
    """Add mesh, mfpt, policy, export, report and validate to the sub-command parsers ``sub``."""

    def add_config(p):
        p.add_argument("--config", metavar="FILE", help="JSON file of model options (must match the mesh's model)")

    p = sub.add_parser("mesh", help="Algorithm 1 meshing (two passes), checkpointed and resumable",
                       description="Build the mesh of pre-impact states and the transition map T_d. Re-running the "
                       "same command after an interruption resumes from the checkpoints in --out.")
    p.add_argument("--d-max", type=cli.number_arg, required=True, help="threshold of eq. 15 for the final pass (R = std)")
    p.add_argument("--d-max-first", type=cli.number_arg, help="threshold of the first pass (R = 1, raw units); default --d-max")
    p.add_argument("--weights", choices=("std", "sensitivity"), default="std",
                   help="R of the final pass: the first mesh's standard deviations (the paper's) or weights "
                        "from the step map's local sensitivity, scaled to the same geometric mean")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (mesh.npz, checkpoints)")
    p.add_argument("--initial-steps", type=cli.integer_arg, default=100, help="steps walked per (controller, slope) for P_i")
    p.add_argument("--max-states", type=cli.integer_arg, default=400_000, help="stop with an error beyond this mesh size")
    p.add_argument("--checkpoint-every", type=cli.number_arg, default=120.0, metavar="S", help="seconds between checkpoints")
    p.add_argument("--no-raw-successors", action="store_true",
                   help="do not keep the final pass's unsnapped successors in mesh.raw-successors.npz "
                        "(N x 12,960 bytes; without them a knn/kernel/cell transition map simulates them again)")
    p.add_argument("--no-progress", action="store_true")
    add_config(p)
    from metastable.engine import add_engine_arguments

    add_engine_arguments(p)
    p.set_defaults(func=cmd_mesh)

    def add_policy_args(p, required_kind=True):
        p.add_argument("--mesh", required=True, metavar="FILE", help="mesh.npz from metastable mesh")
        p.add_argument("--mean-deg", type=cli.number_arg, default=0.0)
        p.add_argument("--sigma-deg", type=cli.number_arg, default=1.0)
        add_config(p)

    p = sub.add_parser("mfpt", help="MFPT of a policy on a mesh (exact, 1/(1-lambda2), Monte Carlo)",
                       description="Mean first-passage time on the meshed chain, three ways.")
    add_policy_args(p)
    p.add_argument("--policy", required=True,
                   help="1, 2, random, simple:G, avoid:G, simple_mu, avoid_mu, optimal, suggested, or a table .npz")
    p.add_argument("--discretisation", choices=("pdf", "cdf"), default="pdf")
    p.add_argument("--walkers", type=cli.integer_arg, default=0, help="Monte Carlo walkers on the chain (0 = skip)")
    p.add_argument("--seed", type=cli.integer_arg, default=0)
    p.add_argument("--no-eigs", action="store_true", help="skip the eigensolver estimate")
    p.add_argument("--transitions", default="paper",
                   help="chain: paper (T_d), knn:K, kernel:H or cell:K (exact MFPT only; docs/mesh_fidelity.md)")
    p.set_defaults(func=cmd_mfpt)

    p = sub.add_parser("policy", help="compute a switching policy on a mesh and write it as a policy table",
                       description="Write a policy table (format of metastable.policy_table).")
    add_policy_args(p)
    p.add_argument("--kind", required=True, help="1, 2, simple:G, avoid:G, simple_mu, avoid_mu, optimal, suggested, "
                   "robust (optimal when the lookahead is noisy, at --mean-deg), robust_suggested (eq. 37 of robust), "
                   "two_step (optimal when the policy also sees the next step's slope; a version-2 table) or "
                   "mfpt-optimal (most expected steps to failure, undiscounted, at --mean-deg)")
    p.add_argument("--lookahead-noise-deg", type=cli.number_arg, default=0.0, metavar="SN",
                   help="with --kind robust/robust_suggested: std [deg] of the noise on the slope the policy is told")
    p.add_argument("--out", required=True, metavar="FILE")
    p.add_argument("--transitions", default="paper",
                   help="chain the policy is optimised on: paper (T_d of Algorithm 1), knn:K or cell:K "
                   "(docs/mesh_fidelity.md); non-paper maps are cached beside the mesh")
    p.add_argument("--predict-transitions", default=None, metavar="MAP",
                   help="chain the table's promise is computed on by metastable validate (metadata "
                   "prediction_transitions); default: the chain it is optimised on")
    p.set_defaults(func=cmd_policy)

    p = sub.add_parser("export", help="write the policy table the policy node loads (default: suggested policy)",
                       description="Like 'policy', with the suggested policy of eq. 37 as the default kind.")
    add_policy_args(p)
    p.add_argument("--kind", default=None)
    p.add_argument("--out", default="policies/default.npz", metavar="FILE")
    p.add_argument("--transitions", default="paper", help="as for policy")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("validate", help="check a policy's chain prediction against closed-loop walks of the full model",
                       description="The chain's MFPT from the start state's nearest mesh state, K closed-loop walks "
                       "of the full model with the policy node's lookup, and a verdict (consistent, optimistic, "
                       "pessimistic).")
    p.add_argument("table", nargs="?", help="policy table .npz (or use --mesh with --policy)")
    p.add_argument("--mesh", metavar="FILE", help="mesh.npz (default: the table's mesh_file)")
    p.add_argument("--policy", help="1, 2, random, simple:G, avoid:G, optimal, suggested, mfpt-optimal")
    p.add_argument("--transitions", help="chain's transition map: paper, knn:K, kernel:H or cell:K (default: the "
                   "table's prediction_transitions, else the chain it was optimised on, else paper)")
    p.add_argument("--mean-deg", type=cli.number_arg, default=None, help="terrain mean (default: the table's, else 0)")
    p.add_argument("--sigma-deg", type=cli.number_arg, default=None, help="terrain std (default: the table's, else 1)")
    p.add_argument("--discretisation", choices=("pdf", "cdf"), default="pdf")
    p.add_argument("--lookahead-noise-deg", type=cli.number_arg, default=None, metavar="SN",
                   help="noise [deg] on the slope the policy is told, in the walks and in the chain's prediction "
                   "(default: the table's design noise, else 0)")
    p.add_argument("--start-state", metavar="Q1,...,DQ5", help="default: the runner's start state")
    p.add_argument("--walkers", type=cli.integer_arg, default=200)
    p.add_argument("--max-steps", type=cli.integer_arg, default=2000, metavar="CAP")
    p.add_argument("--seed", type=cli.integer_arg, default=0)
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.add_argument("--plot", metavar="FILE.png", help="both survival curves")
    p.add_argument("--suite", metavar="FILE.json", help="run the validation suite of docs/mesh_fidelity.md instead "
                   "(fixed controllers, random switching, and the policy on four terrains) and write it here")
    p.add_argument("--design-walkers", type=cli.integer_arg, default=None, metavar="K",
                   help="with --suite: walkers for the policy at N(0, 1^2) (default --walkers)")
    from metastable.engine import add_engine_arguments as _add_engine

    _add_engine(p)
    p.add_argument("--no-progress", action="store_true")
    add_config(p)
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("report", help="Tables III, IV and Figures 4-7 from a mesh (PNG, CSV, markdown)",
                       description="Regenerate the paper's tables and figures from a mesh.")
    p.add_argument("--mesh", required=True, metavar="FILE")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--simulation", metavar="FILE", help="Table III full-model results (the JSON of metastable identify --table3)")
    p.add_argument("--simulate", type=cli.integer_arg, default=0, metavar="RUNS", help="run the full-model Table III walks here")
    p.add_argument("--walkers", type=cli.integer_arg, default=20000, help="Monte Carlo walkers on the chain for Estimation 1")
    p.add_argument("--thresholds-step", type=cli.number_arg, default=None, metavar="DEG",
                   help="grid of candidate gamma* (default: every slope of S)")
    p.add_argument("--extended", action="store_true",
                   help="instead: the extended Table IV and a Fig. 7-style plot of the lookahead policies beyond "
                   "the paper (zeta_o(0), the undiscounted zeta_m(0), zeta_o(0) and the robust zeta_r(0) told with "
                   "noise, the two-step zeta_o2(0))")
    p.add_argument("--transitions", default="paper", help="with --extended: the chain (paper, knn:K, kernel:H, cell:K)")
    p.add_argument("--lookahead-noise-deg", type=cli.number_arg, default=1.0, metavar="SN",
                   help="with --extended: the noise of the told-with-noise rows [deg]")
    p.add_argument("--means-step", type=cli.number_arg, default=1.0, metavar="DEG",
                   help="with --extended: spacing of the terrain means (a multiple of 0.25 deg)")
    p.add_argument("--validated", nargs="*", metavar="FILE",
                   help="with --extended: JSON lines of full-model validations (policy_row + simulated)")
    p.add_argument("--no-progress", action="store_true")
    add_config(p)
    p.set_defaults(func=cmd_report)
