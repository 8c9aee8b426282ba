# Copyright 2026 metastable developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""The MCAP recorder: schemas, wire bytes, readers (rosbags, mcap_ros2), crash safety."""

from __future__ import annotations

import math
import signal
import time

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from std_msgs.msg import Header

from metastable.io import recording
from metastable_launch import msgdefs
from metastable_launch import topics as T


def test_schemas_parse_and_match_the_type_hashes():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    for _, msgtype, _ in T.LOOP_TOPICS:
        text = msgdefs.msgdef(msgtype)
        ts = get_typestore(Stores.EMPTY)
        ts.register(get_types_from_msg(text, msgtype))
        assert ts.hash_rihs01(msgtype) == msgdefs.rihs01(msgtype), msgtype
        sections = text.split("\n" + "=" * 80 + "\n")
        assert all(s.startswith("MSG: ") for s in sections[1:])


def _publishers(g):
    from metastable_msgs.msg import StepSlope, StepState

    qos = T.qos_profile('step')
    return (
        g.node.create_publisher(StepState, T.STATE_TOPIC, qos),
        g.node.create_publisher(StepSlope, '/terrain/slope', qos),
    )


def _publish_steps(pubs, start, n):
    from metastable_msgs.msg import StepSlope, StepState

    ps, pl = pubs
    for gi in range(start, start + n):
        h = Header(stamp=Time(sec=gi, nanosec=123), frame_id='base_link')
        m = StepState(header=h, global_step=gi, walk=0, walk_step=gi,
                      position=[0.1 * gi] * 5, velocity=[-0.01 * gi] * 5)
        ps.publish(m)
        slope = math.radians(0.25 * (gi % 9))
        pl.publish(StepSlope(header=h, global_step=gi, slope=slope, lookahead=slope))


def _wait_matched(g, pubs):
    g.spin_until(
        lambda: all(p.get_subscription_count() >= 1 for p in pubs), 30, "the recorder to subscribe"
    )


@pytest.mark.ros
def test_step_coverage_counts_the_leading_steps_of_spans_in_any_order():
    from metastable_launch.recorder import StepCoverage

    c = StepCoverage()
    c.add(0, 0)
    assert c.covered == 0
    c.add(10, 5)  # beyond: held until the gap is filled
    c.add(20, 5)
    assert c.covered == 0
    c.add(0, 10)
    assert c.covered == 15
    c.add(5, 3)  # inside: nothing changes
    c.add(12, 10)  # overlaps the held [20, 25) and joins it
    assert c.covered == 25
    c.add(24, 1)
    c.add(25, 0)
    assert c.covered == 25
    c.add(30, 2)
    c.add(25, 5)
    assert c.covered == 32


def test_recorder_writes_a_bag_rosbags_and_mcap_ros2_read(ros_graph, tmp_path):
    g = ros_graph
    bag = tmp_path / "bag"
    pubs = _publishers(g)
    rec = g.start_module(
        "metastable_launch.recorder", str(bag), "--custom", "run=test", name="rec"
    )
    _wait_matched(g, pubs)
    _publish_steps(pubs, 0, 300)
    g.spin_for(0.5)
    assert (bag / "metadata.yaml").is_file()  # written early
    assert g.stop(rec, signal.SIGINT) == 0

    # rosbags (checks every schema against its RIHS01 hash)
    raw = recording.read_recording(bag)
    assert raw.complete and raw.count(T.STATE_TOPIC) == 300 and raw.count("/terrain/slope") == 300
    assert raw.custom_data.get("run") == "test"
    tab = recording.step_table(raw)
    assert tab.step.tolist() == list(range(300))
    assert tab.state[7].tolist() == [0.1 * 7] * 5 + [-0.01 * 7] * 5  # bit for bit
    assert tab.slope_rad[8] == math.radians(2.0)

    # the bag as rosbag2 describes it
    from rosbags.rosbag2 import Reader

    with Reader(bag) as r:
        assert r.message_count == 600
        conns = {c.topic: c for c in r.connections}
        assert conns[T.STATE_TOPIC].ext.offered_qos_profiles[0].depth == T.STEP_QOS_DEPTH

    # mcap_ros2 decodes the same messages; chunks are zstd, profile ros2
    from mcap.reader import make_reader
    from mcap_ros2.reader import read_ros2_messages

    f = next(bag.glob("*.mcap"))
    states = [m.ros_msg for m in read_ros2_messages(f, topics=[T.STATE_TOPIC])]
    assert len(states) == 300 and list(states[5].position) == [0.1 * 5] * 5
    with open(f, "rb") as fh:
        rd = make_reader(fh)
        assert rd.get_header().profile == "ros2"
        summ = rd.get_summary()
        assert {c.compression for c in summ.chunk_indexes} == {"zstd"}
        assert {s.encoding for s in summ.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summ.channels.values()} == {"cdr"}


