"""The recorder's cost per step for the viewer topics: batched writes against rosbags' own writer.

For each step of a walk the recorder turns one StepMotion (56 samples at 100 Hz of a 0.56 s step)
into /joint_states, /tf and /terrain/markers and closes the chunk (crash safety). This times that
work per step in one process, with the same synthetic steps, two ways in alternation:

- baseline (``BagWriter(batched=False)``): ``ViewerEncoder.motion`` and one rosbags
  ``Writer.write`` per message, rosbags' ``close_chunk`` (how the recorder wrote before
  2026-12-20; the encoder is today's in both, so the ratio is that of the writes alone);
- batched (``BagWriter.write_motions`` of one step): ``ViewerEncoder.motions_samples`` and
  ``write_samples`` (records built as one array, the message index from arrays, a reused zstd
  context), one step and one chunk at a time, as the recorder ran until 2026-12-21;
- per poll (``BagWriter.write_motions`` of ``--per-poll`` steps, then one chunk), as the
  recorder runs now: it takes messages every 20 ms, a few steps during a walk.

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


def run(motions, batched: bool, out: Path, per_poll: int = 1) -> tuple[float, str]:
    from metastable.online import names
    from metastable.viewer import robot
    from metastable_launch import recorder, viewer

    topics = [(t.recorded, t.msgtype, t.qos) for t in names.VIEWER_TOPICS]
    bag = recorder.BagWriter(out, topics, batched=batched)
    enc = viewer.ViewerEncoder(robot.urdf_xml())
    t0 = time.perf_counter()
    for i in range(0, len(motions), per_poll):
        bag.write_motions(enc, motions[i: i + per_poll])
        bag.flush()
    dt = time.perf_counter() - t0
    bag.close()
    return dt, hashlib.sha256(next(out.glob("*.mcap")).read_bytes()).hexdigest()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--samples", type=int, default=56, help="samples per step (100 Hz of 0.56 s)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--per-poll", type=int, default=4,
                    help="steps a poll holds (20 ms polls of a walk at ~200 steps/s)")
    a = ap.parse_args(argv)
    motions = steps(a.steps, a.samples)
    modes = {"baseline": (False, 1), "step": (True, 1), "poll": (True, a.per_poll)}
    best = {m: float("inf") for m in modes}
    digests = {1: set(), a.per_poll: set()}  # the same bytes for the same chunking
    with tempfile.TemporaryDirectory() as d:
        for r in range(a.repeats):
            for name, (batched, per) in modes.items():
                dt, h = run(motions, batched, Path(d) / f"{r}-{name}" / "bag", per)
                best[name] = min(best[name], dt)
                digests[per].add(h)
            if a.per_poll != 1:  # rosbags' writer with a poll's chunks: the reference of "poll"
                _, h = run(motions, False, Path(d) / f"{r}-ref-poll" / "bag", a.per_poll)
                digests[a.per_poll].add(h)
    per = {m: best[m] / a.steps * 1e6 for m in best}
    same = all(len(v) == 1 for v in digests.values())
    print(f"{a.steps} steps of {a.samples} samples, best of {a.repeats}, load {os.getloadavg()[0]:.2f}")
    rows = [
        ("baseline (rosbags Writer.write per message)", per["baseline"], ""),
        ("batched, a chunk a step (write_motions of 1)", per["step"],
         f"  ({per['baseline'] / per['step']:.2f}x)"),
        (f"batched, {a.per_poll} steps a chunk (write_motions)", per["poll"],
         f"  ({per['baseline'] / per['poll']:.2f}x)"),
    ]
    for label, us, ratio in rows:
        print(f"{label:46s}: {us:8.1f} us/step{ratio}")
    print(f"{'same bytes as rosbags' + chr(39) + ' writer':46s}: {'yes' if same else 'NO'}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
