#!/usr/bin/env python
"""Noisy-lookahead study (issue G, part 1): how the noise-free optimal policy degrades when the
slope it is told is noisy, and how much the robust policy recovers, on the chain and on the full
model.

For every policy table and noise level sigma_n, one ``metastable validate``-style run
(:func:`metastable.analysis.validation.validate_policy`): the chain's prediction read through the
noise (``lookahead.noisy_choice``) and closed-loop walks of the full model whose policy is told
``clip(true + N(0, sigma_n^2))``. Results are appended to a JSON-lines file as they finish, so an
interrupted study resumes; ``--plot`` draws MFPT against sigma_n, one curve per policy.

    .venv/bin/python scripts/lookahead_noise_study.py policies/default.npz policies/robust_noise_1deg.npz \
        --noise 0 0.25 0.5 1 2 --walkers 100 --max-steps 2000 --out docs/lookahead_noise.jsonl \
        --plot docs/lookahead_noise.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def prediction_map(meta: dict) -> str:
    """The chain a table's promises are computed on, as ``metastable validate`` picks it: its
    ``prediction_transitions``, else the chain it was optimised on, else the paper's."""
    return meta.get("prediction_transitions") or meta.get("transitions") or "paper"


def load_table(path, method: str | None = None, progress: bool = False):
    """A policy table with what its predictions need: (table, metadata, model config, mesh,
    transition map, the map's name). The map is ``method``, else :func:`prediction_map`."""
    from metastable.analysis.mesh import load_mesh
    from metastable.cli.pipeline import _transition_map
    from metastable.config import ModelConfig
    from metastable.io.policy_table import load_policy_table

    table = load_policy_table(path)
    meta = table.metadata
    cfg = ModelConfig.from_dict(meta["model_config"])
    mesh = load_mesh(meta["mesh_file"], expected_model_hash=cfg.model_hash())
    method = method or prediction_map(meta)
    return table, meta, cfg, mesh, _transition_map(mesh, meta["mesh_file"], method, cfg, progress), method


def _key(table: str, noise: float, walkers: int, max_steps: int, seed: int) -> str:
    return f"{Path(table).name}|{noise:g}|{walkers}|{max_steps}|{seed}"


def run(tables, noises, walkers, max_steps, seed, out: Path, progress: bool) -> list[dict]:
    """Validate every (table, noise) not yet in ``out``; return all rows of ``out``."""
    from metastable.analysis.validation import validate_policy
    from metastable.io.jsonio import jsonable
    from metastable.io.safeio import append_jsonl, read_jsonl

    done = {r["key"]: r for r in read_jsonl(out)}
    loaded = {path: load_table(path, progress=progress)[:5] for path in tables}  # each with its mesh and chain, once
    for noise in noises:  # noise outermost: the policies are compared at each level as soon as it is done
        for path in tables:
            key = _key(path, noise, walkers, max_steps, seed)
            if key in done:
                continue
            table, meta, cfg, mesh, tmap = loaded[path]
            res = validate_policy(mesh, tmap, table.choice, cfg, mean_deg=float(meta["mean_deg"]),
                                  sigma_deg=float(meta["sigma_deg"]), walkers=walkers, max_steps=max_steps,
                                  seed=seed, lookahead_noise_deg=float(noise), progress=progress,
                                  policy_name=str(meta.get("policy_kind", path)))
            row = {"key": key, "table": str(path), "noise_deg": float(noise),
                   **{k: v for k, v in jsonable(res).items() if not k.startswith("survival")}}
            append_jsonl(out, row)
            done[key] = row
            sim = row["simulated"]
            print(f"{Path(path).name} sigma_n {noise:g}: chain {row['predicted_mfpt']:.4g}, full model "
                  f"{'>= ' if sim['lower_bound'] else ''}{sim['mean_steps']:.4g} ({sim['falls']} falls in "
                  f"{sim['walker_steps']} walker-steps), {row['verdict']}", file=sys.stderr, flush=True)
    return list(done.values())



