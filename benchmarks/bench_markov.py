"""Benchmark of metastable.markov and metastable.policies on a synthetic paper-sized chain.

The transition map is random but structured like a real mesh: states sit on a 373 x 373 grid of
a 2-D "gait manifold"; a step contracts the state towards a point set by the slope and the
controller (factor 0.6 plus a little noise), so the chain mixes in tens of steps as the real mesh
does (SPEC.md section 10: 34 power-iteration sweeps); each controller fails with a probability
that grows with the distance of the slope from its comfortable range.

Prints (no assertions):
* exact MFPT of one policy (zeta_1 at mean 0): pattern build, power-iteration sweeps, total;
* MFPT over all 65 means for one policy (pattern reused, warm starts), unless --quick;
* value iteration: the time of one sweep of a block of 8 means (measured over --vi-sweeps
  sweeps), its extrapolation to 65 means x 1000 sweeps, and optionally (--vi-full) a real
  early-stopped run of --vi-means means.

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
    ap.add_argument("--vi-sweeps", type=int, default=60, help="sweeps timed for the extrapolation")
    ap.add_argument("--vi-full", action="store_true", help="also run an early-stopped value iteration")
    ap.add_argument("--vi-means", type=int, default=8, help="means of the --vi-full run")
    ap.add_argument("--eigs", action="store_true", help="also time the paper's 1/(1-lambda2) (ARPACK)")
    args = ap.parse_args(argv)
    if args.threads:
        os.environ["NUMBA_NUM_THREADS"] = str(args.threads)

    import numba
    import numpy as np

    from metastable import markov, policies, terrain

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
    policies.value_iteration(small, means_deg=[0.0], max_sweeps=10)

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
        t0 = time.perf_counter()
        curve = markov.mfpt_over_means(T, c1, terrain.MEANS_DEG)
        dt = time.perf_counter() - t0
        print(f"MFPT over 65 means (zeta_1, warm starts): {dt:.2f} s, {dt / 65:.3f} s per mean, "
              f"{curve.sweeps.mean():.0f} sweeps on average", flush=True)

    # value iteration: time per block sweep (8 means side by side), extrapolated
    k = args.vi_sweeps
    means8 = terrain.MEANS_DEG[:8]
    t0 = time.perf_counter()
    policies.value_iteration(T, means_deg=means8, max_sweeps=10, value_tol=0.0)
    t_short = time.perf_counter() - t0
    t0 = time.perf_counter()
    policies.value_iteration(T, means_deg=means8, max_sweeps=10 + k, value_tol=0.0)
    t_long = time.perf_counter() - t0
    per_block_sweep = (t_long - t_short) / k
    setup = t_short - 10 * per_block_sweep
    blocks = -(-65 // 8)
    print(f"value iteration: {per_block_sweep * 1e3:.1f} ms per sweep of 8 means "
          f"({per_block_sweep / 8 * 1e3:.2f} ms per mean-sweep; difference of runs of 10 and {10 + k} "
          f"sweeps; setup incl. locality reordering {setup:.1f} s)", flush=True)
    print(f"  extrapolated: 65 means x 1000 sweeps = {blocks} slot generations x 1000 sweeps "
          f"= {blocks * 1000 * per_block_sweep + setup:.0f} s", flush=True)
    if args.vi_full:
        m = args.vi_means
        t0 = time.perf_counter()
        vi = policies.value_iteration(T, means_deg=terrain.MEANS_DEG[32 - m // 2:32 - m // 2 + m])
        dt = time.perf_counter() - t0
        print(f"  early-stopped run of {m} means: {dt:.1f} s, sweeps {vi.sweeps.tolist()}, "
              f"extrapolated to 65 means: {dt * 65 / m:.0f} s", flush=True)
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
