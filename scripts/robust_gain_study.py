#!/usr/bin/env python
"""Paired full-model test of a robust policy against a baseline under lookahead noise (issue G).

Both tables are walked with the same seed, so walker w meets the same slopes and the same noise on
what it is told under both; only the choices differ. For every noise level sigma_n: each table's
``metastable validate``-style run (the chain's prediction read through the noise, on the table's
``prediction_transitions``; closed-loop walks of the full model), and the paired gain of the second
table over the first in walker-steps per fall with a paired bootstrap interval
(:func:`metastable.analysis.validation.paired_gain`). Rows are appended to a JSON-lines file as they
finish, so an interrupted study resumes.

    .venv/bin/python scripts/robust_gain_study.py policies/default.npz policies/robust_noise_1deg.npz \
        --noise 1 --mean-deg 0 --sigma-deg 3 --walkers 3200 --max-steps 2000 --out docs/robust_gain.jsonl
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def _load(path, predict):
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from lookahead_noise_study import load_table

    return load_table(path, predict, progress=True)


def main(argv=None) -> int:
    import numpy as np

    from metastable.analysis.validation import paired_gain, validate_policy
    from metastable.io.jsonio import jsonable
    from metastable.io.safeio import append_jsonl, read_jsonl

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("baseline", help="policy table A (e.g. policies/default.npz)")
    ap.add_argument("robust", help="policy table B, the one whose gain over A is measured")
    ap.add_argument("--noise", nargs="+", type=float, default=[1.0], help="lookahead noise levels sigma_n [deg]")
    ap.add_argument("--mean-deg", type=float, default=None, help="terrain mean (default: the tables')")
    ap.add_argument("--sigma-deg", type=float, default=None, help="terrain spread (default: the tables')")
    ap.add_argument("--predict-transitions", default=None, help="chain of the predictions (default: the tables')")
    ap.add_argument("--walkers", type=int, default=400)
    ap.add_argument("--max-steps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--boot", type=int, default=4000)
    ap.add_argument("--out", required=True, help="JSON-lines results (resumed)")
    ap.add_argument("--plot", help="figure: MFPT against sigma_n for both tables (the chain's curves on a grid, "
                                   "the full model's walker-steps per fall at every noise level of --out)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    done = {r["key"] for r in read_jsonl(out)}
    loaded = {path: _load(path, a.predict_transitions) for path in (a.baseline, a.robust)}
    ta, _, cfg_a, mesh_a, tmap_a, meth_a = loaded[a.baseline]
    tb, _, cfg_b, mesh_b, tmap_b, meth_b = loaded[a.robust]
    if cfg_a.model_hash() != cfg_b.model_hash():
        raise SystemExit("the two tables belong to different models")
    mean = float(ta.metadata["mean_deg"]) if a.mean_deg is None else a.mean_deg
    sigma = float(ta.metadata["sigma_deg"]) if a.sigma_deg is None else a.sigma_deg
    for noise in a.noise:
        key = f"{Path(a.baseline).name}|{Path(a.robust).name}|{mean:g}|{sigma:g}|{noise:g}|{a.walkers}|{a.max_steps}|{a.seed}"
        if key in done:
            continue
        rows, walks = {}, {}
        for name, table, cfg, mesh, tmap in (("a", ta, cfg_a, mesh_a, tmap_a), ("b", tb, cfg_b, mesh_b, tmap_b)):
            t0 = time.perf_counter()
            res, w = validate_policy(mesh, tmap, table.choice, cfg, mean_deg=mean, sigma_deg=sigma, walkers=a.walkers,
                                     max_steps=a.max_steps, seed=a.seed, lookahead_noise_deg=noise, progress=True,
                                     policy_name=str(table.metadata.get("policy_kind", "")), return_walks=True)
            rows[name] = {k: v for k, v in jsonable(res).items() if not k.startswith("survival")}
            rows[name]["walk_s"] = time.perf_counter() - t0
            walks[name] = w
        g = paired_gain(walks["a"].steps, walks["a"].censored, walks["b"].steps, walks["b"].censored,
                        seed=a.seed, boot=a.boot)
        row = {"key": key, "baseline": a.baseline, "robust": a.robust, "mean_deg": mean, "sigma_deg": sigma,
               "noise_deg": noise, "walkers": a.walkers, "max_steps": a.max_steps, "seed": a.seed,
               "prediction_transitions": [meth_a, meth_b], "baseline_run": rows["a"], "robust_run": rows["b"],
               "chain_gain": rows["b"]["predicted_mfpt"] / rows["a"]["predicted_mfpt"],
               "full_model_gain": g["gain"], "full_model_gain_ci": g["ci"], "p_not_better": g["p_not_better"],
               "same_walks": bool(np.array_equal(walks["a"].steps, walks["b"].steps))}
        append_jsonl(out, jsonable(row))
        sa, sb = rows["a"]["simulated"], rows["b"]["simulated"]
        print(f"sigma_n {noise:g} on N({mean:g}, {sigma:g}^2): chain {rows['a']['predicted_mfpt']:.4g} -> "
              f"{rows['b']['predicted_mfpt']:.4g} (x{row['chain_gain']:.3f}); full model {sa['rate_mfpt']:.4g} "
              f"({sa['falls']} falls) -> {sb['rate_mfpt']:.4g} ({sb['falls']} falls) steps per fall, "
              f"x{g['gain']:.3f} [{g['ci'][0]:.3f}, {g['ci'][1]:.3f}], Pr(not better) {g['p_not_better']:.3f}",
              file=sys.stderr, flush=True)
    if a.plot:
        plot_pair(read_jsonl(out), a.baseline, a.robust, mean, sigma, a.plot, loaded=loaded)
    return 0


def plot_pair(rows, baseline, robust, mean, sigma, path, grid=None, loaded=None):
    """The pair's rows of this terrain, drawn by the noise study's figure (chain dashed, full model
    with 95 % intervals). ``loaded``: the tables as :func:`_load` returned them."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from lookahead_noise_study import chain_curves, plot

    grid = grid or [i * 0.25 for i in range(11)]
    pts = []
    for r in rows:
        if (r["baseline"], r["robust"], r["mean_deg"], r["sigma_deg"]) != (baseline, robust, mean, sigma):
            continue
        for table, run in ((baseline, r["baseline_run"]), (robust, r["robust_run"])):
            pts.append({"table": table, "noise_deg": r["noise_deg"], "predicted_mfpt": run["predicted_mfpt"],
                        "simulated": run["simulated"], "mean_deg": mean, "sigma_deg": sigma})
    curves = chain_curves([baseline, robust], grid, mean_deg=mean, sigma_deg=sigma, loaded=loaded)
    plot(pts, path, curves, grid)


if __name__ == "__main__":
    raise SystemExit(main())