def chain_curves(tables, noises, *, mean_deg=None, sigma_deg=None, loaded=None) -> dict:
    """The chain's prediction (passage time from the start state's mesh state) of every table at
    every lookahead noise in ``noises`` [deg]: {table: [psi, ...]} (no walks; cheap). The terrain
    is each table's own unless ``mean_deg``/``sigma_deg`` are given. ``loaded``: {table: what
    :func:`load_table` returned} for tables already loaded."""
    from metastable import terrain
    from metastable.analysis.lookahead import noisy_choice
    from metastable.analysis.validation import nearest_mesh_state
    from metastable.online import gait_initial_state
    from metastable.analysis.transitions import passage_time_from

    out = {}
    for path in tables:
        table, meta, cfg, mesh, tmap, _ = (loaded or {}).get(path) or load_table(path)
        i0, _ = nearest_mesh_state(mesh.states, mesh.weights_r, gait_initial_state(1, 0.0, cfg))
        probs = terrain.slope_probabilities(float(meta["mean_deg"]) if mean_deg is None else mean_deg,
                                            float(meta["sigma_deg"]) if sigma_deg is None else sigma_deg)
        out[str(path)] = [passage_time_from(tmap, noisy_choice(table.choice, n) if n > 0 else table.choice, probs, i0)
                          for n in noises]
    return out


def plot(rows: list[dict], path, curves: dict | None = None, grid=None) -> None:
    """MFPT against lookahead noise: the chain's prediction (dashed, on ``grid`` when given) and the
    full model's walker-steps per fall with its 95 % interval (points), one colour per policy;
    a walk set without a fall shows its lower bound (triangle)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    tables = sorted({r["table"] for r in rows} | set(curves or {}))
    for k, table in enumerate(tables):
        rs = sorted((r for r in rows if r["table"] == table), key=lambda r: r["noise_deg"])
        col = f"C{k}"
        name = Path(table).stem
        if curves and table in curves:
            ax.plot(grid, curves[table], "--", color=col, label=f"{name}: chain")
        else:
            ax.plot([r["noise_deg"] for r in rs], [r["predicted_mfpt"] for r in rs], "--", color=col,
                    label=f"{name}: chain")
        bounds = [r for r in rs if r["simulated"]["falls"] == 0 or r["simulated"]["rate_ci_high"] is None]
        if bounds:
            ax.plot([r["noise_deg"] + 0.02 * (k - 0.5) for r in bounds],
                    [r["simulated"]["rate_ci_low"] or r["simulated"]["walker_steps"] for r in bounds], "^",
                    color=col, label=f"{name}: full model, no fall (95 % lower bound)")
        pts = [r for r in rs if r not in bounds]
        if pts:
            rate = [r["simulated"]["rate_mfpt"] for r in pts]
            lo = [rate[i] - r["simulated"]["rate_ci_low"] for i, r in enumerate(pts)]
            hi = [r["simulated"]["rate_ci_high"] - rate[i] for i, r in enumerate(pts)]
            ax.errorbar([r["noise_deg"] for r in pts], rate, yerr=[lo, hi], fmt="o", color=col, capsize=3,
                        label=f"{name}: full model (walker-steps per fall, 95 %)")
    ax.set_yscale("log")
    ax.set_xlabel("lookahead noise σn [deg]")
    ax.set_ylabel("mean steps to failure")
    terr = {(r["mean_deg"], r["sigma_deg"]) for r in rows}
    where = ", ".join(f"N({m:g}°, {s:g}°²)" for m, s in sorted(terr))
    ax.set_title(f"Policies under a noisy lookahead, {where}", fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _g(v) -> str:
    return "∞" if v is None else f"{v:.4g}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("tables", nargs="+", help="policy tables (.npz) with their mesh_file and terrain")
    ap.add_argument("--noise", nargs="+", type=float, default=[0.0, 0.25, 0.5, 1.0, 2.0], metavar="DEG")
    ap.add_argument("--walkers", type=int, default=100)
    ap.add_argument("--max-steps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="JSON-lines results (resumed)")
    ap.add_argument("--plot", help="figure: MFPT against sigma_n")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    rows = run(a.tables, a.noise, a.walkers, a.max_steps, a.seed, Path(a.out), not a.no_progress)
    if a.plot:
        grid = [i * 0.125 for i in range(17)]
        plot(rows, a.plot, chain_curves(a.tables, grid), grid)
    for r in sorted(rows, key=lambda r: (r["table"], r["noise_deg"])):
        s = r["simulated"]
        print(f"| {Path(r['table']).stem} | {r['noise_deg']:g} | {r['predicted_mfpt']:.4g} | "
              f"{'≥ ' if s['lower_bound'] else ''}{s['mean_steps']:.4g} | {s['falls']} / {s['walker_steps']} | "
              f"{_g(s['rate_mfpt'])} [{_g(s['rate_ci_low'])}, {_g(s['rate_ci_high'])}] | {r['verdict']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
