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

"""The recorder's batched MCAP writes and the viewer encoder's templates, without a ROS graph."""

from __future__ import annotations

import struct
from types import SimpleNamespace

import numpy as np
import pytest

from metastable.online import names
from metastable.viewer import robot
from metastable_launch import recorder, viewer

TOPICS = [(t.recorded, t.msgtype, t.qos) for t in names.VIEWER_TOPICS]


def _motion(rng, t0_ns: int, k: int, slope: float):
    """Return a StepMotion-like message of k samples."""
    n = len(robot.JOINTS)
    return SimpleNamespace(
        header=SimpleNamespace(
            stamp=SimpleNamespace(sec=t0_ns // 1_000_000_000, nanosec=t0_ns % 1_000_000_000)
        ),
        sample_offset_ns=np.arange(k, dtype=np.int64) * 10_000_000,
        position=rng.normal(size=k * n),
        velocity=rng.normal(size=k * n),
        effort=rng.normal(size=k * n),
        base_pose=rng.normal(size=k * 3),
        stance_foot=SimpleNamespace(x=float(rng.normal()), z=float(rng.normal())),
        slope=slope,
    )


def _write_steps(bag, steps, per_write=1):
    encoder = viewer.ViewerEncoder(robot.urdf_xml())
    for i in range(0, len(steps), per_write):  # as the recorder does: a poll's steps at once
        bag.write_motions(encoder, steps[i: i + per_write])
        bag.flush()
    bag.close()


def _mcap_bytes(path):
    return next(path.glob('*.mcap')).read_bytes()


@pytest.mark.parametrize('big, per_write', [(False, 1), (True, 1), (False, 5), (True, 5)])
def test_batched_writes_give_rosbags_bytes(tmp_path, big, per_write):
    """Batched records and fast chunk closing write the file rosbags' own writer writes."""
    rng = np.random.default_rng(3)
    # big: 1,500 samples a step (1.3 MB), so the 1 MiB chunk limit is crossed inside a step
    k = 1500 if big else 56
    t = 0
    steps = []
    for i in range(12):
        steps.append(_motion(rng, t, 0 if i == 4 else k, 0.01 * i))  # one step without samples
        t += 600_000_000
    # rosbags' Writer.write and close_chunk, message by message
    ref = recorder.BagWriter(tmp_path / 'a' / 'bag', TOPICS, batched=False)
    assert not ref._fast and ref._zstd is None
    _write_steps(ref, steps, per_write)
    fast = recorder.BagWriter(tmp_path / 'b' / 'bag', TOPICS)
    assert fast._fast and fast._zstd is not None
    rng = np.random.default_rng(3)
    steps = []
    t = 0
    for i in range(12):
        steps.append(_motion(rng, t, 0 if i == 4 else k, 0.01 * i))
        t += 600_000_000
    _write_steps(fast, steps, per_write)
    a, b = _mcap_bytes(tmp_path / 'a' / 'bag'), _mcap_bytes(tmp_path / 'b' / 'bag')
    assert a == b
    assert (tmp_path / 'a' / 'bag' / 'metadata.yaml').read_text() == (
        tmp_path / 'b' / 'bag' / 'metadata.yaml'
    ).read_text()
    assert fast.counts == ref.counts
    assert fast.counts[viewer.JOINT_STATES_TOPIC] == 11 * k
    _assert_chunks_at_zstd_level(a, recorder.ZSTD_LEVEL)


def _assert_chunks_at_zstd_level(mcap: bytes, level: int) -> None:
    """Every chunk of an MCAP file is the zstd frame of its records at ``level``."""
    import struct

    from rosbags.rosbag2.storage_mcap import zstd  # the module rosbags compresses with

    from metastable.io.recording import _records  # the reader's record walker

    chunks = 0
    for op, rec, _ in _records(mcap, 8, len(mcap) - 8):  # between the two magics
        if op == 0x06:
            size = struct.unpack_from('<Q', rec, 16)[0]
            clen = struct.unpack_from('<I', rec, 28)[0]
            assert rec[32:32 + clen] == b'zstd'
            data = rec[40 + clen:40 + clen + struct.unpack_from('<Q', rec, 32 + clen)[0]]
            body = zstd.decompress(data)
            assert len(body) == size and zstd.compress(body, level=level) == data
            chunks += 1
    assert chunks > 0


def test_early_metadata_describes_the_bag_written_so_far(tmp_path):
    import yaml

    bag = recorder.BagWriter(tmp_path / 'bag', TOPICS)
    rng = np.random.default_rng(0)
    encoder = viewer.ViewerEncoder(robot.urdf_xml())
    stamps, blocks, (marker,) = encoder.motions_samples([_motion(rng, 5_000_000_000, 7, 0.02)])
    bag.write_samples(stamps, blocks)
    bag.write(*marker)
    bag.flush()
    bag.write_metadata()
    info = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())
    info = info['rosbag2_bagfile_information']
    assert info['message_count'] == 15
    assert info['ros_distro'] == 'jazzy'
    counts = {
        t['topic_metadata']['name']: t['message_count'] for t in info['topics_with_message_count']
    }
    assert counts[viewer.JOINT_STATES_TOPIC] == counts[viewer.TF_TOPIC] == 7
    assert counts[viewer.MARKERS_TOPIC] == 1
    assert info['starting_time']['nanoseconds_since_epoch'] == 5_000_000_000
    assert info['duration']['nanoseconds'] == 60_000_000
    bag.close()


