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


def _cli():
    from . import cli

    return cli


def _load_mesh(path, cfg):
    from .mesh import MeshError, load_mesh

    try:
        return load_mesh(path, expected_model_hash=cfg.model_hash())
    except MeshError as exc:
        raise _cli().CliError(str(exc)) from None


# ----------------------------------------------------------------------------- mesh

def cmd_mesh(a) -> int:
    from .gait import initial_mesh_states
    from .mesh import MeshError, save_mesh, two_pass_mesh

    cli = _cli()
    cfg = cli._load_config(a.config)
    if not (a.d_max > 0 and math.isfinite(a.d_max)):
        raise cli.CliError(f"--d-max must be a positive number, got {a.d_max}")
    engine = cli._engine(a)   # first: a bad --ray-address fails in seconds, not after the initial set
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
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
            first, final = two_pass_mesh(P0, a.d_max, cfg, d_max_first=a.d_max_first, checkpoint_dir=out,
                                         progress=not a.no_progress, max_states=a.max_states,
                                         checkpoint_every_s=a.checkpoint_every, step_fn=engine)
        except MeshError as exc:
            raise cli.CliError(str(exc)) from None
        final.metadata["engine"] = engine.describe()
    final.metadata["initial_set_size"] = int(len(P0))
    final.metadata["total_wall_s"] = round(time.time() - t0, 1)
    save_mesh(out / "mesh_pass1.npz", first)
    p = save_mesh(out / "mesh.npz", final)
    cli._print_json({"mesh": str(p), "n_states": final.n_states, "d_max": final.d_max,
                     "first_pass_states": first.n_states, "wall_s": final.metadata["total_wall_s"],
                     "step_simulations_per_s": final.metadata["step_simulations_per_s"],
                     "failure_fraction": final.metadata["failure_fraction"], "engine": final.metadata["engine"]})
    return 0


# ----------------------------------------------------------------------------- policies

def _policy_from_spec(spec: str, mesh, mean_deg: float, sigma_deg: float):
    """Build a choice table from a short spec; returns (choice, description)."""
    from . import policies

    n = mesh.n_states
    if spec in ("1", "2"):
        return policies.fixed_policy(n, int(spec)), f"fixed zeta_{spec}"
    if spec == "random":
        return np.full((n, 81), 0.5), "random (each controller with probability 1/2)"
    if spec.startswith("simple:"):
        g = float(spec.split(":", 1)[1])
        return policies.simple_policy(n, g), f"simple threshold zeta_s({g:g})"
    if spec.startswith("avoid:"):
        g = float(spec.split(":", 1)[1])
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
    p = Path(spec)
    if p.suffix == ".npz":
        from .policy_table import PolicyTableError, load_policy_table

        try:
            t = load_policy_table(p)
        except PolicyTableError as exc:
            raise _cli().CliError(str(exc)) from None
        if t.mesh_states.shape != mesh.states.shape or not np.array_equal(t.mesh_states, mesh.states):
            raise _cli().CliError(f"policy table {p} was made for another mesh")
        return t.choice, t.metadata.get("policy_kind", str(p))
    raise _cli().CliError(f"unknown policy {spec!r}; use 1, 2, random, simple:G, avoid:G, simple_mu, avoid_mu, "
                          "optimal, suggested or a policy-table .npz")


def cmd_mfpt(a) -> int:
    from . import markov, terrain

    cli = _cli()
    cfg = cli._load_config(a.config)
    mesh = _load_mesh(a.mesh, cfg)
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
    cli._print_json(out)
    return 0


def cmd_policy(a) -> int:
    from .policy_table import save_policy_table

    cli = _cli()
    cfg = cli._load_config(a.config)
    mesh = _load_mesh(a.mesh, cfg)
    choice, desc = _policy_from_spec(a.kind, mesh, a.mean_deg, a.sigma_deg)
    if choice.dtype.kind == "f":
        raise cli.CliError("a random policy cannot be written as a table")
    p = save_policy_table(a.out, mesh.states, mesh.weights_r, choice,
                          {"policy_kind": desc, "mean_deg": a.mean_deg, "sigma_deg": a.sigma_deg, "d_max": mesh.d_max,
                           "mesh_file": str(a.mesh)}, cfg)
    cli._print_json({"policy_table": str(p), "policy_kind": desc, "n_states": mesh.n_states,
                     "controller_2_fraction": float(np.mean(choice == 2))})
    return 0


def cmd_export(a) -> int:
    a.kind = a.kind or "suggested"
    return cmd_policy(a)


