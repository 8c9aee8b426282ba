"""Step-map throughput: the lockstep kernels vs the kernel before them and vs solve_ivp, same run.

Prints full-model step simulations per second of ``metastable.step.step_batch`` on one core and
on all cores, beside, in the same run and on the same inputs:

- the step map of revision 1a808d5 (the monolithic ``step_core`` before issue E part 2 / issue I),
  imported from git by benchmarks/pinned_kernel.py, whose outputs must be the same bit for bit;
- ``scipy.integrate.solve_ivp`` (RK45, rtol 1e-9, event on the guard) on the same model
  (metastable.reference), with the largest difference between the two next states;
- the integrator-step study: halving the step (substeps 2) moves the next state by at most this.

Two workloads: ``gait``, perturbed period-one gaits of both controllers on slopes in their ranges
(the figure quoted in issue E), and ``mesh``, random entries (state, slope, controller) of the
committed default mesh, i.e. what ``metastable mesh`` computes, falls included. Rates are the
best of ``--repeats`` wall-clock runs, the two kernels alternating; the one-core rate is also
given per CPU second (process time), which a busy machine disturbs less. The load average is
printed before and after: on a shared machine compare the ratios, not the absolute rates.

Targets (issue E): >= 1,500 steps/s per core, >= 100x solve_ivp, dt-converged to 1e-6.

Usage: .venv/bin/python benchmarks/bench_step.py [--steps 4000] [--reference-steps 6] [--no-pinned]
"""

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numba
import numpy as np

from metastable.config import DEFAULT_CONFIG
from metastable.dynamics.gait import find_gait
from metastable.dynamics.reference import reference_step
from metastable.dynamics.step import LANES, step, step_batch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pinned_kernel import PINNED_REVISION, load_pinned, pinned_config  # noqa: E402

MESH = Path(__file__).resolve().parents[1] / "meshes" / "default" / "mesh.npz"


def gait_workload(n, seed=0):
    g1 = find_gait(1, math.radians(-2.0), perturbation_trials=0).state
    g2 = find_gait(2, math.radians(2.0), perturbation_trials=0).state
    rng = np.random.default_rng(seed)
    ctrl = rng.integers(1, 3, n)
    base = np.where(ctrl[:, None] == 1, g1, g2)
    X = base + np.concatenate([np.zeros((n, 5)), rng.normal(0, 0.03, (n, 5))], axis=1)
    S = np.deg2rad(np.where(ctrl == 1, rng.uniform(-4, -1, n), rng.uniform(1, 4, n)))
    return X, S, ctrl


def mesh_workload(n, seed=0):
    states = np.load(MESH)["states"]
    rng = np.random.default_rng(seed)
    X = states[rng.integers(len(states), size=n)]
    S = np.deg2rad(-10.0 + rng.integers(81, size=n) / 4.0)
    return X, S, rng.integers(1, 3, n)


def timed(fn, X, S, C, cfg, threads):
    """(wall s, process s, outputs) of one call on ``threads`` threads."""
    numba.set_num_threads(threads)
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(X, S, C, cfg)
    return time.perf_counter() - t0, time.process_time() - c0, out


def rates(kernels, X, S, C, threads, repeats):
    """Best wall rate, best CPU rate and the outputs of every kernel, the kernels alternating."""
    best = {name: [math.inf, math.inf, None] for name in kernels}
    for name, (fn, cfg) in kernels.items():
        numba.set_num_threads(threads)
        fn(X[:LANES], S[:LANES], C[:LANES], cfg)       # compiled already; warm up
    for _ in range(repeats):
        for name, (fn, cfg) in kernels.items():
            wall, cpu, out = timed(fn, X, S, C, cfg, threads)
            b = best[name]
            b[0], b[1], b[2] = min(b[0], wall), min(b[1], cpu), out
    return {name: (len(X) / b[0], len(X) / b[1], b[2]) for name, b in best.items()}