def test_write_samples_refuses_blocks_of_the_wrong_shape(tmp_path):
    bag = recorder.BagWriter(tmp_path / 'bag', TOPICS)
    with pytest.raises(ValueError, match='/joint_states: expected 3 rows of uint8'):
        bag.write_samples([1, 2, 3], [(viewer.JOINT_STATES_TOPIC, np.zeros((2, 10), np.uint8))])
    with pytest.raises(ValueError, match='/tf: expected 2 rows of uint8'):
        bag.write_samples([1, 2], [(viewer.TF_TOPIC, np.zeros((2, 10)))])
    bag.close()


@pytest.mark.parametrize('with_ahead', [False, True])
def test_marker_template_gives_the_serialisers_bytes(with_ahead):
    encoder = viewer.ViewerEncoder(robot.urdf_xml())
    rng = np.random.default_rng(1)
    for n in (1, 2, 3, 17, 40):
        lines = [rng.normal(size=(n, 2))]
        if with_ahead:
            lines.append(rng.normal(size=(2, 2)))
        t = int(rng.integers(0, 2**31 - 1)) * 10**9 + int(rng.integers(0, 10**9))
        tpl = viewer._LineStripsTemplate(encoder.markers_reference, len(lines))
        assert tpl.fill(t, lines) == encoder.markers_reference(t, lines)
    # an empty strip has no padding before its points: the serialiser itself writes it
    empty = [np.zeros((0, 2))] + ([rng.normal(size=(2, 2))] if with_ahead else [])
    tpl = viewer._LineStripsTemplate(encoder.markers_reference, len(empty))
    assert tpl.fill(7, empty) == encoder.markers_reference(7, empty)


def test_markers_of_a_walk_equal_the_reference_step_by_step():
    encoder = viewer.ViewerEncoder(robot.urdf_xml())
    rng = np.random.default_rng(2)
    footholds = []
    for i in range(60):  # beyond the 40 footholds the strip keeps
        foot = (0.4 * i, float(rng.normal(scale=0.01)))
        encoder.footholds.append(foot)
        footholds.append(foot)
        slope = None if i % 7 == 3 else float(rng.normal(scale=0.02))
        walked, ahead = robot.terrain_lines(footholds, slope)
        lines = [walked] if ahead is None else [walked, ahead]
        assert encoder.markers(i * 10**9, slope) == encoder.markers_reference(i * 10**9, lines)
        footholds = [tuple(p) for p in walked]


def test_markers_fall_back_to_the_serialiser_when_the_template_cannot_be_made(monkeypatch):
    def refuse(*_a, **_k):
        raise RuntimeError('marker template: point count not found')

    encoder = viewer.ViewerEncoder(robot.urdf_xml())
    monkeypatch.setattr(viewer, '_LineStripsTemplate', refuse)
    encoder.footholds = [(0.0, 0.0), (0.4, 0.01)]
    walked, ahead = robot.terrain_lines(encoder.footholds, 0.02)
    assert encoder.markers(10**9, 0.02) == encoder.markers_reference(10**9, [walked, ahead])
    assert encoder._line_templates == {2: None}