def cmd_report(a) -> int:
    from .report import compute_curves, table3, write_report

    cli = _cli()
    cfg = cli._load_config(a.config)
    mesh = _load_mesh(a.mesh, cfg)
    sim = None
    if a.simulation:
        try:
            data = json.loads(Path(a.simulation).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise cli.CliError(f"cannot read --simulation {a.simulation}: {exc}") from None
        sim = data[0]["rows"] if isinstance(data, list) else data["rows"]
    elif a.simulate:
        from .identify import TABLE3_ROWS
        from .montecarlo import walk_monte_carlo

        sim = []
        for ctrl, mean, sigma, _, _ in TABLE3_ROWS:
            st = walk_monte_carlo(ctrl, mean, sigma, a.simulate, 2013, 20_000, cfg, progress=not a.no_progress)
            sim.append({"mean_steps": st.mean_steps, "std_steps": st.std_steps})
    rows = table3(mesh.T_d, sim, walkers=a.walkers)
    thr = None if a.thresholds_step is None else np.round(np.arange(-10, 10.25 + 1e-9, a.thresholds_step), 6)
    res = compute_curves(mesh.T_d, sigma_deg=1.0, thresholds_deg=thr, progress=not a.no_progress)
    out = write_report(res, a.out, rows, {"file": str(a.mesh), "n_states": mesh.n_states, "d_max": mesh.d_max,
                                          "metadata": mesh.metadata})
    print((out / "report.md").read_text())
    return 0


# ----------------------------------------------------------------------------- registration

def register(sub) -> None:
    cli = _cli()

    def add_config(p):
        p.add_argument("--config", metavar="FILE", help="JSON file of model options (must match the mesh's model)")

    p = sub.add_parser("mesh", help="Algorithm 1 meshing (two passes), checkpointed and resumable",
                       description="Build the mesh of pre-impact states and the transition map T_d. Re-running the "
                       "same command after an interruption resumes from the checkpoints in --out.")
    p.add_argument("--d-max", type=float, required=True, help="threshold of eq. 15 for the final pass (R = std)")
    p.add_argument("--d-max-first", type=float, help="threshold of the first pass (R = 1, raw units); default --d-max")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (mesh.npz, checkpoints)")
    p.add_argument("--initial-steps", type=int, default=100, help="steps walked per (controller, slope) for P_i")
    p.add_argument("--max-states", type=int, default=400_000, help="stop with an error beyond this mesh size")
    p.add_argument("--checkpoint-every", type=float, default=120.0, metavar="S", help="seconds between checkpoints")
    p.add_argument("--no-progress", action="store_true")
    add_config(p)
    from .engine import add_engine_arguments

    add_engine_arguments(p)
    p.set_defaults(func=cmd_mesh)

    def add_policy_args(p, required_kind=True):
        p.add_argument("--mesh", required=True, metavar="FILE", help="mesh.npz from metastable mesh")
        p.add_argument("--mean-deg", type=float, default=0.0)
        p.add_argument("--sigma-deg", type=float, default=1.0)
        add_config(p)

    p = sub.add_parser("mfpt", help="MFPT of a policy on a mesh (exact, 1/(1-lambda2), Monte Carlo)",
                       description="Mean first-passage time on the meshed chain, three ways.")
    add_policy_args(p)
    p.add_argument("--policy", required=True,
                   help="1, 2, random, simple:G, avoid:G, simple_mu, avoid_mu, optimal, suggested, or a table .npz")
    p.add_argument("--discretisation", choices=("pdf", "cdf"), default="pdf")
    p.add_argument("--walkers", type=int, default=0, help="Monte Carlo walkers on the chain (0 = skip)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-eigs", action="store_true", help="skip the eigensolver estimate")
    p.set_defaults(func=cmd_mfpt)

    p = sub.add_parser("policy", help="compute a switching policy on a mesh and write it as a policy table",
                       description="Write a policy table (format of metastable.policy_table).")
    add_policy_args(p)
    p.add_argument("--kind", required=True, help="1, 2, simple:G, avoid:G, simple_mu, avoid_mu, optimal, suggested")
    p.add_argument("--out", required=True, metavar="FILE")
    p.set_defaults(func=cmd_policy)

    p = sub.add_parser("export", help="write the policy table the policy node loads (default: suggested policy)",
                       description="Like 'policy', with the suggested policy of eq. 37 as the default kind.")
    add_policy_args(p)
    p.add_argument("--kind", default=None)
    p.add_argument("--out", default="policies/default.npz", metavar="FILE")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("report", help="Tables III, IV and Figures 4-7 from a mesh (PNG, CSV, markdown)",
                       description="Regenerate the paper's tables and figures from a mesh.")
    p.add_argument("--mesh", required=True, metavar="FILE")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--simulation", metavar="FILE", help="Table III full-model results (metastable identify --table3 JSON)")
    p.add_argument("--simulate", type=int, default=0, metavar="RUNS", help="run the full-model Table III walks here")
    p.add_argument("--walkers", type=int, default=20000, help="Monte Carlo walkers on the chain for Estimation 1")
    p.add_argument("--thresholds-step", type=float, default=None, metavar="DEG",
                   help="grid of candidate gamma* (default: every slope of S)")
    p.add_argument("--no-progress", action="store_true")
    add_config(p)
    p.set_defaults(func=cmd_report)
