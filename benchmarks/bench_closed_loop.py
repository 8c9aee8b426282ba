"""Closed-loop rate through three ROS 2 processes vs the same walk in process; decision latency.

Runs the walk once with ``metastable.online.closed_loop_walk`` (terrain -> policy -> step map in one
process) and once through ``metastable-walk`` (terrain, policy and simulator nodes as separate
processes plus the recorder), with the same seeds and limits, and prints

- decisions per second of each (the ROS rate from the recorder's receive times of the first and
  last pre-impact state, so start-up and discovery are excluded; the in-process rate from the
  loop's wall time), and their ratio. The in-process walk runs before and after the ROS walk and
  the ratio is taken to their mean, so that a change of the machine's load during the run (2
  cores shared with other jobs here) shows as the spread of the two baselines. With
  ``--repeat N`` it runs N ROS walks, each between two in-process walks, and prints the median
  ratio and its range, over all walks and over each group of walks by the host's phase (quiet:
  fewer than ``--quiet-steal`` CPUs taken by the hypervisor in the walk and both its baselines);
- the policy decision latency p50/p99 (state and lookahead received -> choice ready to publish,
  measured inside the policy node and recorded per step in PolicyChoice.decision_latency);
- the CPU time each process of the ROS walk used (from /proc/<pid>/stat, sampled every 0.1 s
  until the process exits, so the last < 0.1 s of a shutdown may be missing), in total and per
  step: on 2 shared cores the loop is bound by the sum, and CPU time is far less noisy than the
  rates when other jobs share the machine;
- the machine's CPU time during each walk, from /proc/stat, in CPUs: busy (user, system,
  interrupts), stolen by the hypervisor and idle. On a virtual machine whose host is contended the
  steal grows with the CPUs a workload asks for: a walk over two busy cores can lose far more of
  them than the one-core in-process walk, and then its ratio says more about the host than
  about the loop;
- optionally (``--single-process``) the rate with all nodes in one process.

No assertions: numbers depend on the machine and its load (2 shared cores here).
Usage: .venv/bin/python benchmarks/bench_closed_loop.py [--steps 2000] [--policy PATH] ...
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def _cpu_ticks() -> tuple[float, list[int]]:
    """(monotonic time [s], the aggregate 'cpu' line of /proc/stat [ticks]); ticks [] off Linux."""
    try:
        with open("/proc/stat") as fh:
            ticks = [int(v) for v in fh.readline().split()[1:]]
    except OSError:
        ticks = []
    return time.monotonic(), ticks


def _cpu_split(before, after) -> dict | None:
    """Busy, stolen and idle CPUs [CPU-seconds per second] between two :func:`_cpu_ticks` readings."""
    (t0, a), (t1, b) = before, after
    if len(a) < 8 or len(b) < 8 or t1 <= t0:
        return None
    d = [y - x for x, y in zip(a, b)]
    hz = os.sysconf("SC_CLK_TCK") * (t1 - t0)
    # user nice system idle iowait irq softirq steal
    return {"busy": (d[0] + d[1] + d[2] + d[5] + d[6]) / hz, "steal": d[7] / hz, "idle": (d[3] + d[4]) / hz}


def _fmt_split(c: dict | None) -> str:
    return "" if c is None else f"; CPUs busy {c['busy']:.2f}, stolen {c['steal']:.2f}, idle {c['idle']:.2f}"


def _spread(values) -> str:
    """'median M (range A-B)' of an array, three decimals."""
    return f"median {np.median(values):.3f} (range {values.min():.3f}-{values.max():.3f})"


def _quiet_rounds(rounds: list, ips: list, max_steal: float):
    """
    Return which ROS walks had a quiet host: < ``max_steal`` CPUs stolen in it and both baselines.

    ``rounds[r]`` is (ratio, ROS walk) and ``ips[r]``, ``ips[r + 1]`` are its baselines. None when
    /proc/stat gave no figures (off Linux). On this virtual machine the hypervisor takes CPUs in
    phases, and a two-core walk loses more of them than the one-core baseline, so a walk in such a
    phase measures the host more than the loop; the summary prints each group that has walks
    after the median over all of them.
    """
    steal = []
    for r, (_, ros) in enumerate(rounds):
        m = [x.get("machine") for x in (ros, ips[r], ips[r + 1])]
        if any(v is None for v in m):
            return None
        steal.append(max(v["steal"] for v in m))
    return np.array(steal) < max_steal


def in_process(a, policy: Path) -> dict:
    from metastable import online
    from metastable.config import DEFAULT_CONFIG, ModelConfig

    agent = online.PolicyAgent.from_file(policy)
    meta = agent.metadata
    mean = a.mean_deg if a.mean_deg is not None else float(meta.get("mean_deg", 0.0) or 0.0)
    sigma = a.sigma_deg if a.sigma_deg is not None else float(meta.get("sigma_deg", 1.0) or 1.0)
    mc = meta.get("model_config")
    config = ModelConfig.from_dict(mc) if isinstance(mc, dict) else DEFAULT_CONFIG
    state0 = online.gait_initial_state(a.gait_controller, a.gait_slope_deg, config)  # also compiles numba
    terrain = online.TerrainStream(mean, sigma, a.seed)
    sess = online.SimulatorSession(state0, config, max_steps=a.steps, max_falls=a.max_falls)
    sess.warm_up()  # the step map's kernels loaded before the clock starts (as the node does)
    c0 = time.process_time()
    m0 = _cpu_ticks()
    log = online.closed_loop_walk(agent, terrain, sess)
    machine = _cpu_split(m0, _cpu_ticks())
    cpu_s = time.process_time() - c0
    return {"cpu_s": cpu_s, "machine": machine, "decisions": len(log), "steps": log.steps, "falls": log.falls, "wall_s": log.wall_time_s,
            "rate": len(log) / log.wall_time_s, "decide_us_p50": float(np.median(log.decision_time_s) * 1e6),
            "log": log}


def through_ros(a, policy: Path, single: bool, extra=()) -> dict:
    out = Path(tempfile.mkdtemp(prefix="bench-closed-loop-")) / "run"
    cmd = [sys.executable, "-m", "metastable_launch.runner", "--steps", str(a.steps), "--max-falls",
           str(a.max_falls), "--seed", str(a.seed), "--policy", str(policy), "--gait-controller",
           str(a.gait_controller), "--gait-slope-deg", str(a.gait_slope_deg), "--out", str(out), "--json",
           "--quiet"]
    if a.mean_deg is not None:
        cmd += ["--mean-deg", str(a.mean_deg)]
    if a.sigma_deg is not None:
        cmd += ["--sigma-deg", str(a.sigma_deg)]
    if single:
        cmd.append("--single-process")
    cmd += ["--motion-rate", str(a.motion_rate), *extra]
    if a.pin_cpus:
        cmd.append("--pin-cpus")
    t0 = time.monotonic()
    m0 = _cpu_ticks()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    cpu: dict = {}
    sampler = threading.Thread(target=_sample_cpu, args=(out / "pids.json", proc, cpu), daemon=True)
    sampler.start()
    try:
        stdout, stderr = proc.communicate(timeout=1800)
    except subprocess.TimeoutExpired:
        proc.kill()
        stdout, stderr = proc.communicate()
    sampler.join(5.0)
    machine = _cpu_split(m0, _cpu_ticks())  # the whole run, start-up and shutdown included
    if proc.returncode != 0:
        sys.stderr.write(stdout + stderr)
        raise SystemExit(f"metastable-walk failed with code {proc.returncode}")
    s = json.loads((out / "summary.json").read_text())
    s["total_wall_s"] = time.monotonic() - t0
    s["cpu_s"] = cpu
    s["machine"] = machine
    s["out"] = str(out)
    return s


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU time [s] of a live process from /proc, or None once it is gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            fields = fh.read().rsplit(b")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _sample_cpu(pids_file: Path, runner: subprocess.Popen, cpu: dict, period_s: float = 0.1) -> None:
    """Fill ``cpu`` {process name: CPU s} with the last /proc reading of each of the run's processes."""
    pids = {"runner": runner.pid}
    while runner.poll() is None:
        if len(pids) == 1 and pids_file.is_file():
            try:
                pids.update({k: int(v) for k, v in json.loads(pids_file.read_text()).items()
                             if k not in ("runner", "domain_id", "namespace")})
            except (ValueError, OSError):  # written while read: try again
                pass
        for name, pid in pids.items():
            v = _cpu_seconds(pid)
            if v is not None:
                cpu[name] = v
        time.sleep(period_s)


