#!/usr/bin/env python
"""Undiscounted MFPT-optimal policy against the paper's discounted optimum (issue G, part 3).

At every terrain mean mu of M (sigma fixed), on one mesh and transition map:

- zeta_o_mu: value iteration of eq. 36 with alpha = 0.95 (the paper's stand-in for MFPT);
- zeta_m_mu: :func:`metastable.analysis.policies.mfpt_optimal_policy`, policy iteration on the
  absorbing chain, started from zeta_o_mu, maximising the mean passage time to failure psi from
  every mesh state.

For both it records the system MFPT (eq. 23, quasi-stationary), psi from the mesh state nearest the
runner's start state, and how many (state, slope) entries the undiscounted optimum changed. Rows
are appended to a JSON-lines file as each mean finishes, so an interrupted study resumes;
``--plot`` draws both curves and their ratio.

    .venv/bin/python scripts/undiscounted_study.py --mesh meshes/default/mesh.npz --transitions kernel:0.5 \
        --out docs/undiscounted.jsonl --plot docs/undiscounted.png
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path



def run(mesh_path: str, transitions: str, means, sigma_deg: float, out: Path, progress: bool) -> list[dict]:
    """Compare zeta_o_mu and zeta_m_mu at every mean not yet in ``out``; return all rows of ``out``."""
    import numpy as np

    from metastable import terrain
    from metastable.analysis import markov
    from metastable.analysis.mesh import load_mesh
    from metastable.analysis.policies import mfpt_optimal_policy
    from metastable.analysis.transitions import passage_time_from, value_iteration_map
    from metastable.analysis.validation import nearest_mesh_state
    from metastable.cli.pipeline import _transition_map
    from metastable.config import DEFAULT_CONFIG
    from metastable.io.safeio import append_jsonl, read_jsonl
    from metastable.online import gait_initial_state

    cfg = DEFAULT_CONFIG
    mesh = load_mesh(mesh_path, expected_model_hash=cfg.model_hash())
    tmap = _transition_map(mesh, mesh_path, transitions, cfg, progress)
    i0, _ = nearest_mesh_state(mesh.states, mesh.weights_r, gait_initial_state(1, 0.0, cfg))
    key_base = f"{Path(mesh_path).parent.name}/{Path(mesh_path).name}|{transitions}|{sigma_deg:g}"
    done = {r["key"]: r for r in read_jsonl(out)}
    for mu in means:
        key = f"{key_base}|{mu:g}"
        if key in done:
            continue
        p = terrain.slope_probabilities(float(mu), sigma_deg)
        t0 = time.perf_counter()
        zo, _ = value_iteration_map(tmap, p)
        t_vi = time.perf_counter() - t0
        t0 = time.perf_counter()
        zm = mfpt_optimal_policy(tmap, p, start=zo)
        t_pi = time.perf_counter() - t0
        row = {"key": key, "mesh": mesh_path, "n_states": int(mesh.n_states), "transitions": transitions,
               "mean_deg": float(mu), "sigma_deg": sigma_deg, "start_index": int(i0)}
        for name, choice in (("zeta_o", zo), ("zeta_m", zm.choice)):
            ch = tmap.chain(choice, p)
            row[f"{name}_system_mfpt"] = float(markov.quasi_stationary(ch.Q, ch.p_fail).mfpt)
            row[f"{name}_start_psi"] = float(passage_time_from(tmap, choice, p, i0))
        row.update(entries_changed=int(np.count_nonzero(zm.choice != zo)), iterations=zm.iterations,
                   converged=bool(zm.converged), resolution_steps=float(zm.resolution),
                   discounted_vi_s=t_vi, policy_iteration_s=t_pi)
        append_jsonl(out, row)
        done[key] = row
        if progress:
            print(f"mu {mu:+.3f}: system MFPT zeta_o {row['zeta_o_system_mfpt']:.4g} zeta_m "
                  f"{row['zeta_m_system_mfpt']:.4g} (x{row['zeta_m_system_mfpt'] / row['zeta_o_system_mfpt']:.4f}); "
                  f"{row['entries_changed']} entries changed, {zm.iterations} evaluations, {t_pi:.1f} s",
                  file=sys.stderr, flush=True)
    return [r for r in done.values() if r["key"].startswith(key_base + "|")]


def plot(rows: list[dict], path: Path) -> None:
    """Both policies' system MFPT over the means, and the ratio zeta_m / zeta_o."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = sorted(rows, key=lambda r: r["mean_deg"])
    mu = np.array([r["mean_deg"] for r in rows])
    zo = np.array([r["zeta_o_system_mfpt"] for r in rows])
    zm = np.array([r["zeta_m_system_mfpt"] for r in rows])
    f, (a, b) = plt.subplots(2, 1, figsize=(6.4, 5.6), sharex=True, gridspec_kw={"height_ratios": [3, 1.3]})
    a.semilogy(mu, np.maximum(zo, 1), marker=".", label="ζoμ (eq. 36, α = 0.95)")
    a.semilogy(mu, np.maximum(zm, 1), marker=".", ls="--", label="ζmμ (undiscounted, most steps to failure)")
    a.set_ylabel("system MFPT [steps] (chain, eq. 23)")
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=8)
    a.set_title(f"Discounted vs undiscounted optimum: {rows[0]['transitions']} on {rows[0]['n_states']} states "
                f"(σ = {rows[0]['sigma_deg']:g}°)", fontsize=9)
    b.plot(mu, zm / zo, marker=".", color="C2")
    b.axhline(1.0, color="0.5", lw=0.8)
    b.set_ylabel("ζm / ζo")
    b.set_xlabel("mean slope μ [deg]")
    b.grid(True, alpha=0.3)
    f.tight_layout()
    f.savefig(path, dpi=110)
    plt.close(f)


def main(argv=None) -> int:
    """Command line: see the module docstring."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mesh", default="meshes/default/mesh.npz")
    ap.add_argument("--transitions", default="kernel:0.5", help="paper, knn:K, kernel:H or cell:K")
    ap.add_argument("--sigma-deg", type=float, default=1.0)
    ap.add_argument("--means", type=float, nargs="*", help="means [deg]; default the paper's M")
    ap.add_argument("--out", type=Path, required=True, help="JSON-lines file (appended; resumes)")
    ap.add_argument("--plot", type=Path)
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    from metastable import terrain

    means = terrain.MEANS_DEG if a.means is None else a.means
    rows = run(a.mesh, a.transitions, means, a.sigma_deg, a.out, not a.quiet)
    if a.plot and rows:
        plot(rows, a.plot)
    ratios = [r["zeta_m_system_mfpt"] / r["zeta_o_system_mfpt"] for r in rows]
    if ratios:
        print(f"{len(rows)} means: zeta_m / zeta_o system MFPT from {min(ratios):.4f} to {max(ratios):.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