def _rclpy_motion(rng, k: int):
    """Return a metastable_msgs/StepMotion of k random samples (rclpy's message class)."""
    import array

    from metastable_msgs.msg import StepMotion

    n = len(robot.JOINTS)
    m = StepMotion()
    m.header.stamp.sec, m.header.stamp.nanosec = 12, 345_678_901
    m.header.frame_id = 'odom'
    m.global_step, m.walk, m.walk_step = 2**40 + 3, 7, 11
    m.stance_leg = 'right'
    m.slope = float(rng.normal(scale=0.02))
    m.controller, m.fell = 2, bool(k % 2)
    m.stance_foot.x, m.stance_foot.y, m.stance_foot.z = 1.25, 0.0, -0.03
    m.joint_names = list(robot.JOINTS)
    m.sample_offset_ns = array.array('q', (np.arange(k) * 10_000_000).tolist())
    for field, cols in (('position', n), ('velocity', n), ('effort', n), ('base_pose', 3),
                        ('base_rate', 3)):
        setattr(m, field, array.array('d', rng.normal(size=k * cols).tolist()))
    return m


@pytest.mark.parametrize('k', [0, 1, 56])
def test_step_motion_bytes_are_read_as_rclpy_reads_them(k):
    from rclpy.serialization import serialize_message

    m = _rclpy_motion(np.random.default_rng(k), k)
    got = viewer.parse_step_motion(serialize_message(m))
    want = viewer.motion_arrays(m)
    assert got.stamp_ns == want.stamp_ns == 12_345_678_901
    assert got.stance_foot_xz == want.stance_foot_xz == (1.25, -0.03)
    assert got.slope_rad == want.slope_rad == m.slope
    for field in ('sample_stamps_ns', 'position', 'velocity', 'effort', 'base_pose'):
        a, b = getattr(got, field), getattr(want, field)
        assert a.shape == b.shape and np.array_equal(a, b), field
    assert got.position.shape == (k, len(robot.JOINTS)) and got.base_pose.shape == (k, 3)


def test_malformed_step_motion_bytes_are_a_value_error_naming_the_field():
    from rclpy.serialization import serialize_message

    rng = np.random.default_rng(5)
    m = _rclpy_motion(rng, 3)
    data = serialize_message(m)
    for cut in range(len(data)):  # every truncation: a ValueError, never another exception
        with pytest.raises(ValueError, match='StepMotion'):
            viewer.parse_step_motion(data[:cut])
    with pytest.raises(ValueError, match='not little-endian CDR'):
        viewer.parse_step_motion(b'\x00\x00\x00\x00' + data[4:])
    inside_position = data.index(struct.pack('<d', m.position[0])) + 4
    with pytest.raises(ValueError, match='truncated in position'):
        viewer.parse_step_motion(data[:inside_position])
    m = _rclpy_motion(rng, 3)
    m.joint_names = list(reversed(robot.JOINTS))
    with pytest.raises(ValueError, match="joint_names .* are not the URDF's"):
        viewer.parse_step_motion(serialize_message(m))
    m = _rclpy_motion(rng, 3)
    m.effort = m.effort[:-1]
    with pytest.raises(ValueError, match=r'effort has 11 values, expected 12 \(3 samples x 4\)'):
        viewer.parse_step_motion(serialize_message(m))
    m = _rclpy_motion(rng, 3)
    m.base_pose[4] = float('nan')
    with pytest.raises(ValueError, match='base_pose is not finite'):
        viewer.parse_step_motion(serialize_message(m))


def test_viewer_templates_give_the_serialisers_bytes():
    """Every /joint_states and /tf message equals rosbags' serialisation of the same sample."""
    encoder = viewer.ViewerEncoder(robot.urdf_xml())
    rng = np.random.default_rng(4)
    for k in (1, 2, 56):
        m = _motion(rng, int(rng.integers(0, 2**31 - 1)) * 10**9 + 999_999_999, k, 0.01)
        assert encoder.motion(m)[:-1] == encoder.motion_reference(m)


def test_several_motions_at_once_are_the_motions_one_by_one():
    """Samples of every step, then the markers of every step; the same bytes as step by step."""
    rng = np.random.default_rng(6)
    steps = [_motion(rng, i * 600_000_000, k, 0.01 * i) for i, k in enumerate((56, 0, 3, 56))]
    one, many = viewer.ViewerEncoder(robot.urdf_xml()), viewer.ViewerEncoder(robot.urdf_xml())
    singles = [one.motion(m) for m in steps]
    together = many.motions(steps)
    samples = [r for s in singles for r in s[:-1]]
    markers = [s[-1] for s in singles]
    assert together == samples + markers
