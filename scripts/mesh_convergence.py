#!/usr/bin/env python
"""MFPT as the mesh is refined (docs/reproduction.md): Table III's cases and the design terrain on
several meshes, on one transition map, beside the full model's Table III Simulation column.

For every mesh and case: the exact system MFPT (eq. 23, phi . p; the failing step counted) of the
fixed controllers, random switching or the chain's own optimal policy zeta_o(0). Rows are appended
to a JSON-lines file as each finishes (an interrupted run resumes); a Markdown table is printed,
with the ratio chain / full model where ``--simulation`` (``docs/table3_default.json``) has the case.

    .venv/bin/python scripts/mesh_convergence.py --meshes meshes/default/mesh.npz /work/meshes-big/d0.35/mesh.npz \
        /work/meshes-big/d0.175/mesh.npz /work/meshes-big/d0.0875/mesh.npz --out convergence.jsonl \
        --simulation docs/table3_default.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

CASES = (("1", 0.0, 1.0), ("2", 0.0, 1.0), ("optimal", 0.0, 1.0),   # the design terrain
         ("1", 0.0, 3.0), ("1", 0.0, 2.0), ("2", 0.0, 1.5), ("2", 1.0, 3.0), ("random", -1.0, 2.0))  # Table III
"""(policy, mean [deg], sigma [deg]) of every column."""



def run(meshes, transitions: str, out: Path) -> dict:
    """Every (mesh, case) not yet in ``out``; returns all rows of ``out`` by key."""
    from metastable import terrain
    from metastable.analysis.mesh import load_mesh
    from metastable.analysis.transitions import mfpt_on_map, optimal_on_map
    from metastable.cli.pipeline import _transition_map
    from metastable.config import DEFAULT_CONFIG
    from metastable.io.safeio import append_jsonl, read_jsonl

    import numpy as np

    cfg = DEFAULT_CONFIG
    done = {r["key"]: r for r in read_jsonl(out)}
    for path in meshes:
        mesh = tmap = None
        for pol, mu, sigma in CASES:
            key = f"{path}|{transitions}|{pol}|{mu:g}|{sigma:g}"
            if key in done:
                continue
            if mesh is None:
                mesh = load_mesh(path, expected_model_hash=cfg.model_hash())
                tmap = _transition_map(mesh, path, transitions, cfg, True)
            n = mesh.n_states
            if pol == "optimal":
                choice = optimal_on_map(tmap, mu, sigma)
            elif pol == "random":
                choice = np.full((n, terrain.N_SLOPES), 0.5)
            else:
                choice = np.full((n, terrain.N_SLOPES), int(pol), np.int8)
            res = mfpt_on_map(tmap, choice, terrain.slope_probabilities(mu, sigma))
            row = {"key": key, "mesh": str(path), "n_states": int(n), "d_max": float(mesh.d_max),
                   "transitions": transitions, "policy": pol, "mean_deg": mu, "sigma_deg": sigma,
                   "mfpt": float(res.mfpt)}
            append_jsonl(out, row)
            done[key] = row
            print(f"{path} ({n}) {pol} N({mu:g}, {sigma:g}^2): {res.mfpt:.4g}", file=sys.stderr, flush=True)
    return done


def _simulation(path) -> dict:
    """(controller, mean, sigma) -> the full model's mean steps to failure, from Table III's JSON."""
    if not path:
        return {}
    data = json.loads(Path(path).read_text())
    data = data[0] if isinstance(data, list) else data          # identify --table3: a list of variants
    rows = data["rows"]
    sims = {}
    for r in rows:
        sims[(str(r["controller"]), float(r["mean_deg"]), float(r["sigma_deg"]))] = float(r["mean_steps"])
    return sims


def table(rows: dict, meshes, transitions: str, sims: dict) -> str:
    """The Markdown table of docs/reproduction.md (one row per mesh, one column per case)."""
    head = "| mesh (d_max) | " + " | ".join(f"{'ζ' + p if p in '12' else p} N({m:g}, {s:g}²)" for p, m, s in CASES) + " |"
    lines = [head, "|" + "---|" * (len(CASES) + 1)]
    for path in meshes:
        cells = []
        meta = None
        for pol, mu, sigma in CASES:
            r = rows.get(f"{path}|{transitions}|{pol}|{mu:g}|{sigma:g}")
            meta = meta or r
            if r is None:
                cells.append("–")
                continue
            sim = sims.get((pol, mu, sigma))
            cells.append(f"{r['mfpt']:.3g}" + (f" ({r['mfpt'] / sim:.2f})" if sim else ""))
        label = f"{meta['n_states']:,} ({meta['d_max']:g})" if meta else str(path)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    if sims:
        lines.append("| full model | " + " | ".join(f"{sims[c]:.3g}" if c in sims else "–" for c in CASES) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    """Command line: see the module docstring."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--meshes", nargs="+", required=True, help="mesh.npz files, coarse to fine")
    ap.add_argument("--transitions", default="paper")
    ap.add_argument("--out", type=Path, required=True, help="JSON-lines file (appended; resumes)")
    ap.add_argument("--simulation", help="Table III full-model results (metastable identify --table3 JSON)")
    a = ap.parse_args(argv)
    rows = run(a.meshes, a.transitions, a.out)
    print(table(rows, a.meshes, a.transitions, _simulation(a.simulation)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