@pytest.mark.ros
def test_killed_recorder_leaves_every_step_before_the_kill(ros_graph, tmp_path):
    g = ros_graph
    bag = tmp_path / "bag"
    pubs = _publishers(g)
    rec = g.start_module("metastable_launch.recorder", str(bag), name="rec")
    _wait_matched(g, pubs)
    _publish_steps(pubs, 0, 200)
    g.spin_for(1.0)  # > flush period: everything so far is on disk
    rec.send_signal(signal.SIGKILL)
    rec.wait(10)
    raw = recording.read_recording(bag)
    assert not raw.complete
    assert raw.count(T.STATE_TOPIC) == 200 and raw.count("/terrain/slope") == 200
    fixed = recording.recover_recording(bag, tmp_path / "fixed")
    raw2 = recording.read_recording(fixed)
    assert raw2.complete and raw2.count(T.STATE_TOPIC) == 200
    tab = recording.step_table(raw2)
    assert tab.step.tolist() == list(range(200)) and not np.isnan(tab.slope_rad).any()


@pytest.mark.ros
def test_recorder_stopped_by_sigterm_closes_the_bag(ros_graph, tmp_path):
    g = ros_graph
    bag = tmp_path / "bag"
    pubs = _publishers(g)
    rec = g.start_module("metastable_launch.recorder", str(bag), name="rec")
    _wait_matched(g, pubs)
    _publish_steps(pubs, 0, 50)
    _publish_steps(pubs, 50, 50)
    t0 = time.monotonic()
    assert g.stop(rec, signal.SIGTERM) == 0  # drains what is queued, then closes
    assert time.monotonic() - t0 < 10
    raw = recording.read_recording(bag)
    assert raw.complete and raw.count(T.STATE_TOPIC) == 100


@pytest.mark.ros
def test_a_malformed_motion_is_kept_as_recorded_and_counted(ros_graph, tmp_path):
    """A StepMotion whose arrays do not fit: recorded, not turned into viewer topics, counted."""
    import array

    from metastable_msgs.msg import StepMotion
    from std_msgs.msg import String

    from metastable.viewer import robot

    g = ros_graph
    bag = tmp_path / "bag"
    desc = g.node.create_publisher(String, "/robot_description", T.qos_profile("latched"))
    motion = g.node.create_publisher(StepMotion, "/biped/motion", T.qos_profile("step"))
    rec = g.start_module("metastable_launch.recorder", str(bag), name="rec")
    g.spin_until(lambda: motion.get_subscription_count() >= 1 and desc.get_subscription_count()
                 >= 1, 30, "the recorder to subscribe")
    desc.publish(String(data=robot.urdf_xml()))
    k = 5
    for i in range(3):
        m = StepMotion()
        m.header.stamp.sec = 10 + i
        m.header.frame_id = "odom"
        m.global_step = m.walk_step = i
        m.stance_leg = robot.stance_leg(i)
        m.controller = 1
        m.joint_names = list(robot.JOINTS)
        m.sample_offset_ns = array.array("q", [10_000_000 * j for j in range(k)])
        for field, cols in (("position", 4), ("velocity", 4), ("effort", 4), ("base_pose", 3),
                            ("base_rate", 3)):
            n = k * cols - (1 if (i == 1 and field == "effort") else 0)  # step 1: one short
            setattr(m, field, array.array("d", [0.01 * j for j in range(n)]))
        motion.publish(m)
    g.spin_for(1.0)
    assert g.stop(rec, signal.SIGINT) == 0, g.output(rec)
    raw = recording.read_recording(bag)
    assert raw.complete and raw.count("/biped/motion") == 3
    assert raw.count("/joint_states") == raw.count("/tf") == 2 * k  # steps 0 and 2
    assert raw.count("/terrain/markers") == 2
    assert raw.custom_data.get("viewer_skipped_motions") == "1"
    assert "effort has 19 values, expected 20 (5 samples x 4)" in g.output(rec)
