"""Time to compute each kind of switching policy on a mesh, beside same-run baselines.

For the committed default mesh (``meshes/default/mesh.npz``, 791 states) and, with ``--mesh``,
for another mesh file, times what ``metastable policy --kind K`` computes on the paper's
deterministic map (terrain N(mean, sigma^2), mean ``--mean-deg``, sigma ``--sigma-deg``):

* ``optimal``: zeta_o(mean), value iteration of eq. 36 for one mean (policy iteration, the default
  solver), and its same-run baseline, value iteration proper (``solver="sweeps"``), with whether
  the two policies are the same;
* ``suggested``: eq. 37, zeta_o at the mean of M where its MFPT peaks (65 means of value iteration
  plus the optimal curve's MFPTs);
* ``mfpt-optimal``: the undiscounted optimum (policy iteration on the absorbing chain);
* ``robust``: the optimal policy when the slope the policy is told carries Gaussian noise of
  ``--noise-deg`` (1 deg by default);
* ``two_step``: the optimal policy when it also sees the next step's slope, for one mean.

Every time is also given as a multiple of one exact MFPT of the fixed policy zeta_1 on the same
mesh in the same run (:func:`metastable.analysis.markov.mfpt_exact`, the unit cost of evaluating
a policy), so that runs at different loads compare. Times are the best of ``--repeats`` runs
(each kind compiled or loaded from numba's cache before timing). The load average is printed
before and after.

Usage: ``.venv/bin/python benchmarks/bench_policies.py [--mesh PATH] [--repeats 2] [--skip-default]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

DEFAULT_MESH = Path(__file__).resolve().parents[1] / "meshes" / "default" / "mesh.npz"


def _best(fn, repeats):
    """(best wall time [s], last result) of ``repeats`` calls of fn()."""
    best, res = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = fn()
        best = min(best, time.perf_counter() - t0)
    return best, res


def policy_kinds(T_d, tmap, mean_deg, sigma_deg, noise_deg):
    """The policy computations timed, name -> zero-argument callable returning a choice table."""
    from metastable import terrain
    from metastable.analysis import policies
    from metastable.analysis.lookahead import robust_policy
    from metastable.analysis.two_step import two_step_value_iteration

    probs = terrain.slope_probabilities(mean_deg, sigma_deg)
    return {
        "optimal": lambda: policies.optimal_policy(T_d, mean_deg, sigma_deg),
        "optimal, solver='sweeps' (baseline)": lambda: policies.optimal_policy(T_d, mean_deg, sigma_deg,
                                                                              solver="sweeps"),
        "suggested": lambda: policies.suggested_policy(T_d, sigma_deg=sigma_deg)[0],
        "mfpt-optimal": lambda: policies.mfpt_optimal_policy(T_d, probs).choice,
        f"robust (sigma_n = {noise_deg:g} deg)": lambda: robust_policy(tmap, mean_deg, sigma_deg, noise_deg),
        "two_step": lambda: two_step_value_iteration(tmap, probs, tol=1e-9)[0],
    }


def bench_mesh(path, a):
    """Time every kind on the mesh at ``path``; prints one table."""
    import numpy as np

    from metastable import terrain
    from metastable.analysis import markov, policies
    from metastable.analysis.mesh import load_mesh
    from metastable.analysis.transitions import TransitionMap

    mesh = load_mesh(path)
    T_d = mesh.T_d
    tmap = TransitionMap.from_deterministic(T_d)
    n = mesh.n_states
    print(f"\nmesh {path}: {n} states; load average {os.getloadavg()[0]:.2f}", flush=True)
    c1 = policies.fixed_policy(n, 1)
    probs = terrain.slope_probabilities(a.mean_deg, a.sigma_deg)
    markov.mfpt_exact(T_d, c1, probs)                                     # compile / load the cache
    unit, _ = _best(lambda: markov.mfpt_exact(T_d, c1, probs), max(3, a.repeats))
    print(f"  unit: one exact MFPT of zeta_1 (mean {a.mean_deg:g}, sigma {a.sigma_deg:g}): {unit * 1e3:.1f} ms",
          flush=True)
    kinds = policy_kinds(T_d, tmap, a.mean_deg, a.sigma_deg, a.noise_deg)
    if a.warm_up:
        # warm up every kind on a 60-state cut of the mesh (numba compiles or loads its cache)
        m = min(60, n)
        small = T_d[:m].copy()
        small[small >= m] = m
        for fn in policy_kinds(small, TransitionMap.from_deterministic(small), a.mean_deg, a.sigma_deg,
                               a.noise_deg).values():
            fn()
    rows = {}
    for name, fn in kinds.items():
        t, choice = _best(fn, a.repeats)
        rows[name] = (t, choice)
        print(f"  {name:38s} {t:9.3f} s  ({t / unit:8.2f} x the unit)", flush=True)
    t_pi, _ = rows["optimal"]
    t_vi, _ = rows["optimal, solver='sweeps' (baseline)"]
    # the two solvers' policies: the same, or differing only at ties (values within 1e-9)
    pi = policies.value_iteration(T_d, means_deg=[a.mean_deg], sigma_deg=a.sigma_deg)
    vi = policies.value_iteration(T_d, means_deg=[a.mean_deg], sigma_deg=a.sigma_deg, solver="sweeps")
    d = pi.choice(0) != vi.choice(0)
    ndiff = int(d.sum())
    gap = 0.0
    if ndiff:
        v = np.append(vi.values[0], 0.0)
        ii, jj = np.nonzero(d)
        gap = float(np.abs(v[T_d[ii, jj, 1]] - v[T_d[ii, jj, 0]]).max())
    dv = float(np.abs(pi.values[0] - vi.values[0]).max())
    same = ndiff == 0 or (gap <= 1e-9 and dv <= 1e-9)
    print(f"  optimal: policy iteration / value iteration proper = {t_pi / t_vi:.2f} ({t_vi / t_pi:.1f}x faster); "
          f"{ndiff} of {d.size} choices differ" + (f", where the controllers' values differ by <= {gap:.1e}" if ndiff
                                                     else "")
          + f"; values within {dv:.1e}: same policy or equal in value to 1e-9 [{'yes' if same else 'NO'}]", flush=True)
    print(f"  load average after: {os.getloadavg()[0]:.2f}", flush=True)
    return rows, unit


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mesh", type=Path, action="append", default=[],
                    help="another mesh .npz to time (repeatable), after the default mesh")
    ap.add_argument("--skip-default", action="store_true", help=f"do not time {DEFAULT_MESH.name} of meshes/default")
    ap.add_argument("--mean-deg", type=float, default=0.0)
    ap.add_argument("--sigma-deg", type=float, default=1.0)
    ap.add_argument("--noise-deg", type=float, default=1.0, help="lookahead noise of the robust policy [deg]")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--no-warm-up", dest="warm_up", action="store_false",
                    help="skip the warm-up on a small cut (first timings then include compilation)")
    a = ap.parse_args(argv)
    import numba

    print(f"numba threads {numba.config.NUMBA_NUM_THREADS}, load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} cores", flush=True)
    paths = ([] if a.skip_default else [DEFAULT_MESH]) + list(a.mesh)
    for p in paths:
        bench_mesh(p, a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
