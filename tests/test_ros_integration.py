"""The three real nodes in closed loop (separate processes, real step map, real policy table).

- the ROS loop gives exactly the per-step states, slopes and choices of the in-process
  ``metastable.online.closed_loop_walk`` with the same seeds (no drift, no reordering);
- the recording, read back with rosbags, holds every step;
- SIGINT to the runner stops every node with exit code 0; a dying node stops the rest; a
  SIGKILLed runner leaves no process behind;
- a missing policy table is a clear error.
Each run uses its own ROS_DOMAIN_ID, host-only DDS, and its /dev/shm leftovers are removed.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from metastable import online
from metastable.io import recording
from metastable_launch import dds
from metastable_launch.testing import _session_shm_janitor, ros_graph, graph_domain_id  # noqa: F401 (fixtures)

pytestmark = pytest.mark.ros

WALK = dict(mean_deg=-1.5, sigma_deg=1.0, seed=5, gait_controller=1, gait_slope_deg=-2.0)


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    pytest.importorskip("metastable.policy_table")
    from metastable_launch.tables import make_threshold_table
    return make_threshold_table(tmp_path_factory.mktemp("tables") / "tiny.npz", n_states=40,
                                mean_deg=WALK["mean_deg"], sigma_deg=WALK["sigma_deg"])


_domains = iter(range(1000))


def _cmd(table, out, steps, falls, *extra, noise=0.0, walk=WALK):
    return [sys.executable, "-m", "metastable_launch.runner", "--policy", str(table), "--out", str(out),
            "--steps", str(steps), "--max-falls", str(falls), "--mean-deg", str(walk["mean_deg"]),
            "--sigma-deg", str(walk["sigma_deg"]), "--seed", str(walk["seed"]),
            "--gait-controller", str(walk["gait_controller"]), "--gait-slope-deg", str(walk["gait_slope_deg"]),
            "--lookahead-noise-deg", str(noise),
            "--domain-id", str(graph_domain_id(50 + next(_domains))), *extra]


def _env(tmp_path):
    return dds.dds_env(None, tmp_path / "roslog")


TWO_STEP_TABLE = Path(__file__).resolve().parents[1] / "policies" / "two_step.npz"
# rougher than WALK, where the two-step table (made for N(0, 1)) walks on zeta_1 alone: here it
# uses both controllers, falls once, and the next slope changes some choices
WALK2 = dict(mean_deg=1.0, sigma_deg=2.0, seed=5, gait_controller=1, gait_slope_deg=0.0)


def _reference(table, steps, falls, noise=0.0, walk=WALK) -> online.WalkLog:
    from metastable.config import ModelConfig
    agent = online.PolicyAgent.from_file(table)
    config = ModelConfig.from_dict(agent.metadata["model_config"])  # what the runner gives the simulator
    terrain = online.TerrainStream(walk["mean_deg"], walk["sigma_deg"], walk["seed"], lookahead_noise_deg=noise)
    sess = online.SimulatorSession.from_gait(walk["gait_controller"], walk["gait_slope_deg"], config,
                                             max_steps=steps, max_falls=falls)
    return online.closed_loop_walk(agent, terrain, sess)


def _assert_same_walk(tab: recording.StepTable, ref: online.WalkLog):
    assert len(tab) == len(ref), (len(tab), len(ref))
    assert np.array_equal(tab.step, ref.global_step)
    assert np.array_equal(tab.walk, ref.walk) and np.array_equal(tab.walk_step, ref.walk_step)
    assert np.array_equal(tab.sim_time_ns, ref.sim_time_ns)
    assert np.array_equal(tab.state, ref.state), "pre-impact states differ"
    assert np.array_equal(tab.slope_rad, ref.slope_rad), "true slopes differ"
    assert np.array_equal(tab.lookahead_rad, ref.lookahead_rad), "lookaheads differ"
    assert np.array_equal(tab.controller, ref.controller), "choices differ"
    assert np.array_equal(tab.mesh_index, ref.mesh_index)
    assert np.array_equal(tab.distance, ref.distance)
    assert np.array_equal(tab.fell, ref.failed)
    assert [r or "" for r in ref.reason] == tab.reason


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _wait_gone(pids, timeout=20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and any(_alive(p) for p in pids):
        time.sleep(0.1)
    return [p for p in pids if _alive(p)]


def _start_runner(cmd, env, log):
    fh = open(log, "wb")
    p = subprocess.Popen(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    fh.close()
    return p


def _wait_walking(out: Path, proc, timeout=120.0):
    """Until the recorder has a few steps (its early metadata.yaml is rewritten every second)."""
    import yaml
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, "runner exited early"
        meta = out / "bag" / "metadata.yaml"
        if (out / "pids.json").is_file() and meta.is_file():
            try:
                info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
                if info["message_count"] > 50:
                    return json.loads((out / "pids.json").read_text())
            except (TypeError, KeyError, yaml.YAMLError):
                pass
        time.sleep(0.2)
    raise AssertionError("the walk did not start")


def test_three_processes_match_the_in_process_loop(table, tmp_path, _session_shm_janitor):
    out = tmp_path / "run"
    res = subprocess.run(_cmd(table, out, 220, 40, noise=0.3), env=_env(tmp_path), capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["node_exit_codes"] == {"biped_sim_node": 0, "terrain_node": 0,
                                          "switching_policy_node": 0, "recorder": 0}
    # the recorder's receive time of the first state, from the runner's start
    assert 0 < summary["first_state_after_s"] < summary["run_wall_time_s"] + 10
    pids = json.loads((out / "pids.json").read_text())
    assert _wait_gone([v for k, v in pids.items() if k not in ("runner", "domain_id")], 5) == []

    raw = recording.read_recording(out / "bag")  # rosbags (schemas checked against RIHS01)
    assert raw.complete
    tab = recording.step_table(raw)
    assert tab.steps >= 200
    assert tab.missing() == {"slope": 0, "lookahead": 0, "choice": 0, "mesh_distance": 0}
    ref = _reference(table, 220, 40, noise=0.3)
    _assert_same_walk(tab, ref)
    assert set(ref.controller.tolist()) == {1, 2}, "the test walk should use both controllers"
    assert not np.array_equal(tab.lookahead_rad, tab.slope_rad)
    # every topic of the loop holds one message per step; the terrain sends none per step (its
    # slopes ahead cover every step, topped up from the simulator's progress every 64 states)
    for topic in (recording.STATE_TOPIC, recording.CHOICE_TOPIC, recording.CLOCK_TOPIC):
        assert raw.count(topic) == len(ref), topic
    assert raw.count(recording.SLOPE_TOPIC) == 0
    ahead = {}
    for _, m in raw.get(recording.SLOPES_AHEAD_TOPIC):
        ahead.update({int(m.first_step) + i: v for i, v in enumerate(m.slope)})
    assert [ahead[int(g)] for g in ref.global_step] == ref.slope_rad.tolist()
    progress, due = [], 0
    for g in tab.step.tolist():  # the first state, then the first at or beyond every 64 more
        if g >= due:
            progress, due = progress + [g], g + 64
    assert [int(m.global_step) for _, m in raw.get("/biped/progress")] == progress
    assert raw.msgtypes[raw.topic(recording.CHOICE_TOPIC)] == "metastable_msgs/msg/PolicyChoice"
    assert raw.count(recording.FALL_TOPIC) == ref.falls
    assert raw.count(recording.STATS_TOPIC) == len(ref.walks)
    # the printed summary
    assert f"steps {tab.steps}" in res.stdout and "decision latency" in res.stdout
    assert summary["controller_usage"] == {"1": int(np.sum(ref.controller == 1)), "2": int(np.sum(ref.controller == 2))}


def _assert_told_the_next_slope(raw: recording.RawRecording, ref: online.WalkLog):
    """gamma[n+1] was told as the reference's, step by step: on terrain/slope (next_lookahead) in
    the round trip, else as the lookahead of step g + 1 on terrain/slopes_ahead."""
    told = {int(m.global_step): list(m.next_lookahead) for _, m in raw.get(recording.SLOPE_TOPIC)}
    if not told:
        for _, m in raw.get(recording.SLOPES_AHEAD_TOPIC):
            told.update({int(m.first_step) + i - 1: [v] for i, v in enumerate(m.lookahead)})
    else:
        assert len(told) == len(ref)
    assert [told[int(g)] for g in ref.global_step] == [[v] for v in ref.next_lookahead_rad.tolist()]
    assert np.array_equal(recording.step_table(raw).next_lookahead_rad, ref.next_lookahead_rad)
    from metastable import terrain
    used = {int(m.global_step): int(m.next_slope_index) for _, m in raw.get(recording.CHOICE_TOPIC)}
    assert [used[int(g)] for g in ref.global_step] == \
        terrain.slope_index(np.degrees(ref.next_lookahead_rad)).tolist()


def test_two_step_table_three_processes_match_the_in_process_loop(tmp_path, _session_shm_janitor):
    """Issue G part 2: ``--policy`` of a version-2 table runs the loop with two slopes told per
    state (terrain lookahead_steps 2 by itself); the recorded walk is the in-process
    ``closed_loop_walk`` with the same seeds bit for bit, with lookahead noise on both slopes."""
    out = tmp_path / "run"
    res = subprocess.run(_cmd(TWO_STEP_TABLE, out, 220, 40, noise=0.3, walk=WALK2), env=_env(tmp_path),
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    raw = recording.read_recording(out / "bag")
    assert raw.complete
    assert json.loads(raw.custom_data["params"])["terrain_node"]["lookahead_steps"] == 2
    tab = recording.step_table(raw)
    assert tab.missing() == {"slope": 0, "lookahead": 0, "choice": 0, "mesh_distance": 0}
    ref = _reference(TWO_STEP_TABLE, 220, 40, noise=0.3, walk=WALK2)
    assert ref.next_lookahead_rad is not None
    _assert_same_walk(tab, ref)
    _assert_told_the_next_slope(raw, ref)
    assert set(ref.controller.tolist()) == {1, 2}, "the test walk should use both controllers"
    assert ref.falls >= 1 and len(set(tab.walk.tolist())) >= 2  # a fall and a new walk on the way
    # the second slope mattered: a one-step reading of the same table (next = this slope) differs
    from metastable.io.policy_table import load_policy_table
    t2 = load_policy_table(TWO_STEP_TABLE)
    deg = np.degrees
    alt = [t2.choose(x, deg(a), deg(a))[0] for x, a in zip(ref.state, ref.lookahead_rad)]
    assert alt != ref.controller.tolist()
    for ahead in (m for _, m in raw.get("/terrain/slopes_ahead")):
        assert ahead.lookahead_steps == 2


def test_two_step_table_on_the_terrain_round_trip_in_one_process(tmp_path, _session_shm_janitor):
    """The same with ``--no-slopes-ahead`` (the policy reads next_lookahead of terrain/slope)."""
    out = tmp_path / "run"
    res = subprocess.run(_cmd(TWO_STEP_TABLE, out, 120, 20, "--single-process", "--no-slopes-ahead",
                              noise=0.3, walk=WALK2), env=_env(tmp_path), capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    raw = recording.read_recording(out / "bag")
    ref = _reference(TWO_STEP_TABLE, 120, 20, noise=0.3, walk=WALK2)
    _assert_same_walk(recording.step_table(raw), ref)
    _assert_told_the_next_slope(raw, ref)


def test_a_two_step_table_told_one_slope_is_refused_before_any_process(tmp_path):
    res = subprocess.run([sys.executable, "-m", "metastable_launch.runner", "--policy", str(TWO_STEP_TABLE),
                          "--lookahead-steps", "1", "--out", str(tmp_path / "run")], env=_env(tmp_path),
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert "two-step table" in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert not (tmp_path / "run").exists()


def test_single_process_matches_too(table, tmp_path, _session_shm_janitor):
    out = tmp_path / "run"
    res = subprocess.run(_cmd(table, out, 120, 20, "--single-process"), env=_env(tmp_path),
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    tab = recording.load_step_table(out / "bag")
    _assert_same_walk(tab, _reference(table, 120, 20))


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_pinned_cpus_hold_for_every_thread_and_the_walk_is_the_same(table, tmp_path, _session_shm_janitor):
    from metastable_launch.procs import cpu_plan

    sim_cpus, other_cpus = cpu_plan()
    out = tmp_path / "run"
    proc = _start_runner(_cmd(table, out, 10**6, 10**6, "--pin-cpus"), _env(tmp_path),
                         tmp_path / "runner.log")
    pids = _wait_walking(out, proc)
    for key, want in (("biped_sim_node", sim_cpus), ("switching_policy_node", other_cpus),
                      ("terrain_node", other_cpus), ("recorder", other_cpus), ("runner", other_cpus)):
        threads = os.listdir(f"/proc/{pids[key]}/task")
        assert len(threads) > 1  # DDS threads, started after the pinning
        assert {frozenset(os.sched_getaffinity(int(t))) for t in threads} == {want}, key
    time.sleep(1.0)  # a few hundred steps
    proc.send_signal(signal.SIGINT)
    assert proc.wait(60) == 0, (tmp_path / "runner.log").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cpu_pinning"] == {"biped_sim_node": sorted(sim_cpus), "others": sorted(other_cpus)}
    tab = recording.load_step_table(out / "bag")
    n = len(tab) - 1  # the step in flight may lack its choice
    assert n > 50
    ref = _reference(table, n, 10**6)
    assert np.array_equal(tab.controller[:n], ref.controller[:n])
    assert np.array_equal(tab.state[:n], ref.state[:n])


def test_sigint_stops_every_node_with_exit_code_0(table, tmp_path, _session_shm_janitor):
    out = tmp_path / "run"
    proc = _start_runner(_cmd(table, out, 10**6, 10**6), _env(tmp_path), tmp_path / "runner.log")
    pids = _wait_walking(out, proc)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(60) == 0, (tmp_path / "runner.log").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stopped_by_signal"] == "SIGINT"
    assert summary["node_exit_codes"] == {"biped_sim_node": 0, "terrain_node": 0,
                                          "switching_policy_node": 0, "recorder": 0}
    assert _wait_gone([pids[k] for k in ("biped_sim_node", "terrain_node", "switching_policy_node",
                                         "recorder")], 5) == []
    for log in sorted((out / "logs").glob("*.log")):  # a clean shutdown: nothing published late
        text = log.read_text(errors="replace")
        assert "FATAL" not in text and "Traceback" not in text and "context is invalid" not in text, \
            f"{log.name}:\n{text[-2000:]}"
    raw = recording.read_recording(out / "bag")
    assert raw.complete
    tab = recording.step_table(raw)
    assert len(tab) > 50
    miss = tab.missing()
    assert all(v <= 1 for v in miss.values()), miss  # at most the step in flight lacks an input
    n = len(tab) - 1
    agent = online.PolicyAgent.from_file(table)
    for i in range(0, n, max(1, n // 25)):  # spot-check decisions against the agent
        d = agent.decide(tab.state[i], tab.lookahead_rad[i])
        assert d.controller == tab.controller[i]


def test_sigterm_to_the_runner_is_a_clean_stop(table, tmp_path, _session_shm_janitor):
    out = tmp_path / "run"
    proc = _start_runner(_cmd(table, out, 10**6, 10**6), _env(tmp_path), tmp_path / "runner.log")
    _wait_walking(out, proc)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60) == 0
    assert json.loads((out / "summary.json").read_text())["stopped_by_signal"] == "SIGTERM"


def test_sigkilled_runner_leaves_no_orphans_and_a_closed_recording(table, tmp_path, _session_shm_janitor):
    out = tmp_path / "run"
    proc = _start_runner(_cmd(table, out, 10**6, 10**6), _env(tmp_path), tmp_path / "runner.log")
    pids = _wait_walking(out, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    children = [pids[k] for k in ("biped_sim_node", "terrain_node", "switching_policy_node", "recorder")]
    assert _wait_gone(children, 30) == [], "children survived their runner"
    raw = recording.read_recording(out / "bag")
    assert raw.complete, "the recorder should have closed the bag on PR_SET_PDEATHSIG's SIGTERM"
    assert len(recording.step_table(raw)) > 50


def test_a_dying_node_stops_the_rest(table, tmp_path, _session_shm_janitor):
    out = tmp_path / "run"
    proc = _start_runner(_cmd(table, out, 10**6, 10**6), _env(tmp_path), tmp_path / "runner.log")
    pids = _wait_walking(out, proc)
    os.kill(pids["switching_policy_node"], signal.SIGKILL)
    rc = proc.wait(60)
    log = (tmp_path / "runner.log").read_text()
    assert rc == 1, log
    assert "switching_policy_node exited" in log
    assert _wait_gone([pids[k] for k in ("biped_sim_node", "terrain_node", "recorder")], 10) == []
    assert len(recording.load_step_table(out / "bag")) > 50


def test_missing_policy_table_is_a_clear_error(tmp_path):
    missing = tmp_path / "nope.npz"
    res = subprocess.run([sys.executable, "-m", "metastable_launch.runner", "--policy", str(missing),
                          "--out", str(tmp_path / "run")], env=_env(tmp_path), capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2
    assert f"policy table {missing} does not exist" in res.stderr
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"not a table")
    res = subprocess.run([sys.executable, "-m", "metastable_launch.runner", "--policy", str(corrupt),
                          "--out", str(tmp_path / "run2")], env=_env(tmp_path), capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2 and str(corrupt) in res.stderr


def test_injected_messages_are_counted_apart_and_change_nothing(table, tmp_path, ros_graph):
    """Issue 12, defect 2: a stranger on the run's domain and namespace publishes garbage and
    forged plausible messages (states, slopes, choices, a fall for a real step, a walk_stats
    "done") into a running walk. The walk, its step table, its summary and ``inspect`` equal the
    clean run's (the in-process loop with the same seeds); every foreign message is recorded apart
    and counted as foreign."""
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from metastable_msgs.msg import PolicyChoice, SlopesAhead, StepSlope, StepState
    from std_msgs.msg import Header
    from metastable_launch import topics as T

    g = ros_graph
    out = tmp_path / "run"
    cmd = _cmd(table, out, 1500, 100)
    cmd[cmd.index("--domain-id") + 1] = str(g.domain_id)
    proc = _start_runner(cmd, g.env, tmp_path / "runner.log")
    ns = _wait_walking(out, proc)["namespace"]  # the run's own namespace
    qos = T.qos_profile("step")
    pubs = {t: g.node.create_publisher(ty, ns + t, qos) for t, ty in (
        ("/biped/pre_impact_state", StepState), ("/terrain/slope", StepSlope),
        ("/policy/choice", PolicyChoice), ("/biped/fall", DiagnosticArray),
        ("/biped/walk_stats", DiagnosticArray), ("/terrain/slopes_ahead", SlopesAhead))}
    real = []
    g.node.create_subscription(StepState, ns + "/biped/pre_impact_state", real.append, qos)
    # subscribers: the recorder everywhere, besides it terrain + policy (state), the simulator
    # (choice), the runner (walk_stats), simulator + policy (slopes ahead)
    need = {"/biped/pre_impact_state": 3, "/policy/choice": 2, "/biped/walk_stats": 2,
            "/terrain/slopes_ahead": 3}
    g.spin_until(lambda: all(p.get_subscription_count() >= need.get(t, 1) for t, p in pubs.items())
                 and len(real) > 20, 30, "the loop's nodes and some real states")
    BOGUS = 1_999_999_999  # the sim time the forged states claim (s)

    def header(i):
        return Header(stamp=Time(sec=BOGUS - i, nanosec=0), frame_id="base_link")

    sent = {}

    def send(topic, m):
        pubs[topic].publish(m)
        sent[topic] = sent.get(topic, 0) + 1

    # garbage
    send("/biped/pre_impact_state", StepState(header=header(0), global_step=10**7,
                                              position=[float("nan")] * 5, velocity=[0.0] * 5))
    send("/biped/pre_impact_state", StepState(header=header(1), global_step=10**7 + 1,
                                              position=[0.1] * 5, velocity=[float("inf")] * 5))
    send("/terrain/slope", StepSlope(header=header(2), global_step=10**7 + 2,
                                     slope=float("nan"), lookahead=math.radians(15.0)))
    for i, c in enumerate((3, 0)):
        send("/policy/choice", PolicyChoice(header=header(3 + i), global_step=10**7 + 3 + i,
                                            controller=c, mesh_distance=float("nan")))
    ahead = SlopesAhead(first_step=10**7)  # a slope ahead that is not finite, for a far step
    ahead.slope = [float("nan")]
    ahead.lookahead = [math.radians(15.0)]
    send("/terrain/slopes_ahead", ahead)
    # forged plausible messages: 32 states copied from the real walk under far-away stamps and
    # step indices the walk has still to take (they must not take the real steps' lookaheads),
    # and decisions for them ("far from the mesh")
    src = real[10]
    for i in range(32):
        h = header(10 + i)
        send("/biped/pre_impact_state", StepState(header=h, global_step=900 + i, walk=0,
                                                  walk_step=0, position=src.position,
                                                  velocity=src.velocity))
        send("/policy/choice", PolicyChoice(header=h, global_step=900 + i, controller=2,
                                            mesh_distance=1e-3, far=True, decision_latency=1e-4))
    # a fall and a wrong choice for a step the walk really took, and a walk_stats saying "done"
    old = real[5].header
    send("/biped/fall", DiagnosticArray(header=old, status=[DiagnosticStatus(level=2, name="biped_sim_node: fall",
                                                                             message="stance_slip")]))
    send("/policy/choice", PolicyChoice(header=old, global_step=real[5].global_step, controller=2))
    done = {"walk": "0", "steps": "5", "fell": "false", "total_steps": "5", "total_falls": "0", "walks": "1",
            "done": "true"}
    send("/biped/walk_stats", DiagnosticArray(header=old, status=[DiagnosticStatus(
        level=0, name="biped_sim_node: walk", message="walk 0 ended",
        values=[KeyValue(key=k, value=v) for k, v in done.items()])]))
    g.spin_for(0.5)
    assert proc.wait(300) == 0, (tmp_path / "runner.log").read_text()
    assert "rejected slope ahead for step 10000000" in (out / "logs" / "biped_sim_node.log").read_text()

    ref = _reference(table, 1500, 100)
    raw = recording.read_recording(out / "bag")
    assert raw.complete and raw.provenance == "publisher GIDs checked"
    tab = recording.step_table(raw)
    _assert_same_walk(tab, ref)  # the walk and its table are the clean run's
    summary = json.loads((out / "summary.json").read_text())
    clean = {"decisions": len(ref), "steps": ref.steps, "falls": ref.falls, "walks": len(ref.walks),
             "sim_time_s": float(ref.sim_time_ns.max() * 1e-9),
             "controller_usage": {"1": int(np.sum(ref.controller == 1)), "2": int(np.sum(ref.controller == 2))},
             "far_from_mesh": int(np.count_nonzero(ref.far)),
             "fall_reasons": {r: ref.reason.count(r) for r in sorted({x for x in ref.reason if x})},
             "missing": {"slope": 0, "lookahead": 0, "choice": 0, "mesh_distance": 0}, "invalid_values": {}}
    assert {k: summary[k] for k in clean} == clean
    foreign = dict(sent)  # recorded under the stable (root-namespace) names, like the run's own
    assert summary["foreign_messages"] == foreign
    assert summary["foreign_status_messages"] == 1  # the forged "done" did not end the run
    # inspect reads the same from the bag
    res = subprocess.run([sys.executable, "-m", "metastable.cli", "inspect", str(out), "--json"],
                         capture_output=True, text=True, timeout=120, env=g.env)
    assert res.returncode == 0, res.stderr
    ins = json.loads(res.stdout)
    assert {k: ins[k] for k in clean} == clean and ins["foreign_messages"] == foreign
    # the foreign messages are kept as evidence, apart
    assert len(raw.messages[recording.FOREIGN_PREFIX + "/biped/pre_impact_state"]) == 34
    assert all(m.header.stamp.sec < 10**6 for _, m in raw.get(recording.STATE_TOPIC))
    # sim-time log times: the forged stamps the terrain and the policy echoed do not stretch the
    # bag's time line (the last step's motion may outlast the last state by a step's duration)
    last = max(t for v in raw.messages.values() for t, _ in v)
    assert last < int(ref.sim_time_ns.max()) + 10 * 10**9, last


def test_a_sigkilled_runners_shared_memory_is_cleaned_by_the_next_run(table, tmp_path, _session_shm_janitor):
    """Issue 12, defect 9: a SIGKILLed runner left its Fast DDS files in /dev/shm (28 files,
    2.2 MB); the next run's start-up removes what dead runs left, and nothing a live process holds."""
    before = set(os.listdir("/dev/shm"))
    out = tmp_path / "run"
    proc = _start_runner(_cmd(table, out, 10**6, 10**6), _env(tmp_path), tmp_path / "runner.log")
    pids = _wait_walking(out, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    assert _wait_gone([pids[k] for k in ("biped_sim_node", "terrain_node", "switching_policy_node",
                                         "recorder")], 30) == []
    time.sleep(2.5)  # clean_dead_shm leaves files younger than 2 s alone
    held_groups = {dds._shm_group(n) for n in dds._open_shm_files()}  # a port's semaphore goes with its port
    left = {n for n in set(os.listdir("/dev/shm")) - before if dds._shm_group(n) not in held_groups
            and "fastrtps" in n}
    if not left:  # another session's janitor on this machine may remove unheld new files first
        pytest.skip("the killed runner's files were removed by another process before the next run")
    res = subprocess.run(_cmd(table, tmp_path / "run2", 5, 5), env=_env(tmp_path), capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    # a port number freed by the dead run may have been taken by a live participant since (Fast DDS
    # reclaims a port whose owner is dead): such a file is alive again, not left over
    held_now = {dds._shm_group(n) for n in dds._open_shm_files()}
    still = {n for n in left & set(os.listdir("/dev/shm")) if dds._shm_group(n) not in held_now}
    assert not still, sorted(still)


def test_clean_dead_shm_removes_only_dead_old_unheld_segments(tmp_path):
    import fcntl

    d = tmp_path / "shm"
    d.mkdir()
    for base in ("fastrtps_dead", "fastrtps_live", "fastrtps_port7777", "fastrtps_young"):
        (d / base).write_bytes(b"x" * 64)
        (d / f"{base}_el").write_bytes(b"")
    (d / "sem.fastrtps_port7777_mutex").write_bytes(b"s")
    (d / "someone_elses_file").write_bytes(b"keep")
    old = time.time() - 60
    for f in d.iterdir():
        if "young" not in f.name:
            os.utime(f, (old, old))
    lock = os.open(d / "fastrtps_live_el", os.O_RDONLY)  # a live owner holds its lock (and the file)
    fcntl.flock(lock, fcntl.LOCK_EX)
    try:
        removed = dds.clean_dead_shm(d)
    finally:
        os.close(lock)
    assert sorted(removed) == ["fastrtps_dead", "fastrtps_dead_el", "fastrtps_port7777", "fastrtps_port7777_el",
                               "sem.fastrtps_port7777_mutex"]
    assert sorted(p.name for p in d.iterdir()) == ["fastrtps_live", "fastrtps_live_el", "fastrtps_young",
                                                   "fastrtps_young_el", "someone_elses_file"]
