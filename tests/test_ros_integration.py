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

from metastable import online, recording
from metastable_launch import dds
from metastable_launch.testing import _session_shm_janitor, ros_graph  # noqa: F401 (fixtures)

pytestmark = pytest.mark.ros

WALK = dict(mean_deg=-1.5, sigma_deg=1.0, seed=5, gait_controller=1, gait_slope_deg=-2.0)


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    pytest.importorskip("metastable.policy_table")
    from metastable_launch.tables import make_threshold_table
    return make_threshold_table(tmp_path_factory.mktemp("tables") / "tiny.npz", n_states=40,
                                mean_deg=WALK["mean_deg"], sigma_deg=WALK["sigma_deg"])


_domains = iter(range(1000))


def _cmd(table, out, steps, falls, *extra, noise=0.0):
    return [sys.executable, "-m", "metastable_launch.runner", "--policy", str(table), "--out", str(out),
            "--steps", str(steps), "--max-falls", str(falls), "--mean-deg", str(WALK["mean_deg"]),
            "--sigma-deg", str(WALK["sigma_deg"]), "--seed", str(WALK["seed"]),
            "--gait-controller", str(WALK["gait_controller"]), "--gait-slope-deg", str(WALK["gait_slope_deg"]),
            "--lookahead-noise-deg", str(noise),
            "--domain-id", str(dds.domain_id_for(os.getpid(), offset=50 + next(_domains))), *extra]


def _env(tmp_path):
    return dds.dds_env(None, tmp_path / "roslog")


def _reference(table, steps, falls, noise=0.0) -> online.WalkLog:
    from metastable.config import ModelConfig
    agent = online.PolicyAgent.from_file(table)
    config = ModelConfig.from_dict(agent.metadata["model_config"])  # what the runner gives the simulator
    terrain = online.TerrainStream(WALK["mean_deg"], WALK["sigma_deg"], WALK["seed"], lookahead_noise_deg=noise)
    sess = online.SimulatorSession.from_gait(WALK["gait_controller"], WALK["gait_slope_deg"], config,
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
    # every topic of the loop holds one message per step
    for topic in (recording.STATE_TOPIC, recording.SLOPE_TOPIC, recording.LOOKAHEAD_TOPIC,
                  recording.CHOICE_TOPIC, recording.DISTANCE_TOPIC, recording.CLOCK_TOPIC):
        assert raw.count(topic) == len(ref), topic
    assert raw.count(recording.FALL_TOPIC) == ref.falls
    assert raw.count(recording.STATS_TOPIC) == len(ref.walks)
    # the printed summary
    assert f"steps {tab.steps}" in res.stdout and "decision latency" in res.stdout
    assert summary["controller_usage"] == {"1": int(np.sum(ref.controller == 1)), "2": int(np.sum(ref.controller == 2))}


def test_single_process_matches_too(table, tmp_path, _session_shm_janitor):
    out = tmp_path / "run"
    res = subprocess.run(_cmd(table, out, 120, 20, "--single-process"), env=_env(tmp_path),
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    tab = recording.load_step_table(out / "bag")
    _assert_same_walk(tab, _reference(table, 120, 20))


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


def test_bad_input_into_a_running_loop_changes_nothing(table, tmp_path, ros_graph):
    """Garbage published into the loop's topics while it walks: every node logs it, none
    publishes anything for it, and the walk is still exactly the in-process one."""
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Vector3Stamped
    from metastable_msgs.msg import SlopesAhead
    from sensor_msgs.msg import JointState
    from metastable_launch import topics as T

    g = ros_graph
    out = tmp_path / "run"
    cmd = _cmd(table, out, 1500, 100)
    cmd[cmd.index("--domain-id") + 1] = str(g.domain_id)
    proc = _start_runner(cmd, g.env, tmp_path / "runner.log")
    ns = _wait_walking(out, proc)["namespace"]  # the run's own namespace
    qos = T.qos_profile("step")
    pubs = {t: g.node.create_publisher(ty, ns + t, qos) for t, ty in (
        ("/biped/pre_impact_state", JointState), ("/terrain/lookahead", Vector3Stamped),
        ("/terrain/slope", Vector3Stamped), ("/policy/choice", Vector3Stamped),
        ("/terrain/slopes_ahead", SlopesAhead))}
    # subscribers besides the recorder: policy (state), simulator (choice), simulator +
    # policy (slopes ahead); the stamped slope and lookahead are only recorded in this protocol
    need = {"/biped/pre_impact_state": 2, "/terrain/lookahead": 1, "/terrain/slope": 1, "/policy/choice": 2,
            "/terrain/slopes_ahead": 3}
    g.spin_until(lambda: all(p.get_subscription_count() >= need[t] for t, p in pubs.items()), 30,
                 "the loop's nodes")
    BOGUS = 10**6  # stamps far beyond the walk's sim time

    def header(i):
        h = JointState().header
        h.stamp = Time(sec=BOGUS + i, nanosec=0)
        h.frame_id = online.format_step_id(10**7 + i, 0, 0)
        return h

    bad = [("/biped/pre_impact_state", JointState(header=header(0), position=[0.1] * 4, velocity=[0.0] * 4)),
           ("/biped/pre_impact_state", JointState(header=header(1), position=[float("nan")] * 5,
                                                  velocity=[0.0] * 5))]
    for i, (topic, x) in enumerate([("/terrain/lookahead", math.radians(15.0)), ("/terrain/slope", float("nan")),
                                    ("/policy/choice", 3.0)]):
        m = Vector3Stamped(header=header(2 + i))
        m.vector.x = x
        bad.append((topic, m))
    ahead = SlopesAhead(first_step=10**7)
    ahead.slope = [float("nan")]
    ahead.lookahead = [math.radians(15.0)]
    bad.append(("/terrain/slopes_ahead", ahead))
    for topic, m in bad:
        pubs[topic].publish(m)
    assert proc.wait(300) == 0, (tmp_path / "runner.log").read_text()
    logs = {n: (out / "logs" / f"{n}.log").read_text() for n in ("switching_policy_node", "biped_sim_node")}
    assert "5 joint positions" in logs["switching_policy_node"]
    assert "non-finite values" in logs["switching_policy_node"]
    assert "outside the slope set" in logs["switching_policy_node"]
    assert "does not belong to the step" in logs["biped_sim_node"]
    assert "rejected slope ahead for step 10000000" in logs["biped_sim_node"]
    raw = recording.read_recording(out / "bag")
    # nothing was published in reply to the garbage (the one bogus choice is our own injection)
    replies = [m.header.stamp.sec for _, m in raw.get(recording.CHOICE_TOPIC) if m.header.stamp.sec >= BOGUS]
    assert replies == [BOGUS + 4]
    assert all(m.header.stamp.sec < BOGUS for _, m in raw.get(recording.DISTANCE_TOPIC))
    assert [m.header.stamp.sec for _, m in raw.get(recording.STATE_TOPIC) if m.header.stamp.sec >= BOGUS] \
        == [BOGUS, BOGUS + 1]  # only the injected ones; the simulator stepped on none of them
    tab = recording.step_table(raw)
    keep = tab.sim_time_ns < BOGUS * 10**9
    for f in ("step", "walk", "walk_step", "sim_time_ns", "state", "slope_rad", "lookahead_rad", "controller",
              "mesh_index", "distance", "fell"):
        setattr(tab, f, getattr(tab, f)[keep])
    tab.reason = [r for r, k in zip(tab.reason, keep) if k]
    _assert_same_walk(tab, _reference(table, 1500, 100))