def same_bits(a, b):
    return all(x.dtype == y.dtype and x.shape == y.shape and np.array_equal(np.ascontiguousarray(x).view(np.uint8),
                                                                           np.ascontiguousarray(y).view(np.uint8))
               for x, y in zip(a, b))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--reference-steps", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-pinned", action="store_true", help=f"skip the kernel of revision {PINNED_REVISION}")
    a = ap.parse_args()
    ncores = numba.config.NUMBA_NUM_THREADS
    load0 = os.getloadavg()
    kernels = {"new": (step_batch, DEFAULT_CONFIG)}
    if not a.no_pinned:
        old = load_pinned(PINNED_REVISION)
        kernels["old"] = (old.step.step_batch, pinned_config(old, DEFAULT_CONFIG))
    print(f"load average before: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} ({os.cpu_count()} CPUs); "
          f"lockstep lanes: {LANES}")
    r1_gait = None
    for wl_name, wl in (("gait", gait_workload), ("mesh", mesh_workload)):
        X, S, C = wl(a.steps)
        one = rates(kernels, X, S, C, 1, a.repeats)
        alln = rates(kernels, X, S, C, ncores, a.repeats)
        codes, dur = one["new"][2][1], one["new"][2][2]
        print(f"\n[{wl_name}] {a.steps} steps, {np.count_nonzero(codes == 0)} successful, mean swing time "
              f"{dur.mean():.3f} s, integrator step {DEFAULT_CONFIG.control_dt / DEFAULT_CONFIG.substeps * 1e3:g} ms")
        for name, label in (("new", "lockstep kernels"), ("old", f"kernel of {PINNED_REVISION}")):
            if name not in one:
                continue
            w1, c1, _ = one[name]
            wn, _, _ = alln[name]
            print(f"  {label:22s}: 1 core {w1:7.0f} steps/s ({c1:7.0f} per CPU s), {ncores} cores {wn:7.0f} steps/s "
                  f"(scaling {wn / w1:.2f}x)")
        if "old" in one:
            print(f"  speed-up vs {PINNED_REVISION}: 1 core {one['new'][0] / one['old'][0]:.2f}x "
                  f"(per CPU s {one['new'][1] / one['old'][1]:.2f}x), {ncores} cores "
                  f"{alln['new'][0] / alln['old'][0]:.2f}x; outputs bit-identical: "
                  f"{same_bits(one['new'][2], one['old'][2]) and same_bits(alln['new'][2], one['old'][2])}")
        if wl_name == "gait":
            r1_gait = one["new"][0]
            c1_gait = one["new"][1]
            old_gait = one.get("old")
            ok = np.flatnonzero(codes == 0)
            gait = (X, S, C, ok)
    # solve_ivp reference and the integrator-step study, on the gait workload
    X, S, C, ok = gait
    idx = ok[: a.reference_steps]
    worst = worst_t = t_ref = 0.0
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
    print(f"\nsolve_ivp RK45 (rtol 1e-9) reference: {ref_rate:.2f} steps/s ({rhs / len(idx):.0f} RHS calls per step)")
    print(f"speed-up per core vs solve_ivp: {r1_gait / ref_rate:.0f}x")
    print(f"max |next state difference| vs solve_ivp over {len(idx)} steps: {worst:.2e} (rad, rad/s); "
          f"max impact-time difference {worst_t:.2e} s")
    sub = ok[:200]
    numba.set_num_threads(ncores)
    x1 = step_batch(X[sub], S[sub], C[sub])[0]
    x2, codes2, _, _ = step_batch(X[sub], S[sub], C[sub], DEFAULT_CONFIG.replace(substeps=2))
    dt_diff = float(np.max(np.abs(x1 - x2))) if np.all(codes2 == 0) else math.inf
    print(f"integrator step halved (substeps 2) on {len(sub)} successful steps: max |next state change| {dt_diff:.2e}")
    load1 = os.getloadavg()
    print(f"load average after: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    # the per-core target on the gait workload, beside its same-run baselines. The wall rate on one
    # thread is what a core gives while the process is scheduled on it all the time; on a shared
    # machine (load above the core count) the process gets part of a core and the rate per CPU
    # second is the closer figure for a core of its own. Both are printed; the verdict names which.
    base = (f"; baseline kernel of {PINNED_REVISION}: {old_gait[0]:.0f} wall, {old_gait[1]:.0f} per CPU s "
            f"(ratio {r1_gait / old_gait[0]:.2f}x wall, {c1_gait / old_gait[1]:.2f}x per CPU s)") if old_gait else ""
    print(f"target >= 1500 steps/s/core (gait workload): {r1_gait:.0f} steps/s wall on 1 thread "
          f"[{'met' if r1_gait >= 1500 else 'NOT met'}], {c1_gait:.0f} per CPU second "
          f"[{'met' if c1_gait >= 1500 else 'NOT met'}]{base}")
    print(f"target >= 100x solve_ivp: {r1_gait / ref_rate:.0f}x ({r1_gait:.0f} vs {ref_rate:.2f} steps/s, same run) "
          f"[{'met' if r1_gait / ref_rate >= 100 else 'NOT met'}]")
    print(f"agreement with solve_ivp <= 1e-6: {worst:.2e} [{'met' if worst < 1e-6 else 'NOT met'}]; "
          f"dt-converged <= 1e-6: {dt_diff:.2e} [{'met' if dt_diff <= 1e-6 else 'NOT met'}]")


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    main()
