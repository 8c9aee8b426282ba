#!/usr/bin/env python
"""Score transition maps of one mesh against a validation suite's full-model walks, without new walks.

The suite's walks (``metastable validate --suite``) do not depend on the chain: the fixed
controllers, random switching and the policy *table* are walked as they are. So every map of the
same mesh can be judged against them: the chain's prediction of each case from the start state's
mesh state, and the verdict rule of ``metastable.analysis.validation.verdict``. Prints one line
per map (docs/mesh_fidelity.md, "The whole suite on every map").

    .venv/bin/python scripts/suite_on_maps.py --mesh meshes/default/mesh.npz --table policies/default.npz \
        --suite docs/validation_suite_default.json --maps paper kernel:0.1 kernel:0.25 kernel:0.5 knn:8 mean:16

``mean:K`` is the mean-preserving map of the study: each raw successor spread over its K nearest
mesh states with simplex weights whose weighted mean reproduces it (least squares in the weighted
space of eq. 15, by projected gradient). ``cellfail:K``: cell-aware failures with the centre's
successor (``scripts/map_scan.py``, ``cell_failure_map``).
"""

from __future__ import annotations

import argparse
import json

import numba as nb
import numpy as np


@nb.njit(cache=True)
def _simplex_least_squares(A, b, iters):
    """min ||A w - b||^2 over the probability simplex, by projected gradient from w = e_0."""
    k = A.shape[1]
    w = np.zeros(k)
    w[0] = 1.0
    AtA = A.T @ A
    Atb = A.T @ b
    step = 1.0 / max(np.trace(AtA), 1e-12)
    for _ in range(iters):
        y = w - step * (AtA @ w - Atb)
        u = np.sort(y)[::-1]
        css = 0.0
        theta = 0.0
        for j in range(k):
            css += u[j]
            t = (css - 1.0) / (j + 1)
            if u[j] - t > 0:
                theta = t
        for j in range(k):
            w[j] = max(y[j] - theta, 0.0)
    return w


@nb.njit(cache=True)
def _mean_preserving_weights(P, X, idx, iters):
    M, k = idx.shape
    W = np.zeros((M, k))
    A = np.empty((P.shape[1], k))
    b = np.zeros(P.shape[1])
    for r in range(M):
        for m in range(k):
            for c in range(P.shape[1]):
                A[c, m] = P[idx[r, m], c] - X[r, c]
        W[r] = _simplex_least_squares(A, b, iters)
    return W


def mean_preserving_map(mesh, raw, k: int, iters: int = 300):
    """The ``mean:K`` map of the module docstring."""
    from metastable.analysis.transitions import N_SLOPES, TransitionMap, _nearest

    n = mesh.n_states
    ok, _, idx = _nearest(mesh, raw, k)
    inv = 1.0 / mesh.weights_r
    X = np.ascontiguousarray(raw.reshape(-1, 10)[ok] * inv)
    W = _mean_preserving_weights(np.ascontiguousarray(mesh.states * inv), X, idx.astype(np.int64), iters)
    succ = np.full((ok.size, k), n, np.int32)
    weight = np.zeros((ok.size, k))
    weight[:, 0] = 1.0
    succ[ok] = idx
    weight[ok] = W / W.sum(axis=1, keepdims=True)
    return TransitionMap(succ.reshape(n, N_SLOPES, 2, k), weight.reshape(n, N_SLOPES, 2, k), f"mean:{k}")


def main(argv=None) -> int:
    from metastable import terrain
    from metastable.analysis.mesh import load_mesh
    from metastable.analysis.validation import verdict
    from metastable.cli.pipeline import _raw_successors
    from metastable.config import DEFAULT_CONFIG
    from metastable.io.policy_table import load_policy_table
    from metastable.analysis.transitions import passage_time_from

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mesh", required=True)
    ap.add_argument("--table", required=True, help="the policy table the suite walked")
    ap.add_argument("--suite", required=True, help="JSON written by metastable validate --suite")
    ap.add_argument("--maps", nargs="+", default=["paper", "kernel:0.1", "kernel:0.25", "kernel:0.35", "kernel:0.5",
                                                  "kernel:0.75", "knn:8", "mean:16"])
    a = ap.parse_args(argv)
    cfg = DEFAULT_CONFIG
    mesh = load_mesh(a.mesh, expected_model_hash=cfg.model_hash())
    table = load_policy_table(a.table, expected_model_hash=cfg.model_hash()).choice
    rows = json.load(open(a.suite))["rows"]
    n = mesh.n_states

    def choice_for(row):
        name = row["policy"]
        if name.startswith("zeta_1"):
            return np.ones((n, terrain.N_SLOPES), np.int8)
        if name.startswith("zeta_2"):
            return np.full((n, terrain.N_SLOPES), 2, np.int8)
        if name.startswith("random"):
            return np.full((n, terrain.N_SLOPES), 0.5)
        return table

    for spec in a.maps:
        if spec.startswith("mean:"):
            tmap = mean_preserving_map(mesh, _raw_successors(mesh, a.mesh, cfg, True), int(spec.split(":")[1]))
        else:
            from map_scan import study_map            # scripts/map_scan.py, beside this script
            tmap = study_map(mesh, a.mesh, spec, cfg)
        cells, ok = [], 0
        for r in rows:
            probs = terrain.slope_probabilities(r["mean_deg"], r["sigma_deg"])
            psi = passage_time_from(tmap, choice_for(r), probs, r["start_mesh_index"])
            v = verdict(psi, r["simulated"])
            ok += v["verdict"] == "consistent"
            cells.append(f"{psi:.4g} ({v['ratio']:.2f}{v['verdict'][0]})")
        print(f"| {spec} | {ok}/{len(rows)} | " + " ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
