"""Meshing rate: step simulations per second of Algorithm 1, local engine against Ray (real step map).

In one run, from the same gait states and for the same first ``--batches`` batches of a mesh:

* the local engine (numba threads on all cores): whole meshing loop (simulations + KD-tree
  decisions) and the bare step rate, so the decision overhead shows as a ratio;
* the Ray engine on a fresh local instance with 1 and with 2 workers (one CPU each), the same
  loop; every mesh is checked to be bitwise the local one; the three configurations take turns
  (``--rounds``) and the best of each is printed;
* Ray's overhead per batch: a batch of the same size whose steps fail at once (the kernel returns
  in microseconds), so what is timed is chunking, transport and reassembly;
* the extrapolated wall time of one 139,241-state pass (22.6 M simulations) on a 16-core cluster
  from the measured per-worker rates (with 2 workers sharing the machine, and with 1 worker) and
  the driver's decision cost, which is serial.

Usage: ``.venv/bin/python benchmarks/bench_mesh.py [--batches 6] [--batch-states 16]``.
The machine has 2 cores shared with other work: compare the ratios, not the absolute numbers.
"""

import argparse
import math
import os
import time

os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"     # Ray on loopback only (SPEC.md section 10)
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

import numpy as np  # noqa: E402

from metastable.engine import LocalEngine, RayEngine  # noqa: E402
from metastable.dynamics.gait import find_gait  # noqa: E402
from metastable.analysis.mesh import CANDIDATES_PER_STATE, build_mesh  # noqa: E402

PAPER_STATES = 139_241


class Timed:
    """Wraps an engine: counts simulations and the time spent in it."""

    def __init__(self, engine):
        self.engine, self.sims, self.seconds = engine, 0, 0.0
        self.workers = engine.workers

    def __call__(self, X, S, C, cfg):
        t = time.perf_counter()
        out = self.engine(X, S, C, cfg)
        self.seconds += time.perf_counter() - t
        self.sims += len(X)
        return out


