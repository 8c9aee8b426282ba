"""The recorder's cost per step for the viewer topics: batched writes against rosbags' own writer.

For each step of a walk the recorder turns one StepMotion (56 samples at 100 Hz of a 0.56 s step)
into /joint_states, /tf and /terrain/markers and closes the chunk (crash safety). This times that
work per step in one process, with the same synthetic steps, two ways in alternation:

- baseline (``BagWriter(batched=False)``): ``ViewerEncoder.motion`` and one rosbags
  ``Writer.write`` per message, rosbags' ``close_chunk`` (how the recorder wrote before
  2026-12-20; the encoder is today's in both, so the ratio is that of the writes alone);
- batched (``BagWriter.write_motion``): ``ViewerEncoder.motion_samples`` and ``write_samples``
  (records built as one array, the message index from arrays, a reused zstd context), as the
  recorder runs now.

It checks that both wrote the same bytes and prints microseconds per step, best of the repeats,
and their ratio. No assertions on time: this machine is shared.
Usage: .venv/bin/python benchmarks/bench_recorder.py [--steps 2000] [--samples 56] [--repeats 3]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np


def steps(n: int, k: int, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    out, t = [], 0
    for i in range(n):
        out.append(SimpleNamespace(
            header=SimpleNamespace(stamp=SimpleNamespace(sec=t // 10**9, nanosec=t % 10**9)),
            sample_offset_ns=np.arange(k, dtype=np.int64) * 10_000_000,
            position=rng.normal(size=4 * k), velocity=rng.normal(size=4 * k),
            effort=rng.normal(size=4 * k), base_pose=rng.normal(size=3 * k),
            stance_foot=SimpleNamespace(x=0.4 * i, z=float(rng.normal(scale=0.01))),
            slope=float(rng.normal(scale=0.02))))
        t += k * 10_000_000
    return out


def run(motions, batched: bool, out: Path) -> tuple[float, str]:
    from metastable.online import names
    from metastable.viewer import robot
    from metastable_launch import recorder, viewer

    topics = [(t.recorded, t.msgtype, t.qos) for t in names.VIEWER_TOPICS]
    bag = recorder.BagWriter(out, topics, batched=batched)
    enc = viewer.ViewerEncoder(robot.urdf_xml())
    t0 = time.perf_counter()
    for m in motions:
        bag.write_motion(enc, m)
        bag.flush()
    dt = time.perf_counter() - t0
    bag.close()
    return dt, hashlib.sha256(next(out.glob("*.mcap")).read_bytes()).hexdigest()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--samples", type=int, default=56, help="samples per step (100 Hz of 0.56 s)")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args(argv)
    motions = steps(a.steps, a.samples)
    best = {False: float("inf"), True: float("inf")}
    digests = set()
    with tempfile.TemporaryDirectory() as d:
        for r in range(a.repeats):
            for batched in (False, True):
                dt, h = run(motions, batched, Path(d) / f"{r}-{int(batched)}" / "bag")
                best[batched] = min(best[batched], dt)
                digests.add(h)
    per = {b: best[b] / a.steps * 1e6 for b in best}
    print(f"{a.steps} steps of {a.samples} samples, best of {a.repeats}, load {os.getloadavg()[0]:.2f}")
    print(f"baseline (rosbags Writer.write per message): {per[False]:8.1f} us/step")
    print(f"batched (BagWriter.write_motion)           : {per[True]:8.1f} us/step")
    print(f"ratio                                      : {per[False] / per[True]:8.2f}x")
    print(f"same bytes                                 : {'yes' if len(digests) == 1 else 'NO'}")
    return 0 if len(digests) == 1 else 1


if __name__ == "__main__":
    sys.exit(main())
