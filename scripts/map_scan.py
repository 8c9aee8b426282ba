#!/usr/bin/env python
"""Chain predictions of many transition maps against the same full-model walks (docs/mesh_fidelity.md).

For fixed policies (zeta_1, zeta_2, random) the full model's walks do not depend on the mesh or
the map, so they are run once (``metastable.validation.closed_loop_walks``, cached in --walks) and
every (mesh, map) pair is judged against them; only the chain prediction is recomputed.

    .venv/bin/python scripts/map_scan.py --meshes meshes/default_d1.0 meshes/default_d0.7 \
        --maps paper knn:4 kernel:0.25 cell:4 --walks docs/mesh_fidelity_walks.json

``cellfail:K`` (this script only) is derived from the cached ``cell:K`` map: :func:`cell_failure_map`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

CASES = (("1", 0.0, 2.0), ("2", 0.0, 1.5), ("random", -1.0, 2.0))


def cell_failure_map(cell):
    """``cellfail:K``, derived from a ``cell:K`` map: each entry's failure probability is the share
    of the K cell members that fell (as ``cell:K``), and the rest goes to the centre's own snapped
    successor (as ``paper``); only where the centre itself falls do the surviving members'
    successors carry the mass. Cell-aware failures without the successors' spread."""
    from metastable.analysis.transitions import TransitionMap

    n = cell.succ.shape[0]
    fail = cell.succ == n
    pf = (fail * cell.weight).sum(axis=3)
    centre_ok = ~fail[..., 0]
    succ = np.concatenate([np.full(pf.shape + (1,), n, np.int32),
                           np.where(centre_ok, cell.succ[..., 0], n)[..., None], cell.succ], axis=3)
    weight = np.zeros(succ.shape)
    weight[..., 0] = pf
    weight[..., 1] = np.where(centre_ok, 1.0 - pf, 0.0)
    weight[~centre_ok, 2:] = cell.weight[~centre_ok]
    weight[~centre_ok, 0] = 0.0
    return TransitionMap(succ, weight, "cellfail:" + cell.method.split(":")[1])


def study_map(mesh, mesh_path, spec: str, cfg):
    """The transition map ``spec`` of a mesh: ``cellfail:K`` derived here, every other map from the
    CLI's cache beside the mesh file."""
    from metastable.cli.pipeline import _transition_map

    if spec.startswith("cellfail:"):
        return cell_failure_map(_transition_map(mesh, mesh_path, "cell:" + spec.split(":")[1], cfg, True))
    return _transition_map(mesh, mesh_path, spec, cfg, True)


def main(argv=None) -> int:
    from metastable.io.jsonio import jsonable
    from metastable.config import DEFAULT_CONFIG
    from metastable.analysis.mesh import load_mesh
    from metastable.online import gait_initial_state
    from metastable.io.policy_table import PolicyTable
    from metastable import terrain
    from metastable.analysis.validation import censored_mean, chain_prediction, closed_loop_walks, nearest_mesh_state, verdict

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--meshes", nargs="+", required=True)
    ap.add_argument("--maps", nargs="+", default=["paper"])
    ap.add_argument("--walkers", type=int, default=100)
    ap.add_argument("--max-steps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--walks", required=True, help="JSON cache of the full-model walks")
    ap.add_argument("--out", help="JSON results")
    ap.add_argument("--cases", nargs="+", metavar="POLICY:MEAN:SIGMA",
                    help="fixed-policy cases (1, 2 or random; degrees), default: "
                         + " ".join(f"{p}:{m:g}:{s:g}" for p, m, s in CASES)
                         + "; the whole suite's five: 1:0:2 1:-1:2 2:1:2 2:0:1.5 random:-1:2")
    a = ap.parse_args(argv)
    cases = CASES
    if a.cases:
        cases = []
        for c in a.cases:
            try:
                pol, mean, sigma = c.split(":")
                if pol not in ("1", "2", "random"):
                    raise ValueError
                cases.append((pol, float(mean), float(sigma)))
            except ValueError:
                ap.error(f"--cases: expected POLICY:MEAN:SIGMA with POLICY 1, 2 or random, got {c!r}")
    cfg = DEFAULT_CONFIG
    x0 = gait_initial_state(1, 0.0, cfg)
    wpath = Path(a.walks)
    walks = json.loads(wpath.read_text()) if wpath.exists() else {}
    for pol, mean, sigma in cases:
        key = f"{pol}|{mean:g}|{sigma:g}|{a.walkers}|{a.max_steps}|{a.seed}"
        if key not in walks:
            fixed = 1 if pol == "random" else int(pol)      # random: the table's choice is ignored
            table = PolicyTable(x0[None], np.ones(10), np.full((1, 81), fixed, np.int8), {"d_max": 1.0})
            w = closed_loop_walks(table, mean, sigma, a.walkers, a.max_steps, a.seed, x0, cfg,
                                  random_choice=(pol == "random"), progress=True)
            walks[key] = jsonable(censored_mean(w.steps, w.censored))
            wpath.write_text(json.dumps(walks, indent=1))
    rows = []
    for mdir in a.meshes:
        mpath = Path(mdir) / "mesh.npz"
        mesh = load_mesh(mpath, expected_model_hash=cfg.model_hash())
        i0, _ = nearest_mesh_state(mesh.states, mesh.weights_r, x0)
        for method in a.maps:
            tmap = study_map(mesh, mpath, method, cfg)
            for pol, mean, sigma in cases:
                sim = walks[f"{pol}|{mean:g}|{sigma:g}|{a.walkers}|{a.max_steps}|{a.seed}"]
                n = mesh.n_states
                choice = np.full((n, 81), 0.5) if pol == "random" else np.full((n, 81), int(pol), np.int8)
                pred = chain_prediction(tmap, choice, terrain.slope_probabilities(mean, sigma), i0, 1)
                v = verdict(pred["predicted_mfpt"], sim)
                row = {"mesh": str(mdir), "n_states": n, "transitions": method, "policy": pol, "mean_deg": mean,
                       "sigma_deg": sigma, "predicted_mfpt": pred["predicted_mfpt"], "simulated_mean": sim["mean_steps"],
                       "ci": [sim["ci_low"], sim["ci_high"]], "ratio": v["ratio"], "verdict": v["verdict"]}
                rows.append(row)
                print(f"{mdir} ({n}) {method:12s} {pol:6s} N({mean:g},{sigma:g}^2): chain {row['predicted_mfpt']:.4g} "
                      f"model {sim['mean_steps']:.4g}  ratio {v['ratio']:.3g} {v['verdict']}", flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(jsonable(rows), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