def _print_cpu(label: str, ros: dict) -> None:
    cpu = ros.get("cpu_s") or {}
    if not cpu:
        return
    n = max(1, ros["decisions"])
    parts = ", ".join(f"{k} {v:.1f}" for k, v in sorted(cpu.items(), key=lambda kv: -kv[1]))
    total = sum(cpu.values())
    print(f"{label}: {total:.1f} s in all = {1e3 * total / n:.2f} ms a decision ({parts} s)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--max-falls", type=int, default=200)
    ap.add_argument("--policy", default=None, help="policy table (default: the default table)")
    ap.add_argument("--mean-deg", type=float, default=None)
    ap.add_argument("--sigma-deg", type=float, default=None)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--gait-controller", type=int, default=1)
    ap.add_argument("--gait-slope-deg", type=float, default=0.0)
    ap.add_argument("--single-process", action="store_true", help="also time the one-process ROS graph")
    ap.add_argument("--motion-rate", type=float, default=100.0,
                    help="metastable-walk --motion-rate (sampled swing phases for /joint_states and /tf; 0 = off)")
    ap.add_argument("--pin-cpus", action="store_true",
                    help="metastable-walk --pin-cpus: the simulator on a CPU of its own, the rest on the others")
    ap.add_argument("--repeat", type=int, default=1,
                    help="ROS walks, each between two in-process walks; prints the median ratio (a noisy "
                         "shared machine: the in-process rate alone moves by 30 %% within a minute here)")
    ap.add_argument("--quiet-steal", type=float, default=0.1,
                    help="with --repeat: the summary also groups the walks by the CPUs the hypervisor took "
                         "(below this in the walk and both baselines = a quiet host) [CPUs]")
    ap.add_argument("--compare-round-trip", action="store_true",
                    help="also time the previous protocol (metastable-walk --no-slopes-ahead)")
    a = ap.parse_args(argv)

    from metastable import online
    policy = Path(a.policy) if a.policy else online.default_policy_path()
    print(f"policy {policy}, {a.steps} steps / {a.max_falls} falls, seed {a.seed}, motion {a.motion_rate:g} Hz, "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    # in-process, ROS, in-process, ROS, ..., in-process: each ROS walk between two baselines
    ips = [in_process(a, policy)]
    rounds = []
    for r in range(a.repeat):
        ros = through_ros(a, policy, single=False)
        ips.append(in_process(a, policy))
        before, after = ips[-2], ips[-1]
        base = 0.5 * (before["rate"] + after["rate"])
        ratio = ros["steps_per_s"] / base
        rounds.append((ratio, ros))
        tag = f" [{r + 1}/{a.repeat}]" if a.repeat > 1 else ""
        print(f"in-process   : {before['decisions']} decisions ({before['steps']} steps, {before['falls']} falls) "
              f"= {before['rate']:.1f} /s before, {after['rate']:.1f} /s after the ROS walk{tag}  (policy lookup "
              f"p50 {before['decide_us_p50']:.0f} us; CPU {1e3 * before['cpu_s'] / before['decisions']:.2f}, "
              f"{1e3 * after['cpu_s'] / after['decisions']:.2f} ms a decision{_fmt_split(before['machine'])})")
        print(f"3 processes  : {ros['decisions']} decisions ({ros['steps']} steps, {ros['falls']} falls) "
              f"in {ros['wall_time_s']:.2f} s = {ros['steps_per_s']:.1f} /s  (whole run incl. start-up "
              f"{ros['total_wall_s']:.1f} s{_fmt_split(ros['machine'])})")
        _print_cpu("CPU, 3 procs ", ros)
        print(f"ratio        : {ratio:.3f} of the in-process rate "
              f"({base:.1f} /s, mean of the two)")
        print(f"decision latency (state received -> choice ready to publish): p50 {ros['decision_latency_p50_ms']:.3f} ms, "
              f"p99 {ros['decision_latency_p99_ms']:.3f} ms, mean {ros['decision_latency_mean_ms']:.3f} ms")
        same = ros["decisions"] == before["decisions"] and ros["falls"] == before["falls"]
        print(f"same walk    : {'yes' if same else 'NO'} (decisions and falls of both runs)")
    ip = dict(ips[0], rate=float(np.mean([x["rate"] for x in ips])))
    if a.repeat > 1:
        ratios = np.array([q for q, _ in rounds])
        p99 = np.array([x["decision_latency_p99_ms"] for _, x in rounds])
        print(f"summary      : ratio {_spread(ratios)} over {a.repeat} ROS walks; p99 latency {_spread(p99)} ms")
        st_ros = [x["machine"]["steal"] for _, x in rounds if x.get("machine")]
        st_ip = [x["machine"]["steal"] for x in ips if x.get("machine")]
        if st_ros and st_ip:
            print(f"steal        : the hypervisor took {np.median(st_ros):.2f} CPUs (median) during the ROS walks, "
                  f"{np.median(st_ip):.2f} during the in-process walks")
        quiet = _quiet_rounds(rounds, ips, a.quiet_steal)
        if quiet is not None:
            q = f"{a.quiet_steal:g}"
            for label, sel, where in (("quiet host", quiet, f"< {q} CPUs in the walk and in both of its baselines"),
                                      ("busy host", ~quiet, f">= {q} CPUs in the walk or in one of its baselines")):
                if sel.any():
                    print(f"{label:13s}: {int(sel.sum())} of {a.repeat} ROS walks (the hypervisor took {where}): "
                          f"ratio {_spread(ratios[sel])}, p99 latency {_spread(p99[sel])} ms")
    if a.compare_round_trip:
        rt = through_ros(a, policy, single=False, extra=("--no-slopes-ahead",))
        _print_cpu("CPU, round trip", rt)
        print(f"round trip   : {rt['steps_per_s']:.1f} /s = {rt['steps_per_s'] / ip['rate']:.3f} of in-process "
              f"(terrain reply awaited every step); latency p50 {rt['decision_latency_p50_ms']:.3f} ms, "
              f"p99 {rt['decision_latency_p99_ms']:.3f} ms")
    if a.single_process:
        sp = through_ros(a, policy, single=True)
        print(f"1 process    : {sp['steps_per_s']:.1f} /s = {sp['steps_per_s'] / ip['rate']:.3f} of in-process; "
              f"latency p50 {sp['decision_latency_p50_ms']:.3f} ms, p99 {sp['decision_latency_p99_ms']:.3f} ms")
    print(f"load after   : {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