def run_mesh(engine, P, R, a):
    """The first a.batches batches of a mesh; returns (builder arrays for comparison, wall, Timed)."""
    import tempfile
    from pathlib import Path

    t = Timed(engine)
    with tempfile.TemporaryDirectory() as d:
        ck = Path(d) / "ck.npz"
        t0 = time.perf_counter()
        build_mesh(P, R, 1.0, progress=False, batch_states=a.batch_states, stop_after_batches=a.batches,
                   step_fn=t, checkpoint=ck, checkpoint_every_s=1e9)
        wall = time.perf_counter() - t0
        with np.load(ck) as z:
            arrays = {k: z[k] for k in ("states", "T", "reasons", "durations")}
    return arrays, wall, t


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", type=int, default=6)
    ap.add_argument("--batch-states", type=int, default=16)
    ap.add_argument("--cluster-cores", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=2, help="turns of every configuration (best is kept)")
    a = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores", flush=True)
    P = np.array([find_gait(1, math.radians(-2), perturbation_trials=0).state,
                  find_gait(2, math.radians(2), perturbation_trials=0).state])
    R = np.array([0.2, 0.19, 0.015, 0.065, 0.135, 0.85, 1.07, 0.16, 1.9, 0.69])
    local = LocalEngine()
    build_mesh(P, R, 1.0, progress=False, batch_states=a.batch_states, stop_after_batches=1)  # warm-up
    import ray

    ray.init(address="local", num_cpus=os.cpu_count(), include_dashboard=False, logging_level="WARNING",
             _node_ip_address="127.0.0.1")
    batch = a.batch_states * CANDIDATES_PER_STATE
    dead = np.zeros((batch, 10))          # fails at the first check: times the engine, not the steps
    dead_S = np.zeros(batch)
    dead_C = np.ones(batch, np.int64)
    names = {0: "local engine", 1: "ray, 1 worker", 2: "ray, 2 workers"}
    best: dict = {}                       # config -> (loop rate, bare rate, decisions s per sim)
    overhead: dict = {}
    ref = None
    # the configurations take turns, --rounds times, so that each sees the same (noisy) load
    for rnd in range(a.rounds):
        for cfg in (0, 1, 2):
            eng = local if cfg == 0 else RayEngine(workers=cfg)
            try:
                arrays, wall, t = run_mesh(eng, P, R, a)
                if ref is None:
                    ref = arrays
                    print(f"{t.sims} step simulations per run ({t.sims // CANDIDATES_PER_STATE} source states, "
                          f"batches of {batch})", flush=True)
                same = all(np.array_equal(arrays[k], ref[k]) for k in ref)
                if not same:
                    raise SystemExit(f"{names[cfg]}: mesh arrays differ from the local engine's")
                res = (t.sims / wall, t.sims / t.seconds, (wall - t.seconds) / t.sims)
                if cfg not in best or res[1] > best[cfg][1]:
                    best[cfg] = res
                if cfg:
                    times = []
                    for _ in range(10):
                        t1 = time.perf_counter()
                        eng(dead, dead_S, dead_C)
                        times.append(time.perf_counter() - t1)
                    t1 = time.perf_counter()
                    local(dead, dead_S, dead_C)
                    overhead[cfg] = min(overhead.get(cfg, (math.inf, 0)), (float(np.median(times)),
                                                                          time.perf_counter() - t1))
                print(f"  round {rnd + 1}, {names[cfg]}: {res[1]:.0f} sims/s bare, {res[0]:.0f} with decisions; "
                      f"arrays bitwise equal to the local engine's", flush=True)
            finally:
                if cfg:
                    eng.close()
    ray.shutdown()
    rows = [(names[c], max(c, 1) if c else local.workers, best[c][0], best[c][1]) for c in (0, 1, 2)]
    decide_s_per_sim = best[0][2]
    print(f"{'engine':34s} {'workers':>7s} {'meshing sims/s':>15s} {'bare sims/s':>12s} {'per worker':>11s}")
    for name, w, loop_rate, bare in rows:
        print(f"{name:34s} {w:7d} {loop_rate:15.0f} {bare:12.0f} {bare / w:11.0f}")
    r_local, r1, r2 = rows[0][3], rows[1][3], rows[2][3]
    print(f"ratios: ray 1 worker / local {r1 / r_local:.2f}, ray 2 workers / local {r2 / r_local:.2f}, "
          f"ray 2 workers / 1 worker {r2 / r1:.2f}")
    for w, (med, loc) in overhead.items():
        print(f"ray overhead per batch of {batch} (steps that fail at once), {w} worker(s): {med * 1e3:.1f} ms "
              f"(local engine: {loc * 1e3:.2f} ms); against the batch's simulations at the measured rate: "
              f"{100 * med / (batch / rows[w][3]):.1f} %")
    print(f"per core: local {r_local / local.workers:.0f} sims/s (numba threads), ray {r1:.0f} (1 worker), "
          f"{r2 / 2:.0f} (2 workers)")
    sims = PAPER_STATES * CANDIDATES_PER_STATE
    cores = a.cluster_cores
    dec_s = sims * decide_s_per_sim
    print(f"extrapolated 139,241-state pass ({sims / 1e6:.1f} M simulations) on {cores} cores, plus "
          f"{dec_s / 60:.1f} min of driver decisions ({decide_s_per_sim * 1e6:.1f} us per simulation, serial):")
    totals = []
    for label, per_core in (("per-worker rate with 2 workers (all cores busy)", r2 / 2),
                            ("rate of 1 worker (a core to itself)", r1)):
        sim_s = sims / (cores * per_core)
        totals.append((sim_s + dec_s) / 60)
        print(f"  at the {label}, {per_core:.0f} sims/s: {sim_s / 60:.1f} + {dec_s / 60:.1f} = "
              f"{(sim_s + dec_s) / 60:.1f} min")
    need = sims / (cores * max(1e-9, 15 * 60 - dec_s))
    print(f"target: 139,241-state pass on {cores} cores <= 15 min: {totals[0]:.1f} min at the contended rate "
          f"[{'met' if totals[0] <= 15 else 'NOT met'}], {totals[1]:.1f} min at the 1-worker rate "
          f"[{'met' if totals[1] <= 15 else 'NOT met'}]; 15 min needs {need:.0f} sims/s per core "
          f"(same-run baseline, the local engine: {r_local / local.workers:.0f} per core)")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
