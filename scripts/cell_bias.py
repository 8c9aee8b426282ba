#!/usr/bin/env python
"""Does a mesh state fail as often as the states it stands for? (docs/mesh_fidelity.md)

The chain gives every state of a mesh cell the transitions of the cell's mesh state. This script
measures the error that makes in the one-step failure probability, on the states the full model
actually visits:

1. walk a fixed controller on the full model from the runner's start state (slopes drawn from the
   chain's discretised law) and keep every pre-impact state visited;
2. for a random sample of them, step each visited state with all 81 slopes of S (exact one-step
   failure indicator of the state itself);
3. compare, under the terrain's slope law, the failure probability of the visited state with the
   one each transition map gives its nearest mesh state (the paper map: T_d; a stochastic map:
   the weight of its failure successors).

A ratio map / model above 1 means the chain's cells fail more often than the walker does there:
the chain is pessimistic for that controller and terrain. The 95 % interval is a bootstrap over
the sampled states.

    .venv/bin/python scripts/cell_bias.py --mesh meshes/d0.0875/mesh.npz --cases 2:1:2 1:-1:2 \
        --maps paper --out docs/cell_bias.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def visited_states(x0, controller: int, mean_deg: float, sigma_deg: float, walkers: int, max_steps: int,
                   rng, config):
    """Pre-impact states of ``walkers`` full-model walks of a fixed controller (start state included)."""
    from metastable import terrain
    from metastable.dynamics.step import step_batch

    states = np.tile(x0, (walkers, 1))
    alive = np.ones(walkers, bool)
    out, falls, steps = [], 0, 0
    for _ in range(max_steps):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        out.append(states[idx].copy())
        s = terrain.sample_slope_indices(rng, mean_deg, sigma_deg, idx.size)
        nxt, codes, _, _ = step_batch(states[idx], np.deg2rad(terrain.SLOPES_DEG[s]),
                                      np.full(idx.size, controller), config)
        fell = codes != 0
        states[idx[~fell]] = nxt[~fell]
        alive[idx[fell]] = False
        falls += int(fell.sum())
        steps += idx.size
    return np.concatenate(out), falls, steps


def map_failure_probability(tmap, mesh_index, controller: int, probs) -> np.ndarray:
    """Pr(fail in one step) the map gives each mesh index under the slope law ``probs`` (81,)."""
    n = tmap.succ.shape[0]
    succ = tmap.succ[mesh_index, :, controller - 1, :]          # (M, 81, K)
    w = tmap.weight[mesh_index, :, controller - 1, :]
    return ((succ == n) * w).sum(axis=2) @ probs


def main(argv=None) -> int:
    from scipy.spatial import cKDTree

    from metastable import terrain
    from metastable.analysis.mesh import load_mesh
    from metastable.cli.pipeline import _transition_map
    from metastable.config import DEFAULT_CONFIG
    from metastable.dynamics.step import step_batch
    from metastable.online import gait_initial_state

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mesh", required=True)
    ap.add_argument("--cases", nargs="+", default=["2:1:2", "1:-1:2"],
                    help="controller:mean_deg:sigma_deg (default: the suite's two misses)")
    ap.add_argument("--maps", nargs="+", default=["paper"], help="transition maps to score (cached beside the mesh)")
    ap.add_argument("--walkers", type=int, default=300)
    ap.add_argument("--max-steps", type=int, default=300, help="cap of each walk [steps]")
    ap.add_argument("--samples", type=int, default=1500, help="visited states stepped with all 81 slopes")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", help="JSON file for the results")
    args = ap.parse_args(argv)

    cfg = DEFAULT_CONFIG
    mesh = load_mesh(args.mesh, cfg.model_hash())
    tree = cKDTree(mesh.states / mesh.weights_r)
    maps = {m: _transition_map(mesh, args.mesh, m, cfg, progress=True) for m in args.maps}
    x0 = np.asarray(gait_initial_state(1, 0.0, cfg), float)       # the runner's start state
    rows = []
    for case in args.cases:
        c, mean, sigma = case.split(":")
        c, mean, sigma = int(c), float(mean), float(sigma)
        rng = np.random.default_rng(args.seed)
        probs = terrain.slope_probabilities(mean, sigma)
        t0 = time.perf_counter()
        V, falls, steps = visited_states(x0, c, mean, sigma, args.walkers, args.max_steps, rng, cfg)
        X = V[rng.choice(len(V), size=min(args.samples, len(V)), replace=False)]
        d, idx = tree.query(X / mesh.weights_r)
        _, codes, _, _ = step_batch(np.repeat(X, terrain.N_SLOPES, axis=0),
                                    np.tile(np.deg2rad(terrain.SLOPES_DEG), len(X)),
                                    np.full(len(X) * terrain.N_SLOPES, c), cfg)
        fails = (codes != 0).reshape(len(X), terrain.N_SLOPES)
        f_model = fails @ probs
        row = {"controller": c, "mean_deg": mean, "sigma_deg": sigma, "walkers": args.walkers,
               "max_steps": args.max_steps, "walk_falls": falls, "walk_steps": steps, "samples": int(len(X)),
               "seed": args.seed, "distance_median": float(np.median(d)), "d_max": float(mesh.d_max),
               "model_fail_probability": float(f_model.mean()), "maps": {}}
        boot = rng.integers(0, len(X), size=(2000, len(X)))
        for name, tmap in maps.items():
            f_map = map_failure_probability(tmap, idx, c, probs)
            ratios = f_map[boot].mean(axis=1) / np.maximum(f_model[boot].mean(axis=1), 1e-300)
            entry = {"fail_probability": float(f_map.mean()),
                     "ratio": float(f_map.mean() / f_model.mean()) if f_model.mean() > 0 else None,
                     "ratio_ci": [float(np.quantile(ratios, 0.025)), float(np.quantile(ratios, 0.975))]}
            if tmap.succ.shape[3] == 1:
                chain_fails = tmap.succ[idx, :, c - 1, 0] == mesh.n_states
                entry["entries_chain_fails_model_walks"] = float(np.mean(chain_fails & ~fails))
                entry["entries_model_fails_chain_walks"] = float(np.mean(~chain_fails & fails))
            row["maps"][name] = entry
        row["seconds"] = time.perf_counter() - t0
        rows.append(row)
        print(f"zeta_{c} N({mean:g}, {sigma:g}^2): {len(V)} visited states in {args.walkers} walks, "
              f"{len(X)} stepped with all 81 slopes ({row['seconds']:.0f} s); one-step failure probability: "
              f"full model {f_model.mean():.5f}", flush=True)
        for name, e in row["maps"].items():
            extra = ""
            if "entries_chain_fails_model_walks" in e:
                extra = (f"; entries where the chain fails and the model walks "
                         f"{e['entries_chain_fails_model_walks']:.4f}, the reverse {e['entries_model_fails_chain_walks']:.4f}")
            print(f"  {name}: {e['fail_probability']:.5f}, map / model {e['ratio']:.3f} "
                  f"[{e['ratio_ci'][0]:.3f}, {e['ratio_ci'][1]:.3f}]{extra}", flush=True)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"mesh": args.mesh, "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
