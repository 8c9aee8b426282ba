"""Benchmark of metastable.analysis.markov and metastable.analysis.policies on a synthetic paper-sized chain.

The transition map is random but structured like a real mesh: states sit on a 373 x 373 grid of
a 2-D "gait manifold"; a step contracts the state towards a point set by the slope and the
controller (factor 0.6 plus a little noise), so the chain mixes in tens of steps as the real mesh
does (SPEC.md section 10: 34 power-iteration sweeps); each controller fails with a probability
that grows with the distance of the slope from its comfortable range.

Prints (no assertions):
* exact MFPT of one policy (zeta_1 at mean 0): pattern build, power-iteration sweeps, total;
* MFPT over all 65 means for one policy: the block iteration against the previous mean-by-mean
  iteration in the same run (ratio and largest difference), unless --quick;
* value iteration of 65 means: the baseline, value iteration proper (``solver="sweeps"``, 16
  means per pass over the compacted T_d), per-sweep cost measured in this run and extrapolated to
  65 x 1000 sweeps (a real run would take ~20 minutes); the new default, policy iteration
  (``solver="policy"``), a real run of all 65 means, and the ratio; then a real run of value
  iteration's default stopping rule on every 16th mean, whether its policies are the same as
  policy iteration's (and where not, how close to a tie the differing choices are) and its time
  scaled to 65 means; with --vi-oracle also the test oracle (8 means per pass over T_d).

Usage: ``python benchmarks/bench_markov.py [--n-states 139241] [--threads 2] [--quick]``.
The machine has 2 cores shared with other work: numbers vary with its load (printed).
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def synthetic_transition_map(n_states: int = 139241, seed: int = 0, contraction: float = 0.6):
    import numpy as np
    from metastable import terrain

    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n_states)))
    i = np.arange(n_states)
    u = (i % side + 0.5) / side
    w = (i // side + 0.5) / side
    s = terrain.SLOPES_DEG / 10.0
    T = np.empty((n_states, 81, 2), np.int32)
    for z in range(2):
        sign = 2 * z - 1
        un = contraction * u[:, None] + (1 - contraction) * (0.5 + 0.45 * s[None, :]) \
            + rng.normal(0, 0.01, (n_states, 81))
        wn = contraction * w[:, None] + (1 - contraction) * (0.5 + 0.3 * sign * s[None, :]) \
            + rng.normal(0, 0.01, (n_states, 81))
        un = np.clip(un, 0, 1 - 1e-12)
        wn = np.clip(wn, 0, 1 - 1e-12)
        nxt = np.minimum((np.floor(wn * side) * side + np.floor(un * side)).astype(np.int64), n_states - 1)
        bad = np.abs(s[None, :] - sign * 0.1) * 10 - 4.0 + 2 * np.abs(w[:, None] - 0.5)
        nxt[rng.random((n_states, 81)) < np.clip(bad / 6, 0, 1)] = n_states
        T[:, :, z] = nxt
    return T


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-states", type=int, default=139241)
    ap.add_argument("--threads", type=int, default=None, help="NUMBA_NUM_THREADS (default: numba's)")
    ap.add_argument("--quick", action="store_true", help="skip the 65-mean MFPT curve")
    ap.add_argument("--vi-sweeps", type=int, default=30, help="sweeps timed for the extrapolation")
    ap.add_argument("--repeats", type=int, default=2, help="alternating repetitions of each timing")
    ap.add_argument("--vi-oracle", action="store_true", help="also time the test oracle (the implementation "
                    "before issue 9: 8 means per pass over the full T_d)")
    ap.add_argument("--vi-check-every", type=int, default=16, help="check the policies of every k-th mean "
                    "against value iteration proper (0: no check)")
    ap.add_argument("--eigs", action="store_true", help="also time the paper's 1/(1-lambda2) (ARPACK)")
    ap.add_argument("--no-vi", action="store_true", help="skip value iteration")
    args = ap.parse_args(argv)
    if args.threads:
        os.environ["NUMBA_NUM_THREADS"] = str(args.threads)

    import numba
    import numpy as np

    from metastable import terrain
    from metastable.analysis import markov
    from metastable.analysis import policies

    print(f"threads {numba.config.NUMBA_NUM_THREADS}, load average {os.getloadavg()[0]:.2f} "
          f"on {os.cpu_count()} cores", flush=True)
    t = time.perf_counter()
    T = synthetic_transition_map(args.n_states)
    n = T.shape[0]
    print(f"synthetic T_d: N = {n}, {T.nbytes / 1e6:.0f} MB, failure fraction "
          f"{(T == n).mean():.3f}, built in {time.perf_counter() - t:.1f} s", flush=True)

    # warm up (numba compiles or loads its cache)
    small = T[:1000].copy()
    small[small >= 1000] = 1000
    markov.mfpt_exact(small, np.ones((1000, 81), np.int8), terrain.slope_probabilities(0.0, 1.0))
    policies.value_iteration(small, means_deg=[0.0], max_sweeps=10, solver="sweeps")

    c1 = policies.fixed_policy(n, 1)
    p = terrain.slope_probabilities(0.0, 1.0)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        res = markov.mfpt_exact(T, c1, p)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    Tv = markov.validate_transition_map(T)
    cv, _ = markov.validate_choice(c1, n)
    pat = markov._Pattern(Tv, cv, False)
    t_build = time.perf_counter() - t0
    print(f"MFPT exact (zeta_1, mean 0): Psi = {res.mfpt:.6g} in {res.sweeps} sweeps; "
          f"best {min(times):.3f} s, median {sorted(times)[1]:.3f} s of 3 "
          f"(validation + chain pattern {t_build:.3f} s, {pat.src.size / 1e6:.1f} M stored transitions)",
          flush=True)
    if args.eigs:
        t0 = time.perf_counter()
        e = markov.mfpt_eigs(T, c1, p)
        print(f"MFPT 1/(1-lambda2) (ARPACK): {e.mfpt:.6g} in {time.perf_counter() - t0:.2f} s", flush=True)
    if not args.quick:
        # all 65 means of one policy: the previous mean-by-mean iteration (warm starts) against
        # the block iteration (one pass over the pattern per sweep for every mean), same run
        t0 = time.perf_counter()
        prev = markov.mfpt_over_means(T, c1, terrain.MEANS_DEG, block=False)
        dt_prev = time.perf_counter() - t0
        t0, cpu0 = time.perf_counter(), time.process_time()
        curve = markov.mfpt_over_means(T, c1, terrain.MEANS_DEG)
        dt, cpu = time.perf_counter() - t0, time.process_time() - cpu0
        rel = np.max(np.abs(curve.mfpt - prev.mfpt) / prev.mfpt)
        print(f"MFPT over 65 means (zeta_1): block iteration {dt:.2f} s ({curve.sweeps.max()} sweeps at most), "
              f"previous mean-by-mean {dt_prev:.2f} s ({prev.sweeps.mean():.0f} sweeps on average): "
              f"{dt_prev / dt:.1f}x faster; largest relative MFPT difference {rel:.1e}", flush=True)
        print(f"target: MFPT of one policy for all 65 means on N = {n} <= 10 s: {dt:.2f} s "
              f"[{'met' if dt <= 10 else 'NOT met'}] (same-run baseline, mean by mean: {dt_prev:.2f} s, "
              f"ratio {dt_prev / dt:.1f}x; load average {os.getloadavg()[0]:.2f}); CPU time {cpu:.2f} s on "
              f"{numba.config.NUMBA_NUM_THREADS} threads, i.e. ~{cpu / numba.config.NUMBA_NUM_THREADS:.1f} s "
              f"on cores of its own", flush=True)

    # value iteration. Baseline: value iteration proper (solver="sweeps", 16 slots per pass over the
    # compacted T_d), whose 65 means x 1000 sweeps would take ~20 minutes here: its per-sweep cost
    # is the difference of runs of 10 and 10 + k sweeps (value_tol = 0 does exactly that many),
    # extrapolated to 1000 sweeps; with --vi-oracle also the previous implementation (8 means per
    # pass over the full T_d, the test oracle), timed alternately with it. New: policy iteration
    # (the default solver), a real run of all 65 means. Its policies are checked against value
    # iteration's default stopping rule on every --vi-check-every-th mean (a real run).
    if args.no_vi:
        print(f"load average at the end {os.getloadavg()[0]:.2f}")
        return 0
    k = args.vi_sweeps
    means8 = terrain.MEANS_DEG[:8]
    means = terrain.MEANS_DEG

    def timed(fn, *a, **kw):
        t0 = time.perf_counter()
        r = fn(*a, **kw)
        return time.perf_counter() - t0, r

    policies.value_iteration(small, means_deg=[0.0, 1.0])            # compile the policy-iteration kernels
    old_runs, base_runs = [], []
    for _ in range(args.repeats):
        if args.vi_oracle:
            old_runs.append((timed(policies._value_iteration_slots, T, means_deg=means8, max_sweeps=10,
                                   value_tol=0.0)[0],
                             timed(policies._value_iteration_slots, T, means_deg=means8, max_sweeps=10 + k,
                                   value_tol=0.0)[0]))
        base_runs.append((timed(policies.value_iteration, T, means_deg=means, max_sweeps=10, value_tol=0.0,
                                solver="sweeps")[0],
                          timed(policies.value_iteration, T, means_deg=means, max_sweeps=10 + k, value_tol=0.0,
                                solver="sweeps")[0]))
    blocks = -(-65 // 8)

    def per_sweep(runs):
        best = min(runs, key=lambda r: r[1] - r[0])
        return (best[1] - best[0]) / k, best[0] - 10 * (best[1] - best[0]) / k

    base_sweep, base_setup = per_sweep(base_runs)
    base_total = 1000 * base_sweep + base_setup
    print(f"value iteration, 65 means on N = {n} (load average {os.getloadavg()[0]:.2f}):", flush=True)
    if args.vi_oracle:
        old_sweep, old_setup = per_sweep(old_runs)
        old_total = blocks * 1000 * old_sweep + old_setup
        print(f"  test oracle (8 means per pass over T_d): {old_sweep * 1e3:7.1f} ms per sweep of 8 means "
              f"-> {blocks} x 1000 sweeps = {old_total:6.0f} s (extrapolated)", flush=True)
    print(f"  baseline, value iteration proper (solver='sweeps'): {base_sweep * 1e3:7.1f} ms per sweep of 65 means "
          f"-> 65 x 1000 sweeps = {base_total:6.0f} s (extrapolated from {k} sweeps, best of {args.repeats})",
          flush=True)
    cpu0 = time.process_time()
    dt_pi, pi = timed(policies.value_iteration, T, means_deg=means)
    cpu_pi = time.process_time() - cpu0
    print(f"  new, policy iteration (solver='policy', the default), real run: {dt_pi:6.1f} s "
          f"({pi.sweeps.mean():.0f} passes over T_d per mean, {pi.sweeps.min()}-{pi.sweeps.max()}; "
          f"bound <= {pi.value_bound.max():.1e} steps for all: {bool(pi.stopped_early.all())}): "
          f"{base_total / dt_pi:.1f}x faster than 65 x 1000 sweeps", flush=True)
    check = means[::args.vi_check_every]
    if check.size:
        dt_vi, vi = timed(policies.value_iteration, T, means_deg=check, solver="sweeps")
        est = dt_vi * means.size / check.size
        idx = [int(np.flatnonzero(means == m)[0]) for m in check]
        ndiff, gap = 0, 0.0
        for j, kk in enumerate(idx):
            d = vi.choice(j) != pi.choice(kk)
            if d.any():
                v = np.append(vi.values[j], 0.0)
                ii, jj = np.nonzero(d)
                gap = max(gap, float(np.abs(v[T[ii, jj, 1]] - v[T[ii, jj, 0]]).max()))
                ndiff += int(d.sum())
        dv = float(np.abs(vi.values - pi.values[idx]).max())
        print(f"  check against value iteration's default stopping rule on {check.size} means ({vi.sweeps.mean():.0f} "
              f"sweeps per mean, {dt_vi:.1f} s, i.e. ~{est:.0f} s for 65 means: {est / dt_pi:.1f}x slower than policy "
              f"iteration): {ndiff} of {check.size * n * 81} choices differ"
              + (f", all where the controllers' values differ by <= {gap:.1e} steps" if ndiff else "")
              + f"; values differ by <= {dv:.1e} steps", flush=True)
        same = ndiff == 0 or (gap <= 1e-9 and dv <= 1e-9)
        print(f"  check: policy iteration's policies the same as value iteration's, or equal in value to 1e-9 "
              f"where ties differ: [{'met' if same else 'NOT met'}] ({ndiff} differing choices, tie gap "
              f"{gap:.1e}, values {dv:.1e})", flush=True)
    print(f"target: value iteration of 65 means (the work of 65 x 1000 sweeps) on N = {n} <= 300 s: policy "
          f"iteration {dt_pi:.1f} s [{'met' if dt_pi <= 300 else 'NOT met'}] (same-run baseline, 65 x 1000 sweeps "
          f"of solver='sweeps' extrapolated: {base_total:.0f} s, ratio {base_total / dt_pi:.1f}x); policy iteration's "
          f"CPU time {cpu_pi:.1f} s on {numba.config.NUMBA_NUM_THREADS} threads", flush=True)
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
