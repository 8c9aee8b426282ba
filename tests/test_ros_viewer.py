"""What a ROS user sees of a walk (real processes): the recording has /robot_description, /tf,
/tf_static, /joint_states with the URDF's joint names and /terrain/markers under stable names with
sim-time log times; every TF sample agrees with the forward kinematics of the recorded joint
states; the CSV export equals the step table; ``metastable replay`` republishes every message.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from metastable import online
from metastable.cli.recordings import inspect_main
from metastable.io import recording
from metastable.viewer import robot
from metastable.viewer import scene
from metastable.config import ModelConfig
from metastable_launch import dds, msgdefs
from metastable_launch.testing import _session_shm_janitor, ros_graph  # noqa: F401 (fixtures)

pytestmark = pytest.mark.ros

WALK = dict(mean_deg=-1.5, sigma_deg=1.0, seed=3, gait_controller=1, gait_slope_deg=-2.0)
VIEWER = ("/robot_description", "/tf", "/tf_static", "/joint_states", "/terrain/markers")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from metastable_launch.tables import make_threshold_table
    tmp = tmp_path_factory.mktemp("viewer")
    table = make_threshold_table(tmp / "tiny.npz", n_states=40, mean_deg=WALK["mean_deg"],
                                 sigma_deg=WALK["sigma_deg"])
    out = tmp / "run"
    cmd = [sys.executable, "-m", "metastable_launch.runner", "--policy", str(table), "--out", str(out),
           "--steps", "30", "--max-falls", "3", "--mean-deg", str(WALK["mean_deg"]), "--sigma-deg",
           str(WALK["sigma_deg"]), "--seed", str(WALK["seed"]), "--gait-controller", str(WALK["gait_controller"]),
           "--gait-slope-deg", str(WALK["gait_slope_deg"]), "--quiet",
           "--domain-id", str(dds.domain_id_for(os.getpid(), offset=77))]  # default namespace /walk_<pid>
    res = subprocess.run(cmd, env=dds.dds_env(None, tmp / "roslog"), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    return out / "bag"


def _raw(bag):
    from rosbags.highlevel import AnyReader
    with AnyReader([bag]) as r:
        conns = {c.topic: c for c in r.connections}
        msgs = {}
        for c, t, raw in r.messages():
            msgs.setdefault(c.topic, []).append((t, r.deserialize(raw, c.msgtype)))
    return conns, msgs


def _ns(h):
    return online.join_ns(h.stamp.sec, h.stamp.nanosec)


def test_recording_has_the_viewer_topics_under_stable_names(run, _session_shm_janitor):
    import yaml
    conns, msgs = _raw(run)
    assert all(not t.startswith("/walk_") for t in conns), sorted(conns)
    for t in VIEWER + ("/biped/pre_impact_state", "/biped/motion", "/clock", "/policy/choice", "/terrain/slopes_ahead"):
        assert t in conns and msgs.get(t), t
    assert conns["/tf"].msgtype == "tf2_msgs/msg/TFMessage"
    assert conns["/terrain/markers"].msgtype == "visualization_msgs/msg/MarkerArray"
    # the URDF and its joints
    urdf = msgs["/robot_description"][0][1].data
    meta = yaml.safe_load((run / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    config = ModelConfig.from_dict(json.loads(meta["custom_data"]["model_config"]))  # re-simulable
    assert urdf == robot.urdf_xml(config)
    assert meta["ros_distro"] == "jazzy"
    assert json.loads(meta["custom_data"]["params"])["biped_sim_node"]["motion_rate_hz"] == 100.0
    js = msgs["/joint_states"]
    assert {tuple(m.name) for _, m in js} == {robot.JOINTS}
    assert all(len(m.effort) == 4 and len(m.velocity) == 4 for _, m in js)
    assert any(np.abs(m.effort).max() > 1.0 for _, m in js)  # the applied torques
    # 100 Hz of sim time: every step's samples ~10 ms apart, all of them on /joint_states
    states = msgs["/biped/pre_impact_state"]
    span = (_ns(states[-1][1].header) - _ns(states[0][1].header)) * 1e-9
    motions = [m for _, m in msgs["/biped/motion"]]
    assert len(js) == sum(len(m.sample_offset_ns) for m in motions) > 0.9 * 100 * span
    for m in motions:  # (a step failing at its impact has no swing phase, hence no samples)
        d = np.diff(np.asarray(m.sample_offset_ns)) * 1e-9
        assert len(m.sample_offset_ns) == 0 or m.sample_offset_ns[0] == 0
        assert np.all((d > 0.005) & (d < 0.015))
    # markers in frame world: the ground walked and the ground of the step being taken
    mk = msgs["/terrain/markers"][-1][1].markers
    assert {m.ns for m in mk} == {"ground_walked", "ground_ahead"} and all(m.header.frame_id == "world" for m in mk)
    # sim-time log times (as rosbag2 under use_sim_time): a state is logged at its stamp
    assert all(t == _ns(m.header) for t, m in states)
    assert all(t == _ns(m.header) for t, m in js)
    assert meta["duration"]["nanoseconds"] >= span * 1e9 - 1
    # channels as rosbag2 writes them: QoS profiles and the type hash
    from mcap.reader import make_reader
    with open(next(run.glob("*.mcap")), "rb") as fh:
        chans = make_reader(fh).get_summary().channels.values()
    for ch in chans:
        assert ch.metadata["topic_type_hash"] == msgdefs.rihs01(conns[ch.topic].msgtype), ch.topic
        assert "offered_qos_profiles" in ch.metadata


def test_every_tf_sample_is_the_forward_kinematics_of_the_joint_states(run, _session_shm_janitor):
    conns, msgs = _raw(run)
    sc = scene.Scene(msgs["/robot_description"][0][1].data, msgs)
    lengths = robot.lengths_from_urdf(sc.urdf)
    joints = sc.joint_states()
    static = sc.static()
    assert set(static) == {"odom", "left_sole", "right_sole"}
    steps = sorted((_ns(m.header), m) for _, m in msgs["/biped/motion"])
    starts = np.array([s for s, _ in steps])
    samples = sc.tf_samples()
    assert len(samples) == len(joints)
    for stamp, edges in samples:
        names, pos, _, _ = joints[stamp]
        assert names == list(robot.JOINTS)
        assert edges["left_shin"][0] == "left_thigh" and edges["base_link"][0] == "odom"
        for i, leg in enumerate(robot.LEGS):
            assert np.abs(edges[f"{leg}_thigh"][2] - robot.quaternion_about_minus_y(pos[i])).max() < 1e-12
            assert np.abs(edges[f"{leg}_shin"][2] - robot.quaternion_about_minus_y(pos[2 + i])).max() < 1e-12
            assert np.abs(edges[f"{leg}_shin"][1] - [0, 0, -lengths["L_femur"]]).max() < 1e-12
        # composed through the tree, the stance sole is on its foothold for the whole step
        m = steps[int(np.searchsorted(starts, stamp, side="right")) - 1][1]
        poses = scene.compose({**static, **edges}, "odom")
        sole = poses[f"{m.stance_leg}_sole"][1]
        assert np.abs(sole - [m.stance_foot.x, 0.0, m.stance_foot.z]).max() < 1e-9, stamp
    # legs by step parity, stance leg for even walk steps = left
    assert all(m.stance_leg == robot.stance_leg(m.walk_step) for _, m in steps)


def test_csv_rows_equal_the_step_table(run, tmp_path, _session_shm_janitor):
    import csv
    f = tmp_path / "steps.csv"
    assert inspect_main([str(run), "--csv", str(f), "--json"]) == 0
    tab = recording.load_step_table(run)
    with open(f, newline="") as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == recording.CSV_COLUMNS
    want = recording.csv_rows(tab)
    assert len(rows) - 1 == len(tab) == len(want) > 10
    for got, exp in zip(rows[1:], want):
        for g, e in zip(got, exp):
            if isinstance(e, float):
                assert (math.isnan(e) and g == "nan") or float(g) == e
            else:
                assert g == str(e)
    i = 3
    assert float(rows[1 + i][recording.CSV_COLUMNS.index("q2")]) == tab.state[i, 1]
    assert int(rows[1 + i][recording.CSV_COLUMNS.index("controller")]) == tab.controller[i]


def test_replay_republishes_every_message(run, ros_graph):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from metastable_launch import topics as T
    g = ros_graph
    conns, msgs = _raw(run)
    got = {t: 0 for t in conns}
    keep_all = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
                          history=HistoryPolicy.KEEP_ALL, depth=1)
    subs = []
    for topic, c in conns.items():
        qos = T.qos_profile("latched") if topic in ("/robot_description", "/tf_static") else keep_all

        def cb(data, topic=topic):
            got[topic] += 1
        subs.append(g.node.create_subscription(T.message_class(c.msgtype), f"/replayed{topic}", cb, qos, raw=True))
    p = g.start_module("metastable_launch.replay", str(run), "--rate", "50", "--namespace", "/replayed",
                       "--wait-subscribers", "1", name="replay")
    g.spin_until(lambda: p.poll() is not None, 300, "the replay to finish")
    g.spin_for(0.5)
    assert p.returncode == 0, g.output(p)
    want = {t: len(v) for t, v in msgs.items()}
    clock = got.pop("/clock")
    assert clock >= want.pop("/clock") + 100  # the recorded ones + ticks at 100 Hz of sim time
    assert {t: n for t, n in got.items() if t in want} == want


def test_live_viewer_paced_walk_publishes_joint_states_and_tf_at_sim_time(tmp_path, ros_graph):
    """--live-viewer --real-time-factor 3 (60 steps, ~12 s, so that discovery of this probe -- up to
    ~2.5 s here, more under load; the walk itself starts without waiting for it -- leaves most of
    the walk to see): the simulator itself publishes joint_states and /tf at
    the samples' sim times (3x real time), /tf_static once, and the walk is still recorded. (The
    live topics are volatile, like robot_state_publisher's: what was published before this probe
    was matched is not delivered.)"""
    import time
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from tf2_msgs.msg import TFMessage

    from metastable_launch import topics as T
    from metastable_launch.tables import make_threshold_table
    g = ros_graph
    table = make_threshold_table(tmp_path / "tiny.npz", n_states=40, mean_deg=WALK["mean_deg"],
                                 sigma_deg=WALK["sigma_deg"])
    got = {"js": [], "tf": [], "static": [], "clock": []}
    q = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
                   history=HistoryPolicy.KEEP_ALL, depth=1)
    g.node.create_subscription(JointState, "/lv/joint_states", lambda m: got["js"].append((time.monotonic(), m)), q)
    g.node.create_subscription(TFMessage, "/lv/tf", got["tf"].append, q)
    g.node.create_subscription(TFMessage, "/lv/tf_static", got["static"].append, T.qos_profile("latched"))
    g.node.create_subscription(Clock, "/lv/clock", got["clock"].append, T.qos_profile("step"))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "metastable_launch.runner", "--policy", str(table), "--out", str(out),
           "--steps", "60", "--max-falls", "2", "--mean-deg", str(WALK["mean_deg"]), "--sigma-deg",
           str(WALK["sigma_deg"]), "--seed", str(WALK["seed"]), "--gait-controller", str(WALK["gait_controller"]),
           "--gait-slope-deg", str(WALK["gait_slope_deg"]), "--quiet", "--namespace", "/lv",
           "--live-viewer", "--real-time-factor", "3", "--domain-id", str(g.domain_id)]
    p = g.start(cmd, name="runner")
    g.spin_until(lambda: p.poll() is not None, 300, "the paced walk")
    g.spin_for(0.5)
    assert p.returncode == 0, g.output(p)
    conns, msgs = _raw(out / "bag")
    recorded = [_ns(m.header) for _, m in msgs["/joint_states"]]
    live = [_ns(m.header) for _, m in got["js"]]
    assert len(live) > 0.5 * len(recorded) and len(recorded) > 200
    assert live == recorded[recorded.index(live[0]):]  # every sample from the match on, in order
    # /tf the same samples once both topics are matched (each is discovered on its own)
    tf_stamps = [_ns(m.transforms[0].header) for m in got["tf"]]
    both = max(live[0], tf_stamps[0])
    assert [s for s in tf_stamps if s >= both] == [s for s in live if s >= both]
    assert len(tf_stamps) > 0.9 * len(live) and all(len(m.transforms) == 5 for m in got["tf"])
    assert all(list(m.name) == list(robot.JOINTS) for _, m in got["js"])
    assert {t.child_frame_id for t in got["static"][0].transforms} == {"odom", "left_sole", "right_sole"}
    # paced: wall time between samples follows sim time / 5
    sim = np.array([_ns(m.header) for _, m in got["js"]]) * 1e-9
    wall = np.array([t for t, _ in got["js"]])
    assert abs((wall[-1] - wall[0]) - (sim[-1] - sim[0]) / 3) < 0.25 * (sim[-1] - sim[0]) / 3 + 0.3
    clock = [online.join_ns(c.clock.sec, c.clock.nanosec) for c in got["clock"]]
    assert clock == sorted(clock) and len(clock) > len(live)  # the samples' ticks and the states'
