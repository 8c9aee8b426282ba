#!/usr/bin/env python
"""Two-step lookahead study (issue G, part 2): how many more steps does seeing gamma[n+1] buy?

For each terrain mean, the one-step optimal policy zeta_o(mean) (eq. 36) and the two-step optimal
policy (metastable.analysis.two_step) are computed on the same chain, and their mean steps to
failure from the runner's start state are compared (chain predictions). Results are appended to
a JSON-lines file, so an interrupted study resumes.

    .venv/bin/python scripts/two_step_study.py --mesh meshes/default/mesh.npz --transitions kernel:0.5 \
        --means -2 -1 0 1 2 --sigma-deg 1 --out docs/two_step_gain.jsonl
    .venv/bin/python scripts/two_step_study.py --mesh meshes/default/mesh.npz --transitions kernel:0.5 \
        --means 0 --sigma-deg 3 --walkers 1600 --seed 5 --out docs/two_step_gain.jsonl
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def full_model_gain(mesh, one, two, mean_deg, sigma_deg, walkers, max_steps, seed, cfg, boot: int = 4000) -> dict:
    """Walk both tables on the full model with the same seed; the two-step gain in steps per fall."""
    from metastable.analysis.validation import closed_loop_walks, paired_gain
    from metastable.io.policy_table import PolicyTable
    from metastable.online import gait_initial_state

    x0 = gait_initial_state(1, 0.0, cfg)
    res, runs = {}, {}
    for name, choice in (("one_step", one), ("two_step", two)):
        table = PolicyTable(mesh.states, mesh.weights_r, choice, {"d_max": mesh.d_max})
        t0 = time.perf_counter()
        runs[name] = closed_loop_walks(table, mean_deg, sigma_deg, walkers, max_steps, seed, x0, cfg)
        res[f"{name}_walk_s"] = time.perf_counter() - t0
    g = paired_gain(runs["one_step"].steps, runs["one_step"].censored, runs["two_step"].steps,
                    runs["two_step"].censored, seed=seed, boot=boot)
    res["one_step_simulated"] = dict(g["a"], walk_s=res.pop("one_step_walk_s"))
    res["two_step_simulated"] = dict(g["b"], walk_s=res.pop("two_step_walk_s"))
    res.update(walkers=walkers, max_steps=max_steps, seed=seed, full_model_gain=g["gain"], full_model_gain_ci=g["ci"])
    return res


def main(argv=None) -> int:
    from metastable import terrain
    from metastable.analysis.mesh import load_mesh
    from metastable.analysis.two_step import two_step_passage_time_from, two_step_value_iteration
    from metastable.analysis.validation import nearest_mesh_state
    from metastable.cli.pipeline import _transition_map
    from metastable.config import DEFAULT_CONFIG
    from metastable.io.safeio import append_jsonl
    from metastable.online import gait_initial_state
    from metastable.analysis.transitions import passage_time_from, value_iteration_map

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mesh", required=True)
    ap.add_argument("--transitions", default="kernel:0.5")
    ap.add_argument("--means", nargs="+", type=float, default=[-2.0, -1.0, 0.0, 1.0, 2.0])
    ap.add_argument("--sigma-deg", type=float, default=1.0)
    ap.add_argument("--out", required=True, help="JSON-lines results (resumed)")
    ap.add_argument("--walkers", type=int, default=0, help="full-model walks of each policy (0: the chain only)")
    ap.add_argument("--max-steps", type=int, default=2000, help="cap of each walk [steps]")
    ap.add_argument("--seed", type=int, default=0, help="seed of the walks (the same for both policies)")
    a = ap.parse_args(argv)
    cfg = DEFAULT_CONFIG
    mesh = load_mesh(a.mesh, expected_model_hash=cfg.model_hash())
    tmap = _transition_map(mesh, a.mesh, a.transitions, cfg, True)
    i0, _ = nearest_mesh_state(mesh.states, mesh.weights_r, gait_initial_state(1, 0.0, cfg))
    out = Path(a.out)
    done = set()
    if out.exists():
        done = {json.loads(line)["key"] for line in out.read_text().splitlines() if line.strip()}
    for mean in a.means:
        key = f"{Path(a.mesh).parent.name}|{a.transitions}|{mean:g}|{a.sigma_deg:g}"
        if a.walkers > 0:
            key += f"|walk:{a.walkers}:{a.max_steps}:{a.seed}"
        if key in done:
            continue
        probs = terrain.slope_probabilities(mean, a.sigma_deg)
        t0 = time.perf_counter()
        one, _ = value_iteration_map(tmap, probs)
        t_one = time.perf_counter() - t0
        psi_one = passage_time_from(tmap, one, probs, i0)
        t0 = time.perf_counter()
        two, _ = two_step_value_iteration(tmap, probs, tol=1e-9)
        t_two = time.perf_counter() - t0
        t0 = time.perf_counter()
        psi_two = two_step_passage_time_from(tmap, two, probs, i0)
        t_mfpt = time.perf_counter() - t0
        row = {"key": key, "mesh": a.mesh, "n_states": mesh.n_states, "transitions": a.transitions,
               "mean_deg": mean, "sigma_deg": a.sigma_deg, "one_step_mfpt": psi_one, "two_step_mfpt": psi_two,
               "gain": psi_two / psi_one, "one_step_vi_s": t_one, "two_step_vi_s": t_two,
               "two_step_mfpt_s": t_mfpt, "two_step_table_mb": two.nbytes / 1e6}
        if a.walkers > 0:
            row.update(full_model_gain(mesh, one, two, mean, a.sigma_deg, a.walkers, a.max_steps, a.seed, cfg))
        append_jsonl(out, row)
        print(f"mean {mean:g}: one-step {psi_one:.5g}, two-step {psi_two:.5g} (x{psi_two / psi_one:.3f}); "
              f"VI {t_one:.1f} s / {t_two:.1f} s, two-step MFPT {t_mfpt:.1f} s", file=sys.stderr, flush=True)
        if a.walkers > 0:
            lo, hi = row["full_model_gain_ci"]
            print(f"  full model ({a.walkers} walkers each, seed {a.seed}): one-step "
                  f"{row['one_step_simulated']['rate_mfpt']:.5g}, two-step {row['two_step_simulated']['rate_mfpt']:.5g} "
                  f"steps per fall (x{row['full_model_gain']:.3f} [{lo:.3f}, {hi:.3f}])", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
