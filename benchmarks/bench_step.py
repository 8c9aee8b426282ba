"""Step-map throughput: compiled RK4 kernel vs a plain solve_ivp (RK45) reference, same run.

Prints full-model step simulations per second on one core and on all cores, the per-step time of
``scipy.integrate.solve_ivp`` (RK45, rtol 1e-9, event on the guard) on the same model, their ratio,
and the largest difference between the two next states. Targets (issue A): >= 1,500 steps/s per
core, >= 100x the reference, agreement to 1e-6.

Usage: .venv/bin/python benchmarks/bench_step.py [--steps 4000] [--reference-steps 6]
"""

import argparse
import math
import os
import time

import numba
import numpy as np

from metastable.gait import find_gait
from metastable.reference import reference_step
from metastable.step import step, step_batch


def workload(n, seed=0):
    g1 = find_gait(1, math.radians(-2.0), perturbation_trials=0).state
    g2 = find_gait(2, math.radians(2.0), perturbation_trials=0).state
    rng = np.random.default_rng(seed)
    ctrl = rng.integers(1, 3, n)
    base = np.where(ctrl[:, None] == 1, g1, g2)
    X = base + np.concatenate([np.zeros((n, 5)), rng.normal(0, 0.03, (n, 5))], axis=1)
    S = np.deg2rad(np.where(ctrl == 1, rng.uniform(-4, -1, n), rng.uniform(1, 4, n)))
    return X, S, ctrl


def rate(X, S, C, threads, repeats=3):
    numba.set_num_threads(threads)
    step_batch(X[:4], S[:4], C[:4])  # compiled already; warm caches
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        _, codes, dur, _ = step_batch(X, S, C)
        best = min(best, time.perf_counter() - t0)
    return len(X) / best, codes, float(dur.mean())


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--reference-steps", type=int, default=6)
    a = ap.parse_args()
    X, S, C = workload(a.steps)
    ncores = numba.config.NUMBA_NUM_THREADS
    r1, codes, mean_dur = rate(X, S, C, 1)
    rn, _, _ = rate(X, S, C, ncores)
    ok = np.flatnonzero(codes == 0)
    print(f"workload: {a.steps} steps (perturbed gaits of both controllers, slopes in their ranges), "
          f"{len(ok)} successful, mean swing time {mean_dur:.3f} s, integrator step 1 ms")
    print(f"compiled RK4, 1 core : {r1:10.0f} steps/s")
    print(f"compiled RK4, {ncores} cores: {rn:10.0f} steps/s  (scaling {rn / r1:.2f}x)")
    # reference
    idx = ok[: a.reference_steps]
    worst = 0.0
    worst_t = 0.0
    t_ref = 0.0
    rhs = 0
    for i in idx:
        t0 = time.perf_counter()
        xr, tr, n = reference_step(X[i], S[i], int(C[i]))
        t_ref += time.perf_counter() - t0
        rhs += n
        r = step(X[i], S[i], int(C[i]))
        worst = max(worst, float(np.max(np.abs(xr - r.next_state))))
        worst_t = max(worst_t, abs(tr - r.duration_s))
    ref_rate = len(idx) / t_ref
    print(f"solve_ivp RK45 (rtol 1e-9) reference: {ref_rate:10.2f} steps/s ({rhs / len(idx):.0f} RHS calls per step)")
    print(f"speed-up per core vs reference: {r1 / ref_rate:10.0f}x")
    print(f"max |next state difference| over {len(idx)} steps: {worst:.2e} (rad, rad/s); "
          f"max impact-time difference {worst_t:.2e} s")
    print(f"targets: >= 1500 steps/s/core [{'met' if r1 >= 1500 else 'NOT met'}], >= 100x "
          f"[{'met' if r1 / ref_rate >= 100 else 'NOT met'}], agreement 1e-6 [{'met' if worst < 1e-6 else 'NOT met'}]")


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    main()
