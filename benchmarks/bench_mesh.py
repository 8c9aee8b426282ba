"""Meshing rate: step simulations per second of Algorithm 1 on all cores (real step map).

Runs the first batches of a mesh from gait states and prints simulations per second of the whole
meshing loop (simulation + KD-tree decisions) next to the bare batch step rate in the same run,
so the decision overhead shows as a ratio. Usage: .venv/bin/python benchmarks/bench_mesh.py [--batches 6]
"""

import argparse
import math
import time

import numpy as np

from metastable.gait import find_gait
from metastable.mesh import CANDIDATES_PER_STATE, build_mesh
from metastable.step import step_batch


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", type=int, default=6)
    ap.add_argument("--batch-states", type=int, default=16)
    a = ap.parse_args()
    P = np.array([find_gait(1, math.radians(-2), perturbation_trials=0).state,
                  find_gait(2, math.radians(2), perturbation_trials=0).state])
    R = np.array([0.2, 0.19, 0.015, 0.065, 0.135, 0.85, 1.07, 0.16, 1.9, 0.69])
    build_mesh(P, R, 1.0, progress=False, batch_states=a.batch_states, stop_after_batches=1)  # warm-up
    sims = 0
    calls = []

    def counting(X, S, C, cfg):
        nonlocal sims
        sims += len(X)
        t = time.perf_counter()
        out = step_batch(X, S, C, cfg)
        calls.append(time.perf_counter() - t)
        return out

    t0 = time.perf_counter()
    build_mesh(P, R, 1.0, progress=False, batch_states=a.batch_states, stop_after_batches=a.batches, step_fn=counting)
    wall = time.perf_counter() - t0
    sim_time = sum(calls)
    print(f"meshing: {sims} step simulations ({sims // CANDIDATES_PER_STATE} source states) in {wall:.2f} s")
    print(f"meshing rate (all cores, incl. decisions): {sims / wall:10.0f} simulations/s")
    print(f"bare step_batch rate in the same run     : {sims / sim_time:10.0f} simulations/s")
    print(f"decision overhead: {100 * (wall - sim_time) / wall:.1f} % of the wall time")


if __name__ == "__main__":
    main()
