#!/usr/bin/env python
"""Mesh-fidelity study of docs/mesh_fidelity.md: which mesh and transition map make the chain's
predictions hold on the full model?

Each (mesh, transition map, policy, terrain) case is one ``metastable.validation.validate_policy``
run; results are appended to a JSON-lines file as they finish, so an interrupted study resumes.

    .venv/bin/python scripts/fidelity_study.py --meshes meshes/default_d2.0 meshes/default_d1.0 \
        --transitions paper knn:8 cell:8 --out docs/mesh_fidelity.jsonl --markdown docs/mesh_fidelity_table.md

Cases: zeta_1 on N(0, 2^2), zeta_2 on N(0, 1.5^2), random switching on N(-1, 2^2) (Table III), and
the optimal policy zeta_o(0) of each chain on N(0, 2^2) -- optimised policies are where a wrong
chain shows (they exploit its errors).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

CASES = (("1", 0.0, 2.0), ("2", 0.0, 1.5), ("random", -1.0, 2.0), ("optimal", 0.0, 2.0))


def main(argv=None) -> int:
    from metastable.config import DEFAULT_CONFIG
    from metastable.analysis.mesh import load_mesh
    from metastable.cli.pipeline import _transition_map
    from metastable.analysis.transitions import optimal_on_map
    from metastable.analysis.validation import jsonable, validate_policy
    from metastable.io.safeio import read_jsonl

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--meshes", nargs="+", required=True, help="mesh folders (each with mesh.npz)")
    ap.add_argument("--transitions", nargs="+", default=["paper"])
    ap.add_argument("--cases", nargs="*", default=None, help="subset, e.g. 1:0:2 optimal:0:2")
    ap.add_argument("--walkers", type=int, default=100)
    ap.add_argument("--max-steps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="JSON-lines results (resumed)")
    ap.add_argument("--markdown", help="write the table here too")
    a = ap.parse_args(argv)
    cases = CASES if not a.cases else [(c.split(":")[0], float(c.split(":")[1]), float(c.split(":")[2]))
                                       for c in a.cases]
    out = Path(a.out)
    done = {r["key"]: r for r in read_jsonl(out)}
    cfg = DEFAULT_CONFIG
    for mdir in a.meshes:
        mpath = Path(mdir) / "mesh.npz"
        mesh = load_mesh(mpath, expected_model_hash=cfg.model_hash())
        for method in a.transitions:
            tmap = None
            for pol, mean, sigma in cases:
                key = f"{mdir}|{method}|{pol}|{mean:g}|{sigma:g}|{a.walkers}|{a.max_steps}|{a.seed}"
                if key in done:
                    continue
                if tmap is None:
                    tmap = _transition_map(mesh, mpath, method, cfg, True)
                n = mesh.n_states
                if pol == "optimal":
                    choice = optimal_on_map(tmap, mean, sigma)
                elif pol == "random":
                    choice = np.full((n, 81), 0.5)
                else:
                    choice = np.full((n, 81), int(pol), np.int8)
                t0 = time.time()
                r = validate_policy(mesh, tmap, choice, cfg, mean_deg=mean, sigma_deg=sigma, walkers=a.walkers,
                                    max_steps=a.max_steps, seed=a.seed, policy_name=pol, progress=True)
                row = jsonable(r)
                row.update(key=key, mesh=str(mdir), n_states=n, d_max=mesh.d_max, wall_s=round(time.time() - t0, 1))
                done[key] = row
                with out.open("a") as fh:
                    fh.write(json.dumps(_plain(row)) + "\n")
                print(_line(row), file=sys.stderr, flush=True)
    rows = [r for r in done.values() if r["mesh"] in a.meshes]
    text = markdown(rows)
    print(text)
    if a.markdown:
        Path(a.markdown).write_text(text + "\n")
    return 0


def _plain(obj):
    from metastable.io.jsonio import jsonable

    return jsonable(obj)


def _line(r) -> str:
    s = r["simulated"]
    lb = ">= " if s["lower_bound"] else ""
    return (f"{r['mesh']} ({r['n_states']} states) {r['transitions']:8s} {r['policy']:8s} "
            f"N({r['mean_deg']:g},{r['sigma_deg']:g}^2): chain {r['predicted_mfpt']:.4g}  model {lb}{s['mean_steps']:.4g}"
            f"  ratio {r['ratio']:.3g}  {r['verdict']}")


def markdown(rows) -> str:
    lines = ["| mesh (states) | transitions | policy | terrain | chain MFPT | full model mean [95 % CI] | censored | ratio | verdict |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["mesh"], r["transitions"], r["policy"])):
        s = r["simulated"]
        lb = "≥ " if s["lower_bound"] else ""
        lines.append(f"| {Path(r['mesh']).name} ({r['n_states']}) | {r['transitions']} | {r['policy']} | "
                     f"N({r['mean_deg']:g}, {r['sigma_deg']:g}²) | {r['predicted_mfpt']:.4g} | {lb}{s['mean_steps']:.4g} "
                     f"[{s['ci_low']:.4g}, {s['ci_high']:.4g}] | {s['censored']}/{s['runs']} | {r['ratio']:.3g} | "
                     f"{r['verdict']} |")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
