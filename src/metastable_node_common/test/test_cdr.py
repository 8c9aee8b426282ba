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

"""
StepMotion's CDR bytes written and read here against rclpy's own serialiser.

The padding bytes are not compared: rclpy (Fast CDR) leaves them as they were in its buffer, so
two serialisations of the same message may differ there; and when every sequence is empty its
buffer is longer than its content (20 bytes of its size estimate). Everything else is: the
content's length, each side read by the other, and the bytes outside the padding.
"""

import array

import numpy as np
import pytest

from metastable_node_common import cdr

JOINTS = ['left_hip', 'right_hip', 'left_knee', 'right_knee']


def _fields(rng, k: int, **over) -> dict:
    f = dict(
        stamp_ns=int(rng.integers(0, 2**31 - 1)) * 1_000_000_000 + int(rng.integers(0, 10**9)),
        frame_id='odom',
        global_step=2**40 + int(rng.integers(0, 1000)),
        walk=int(rng.integers(0, 99)),
        walk_step=int(rng.integers(0, 99)),
        stance_leg='left' if k % 2 else 'right',
        slope_rad=float(rng.normal(scale=0.02)),
        controller=int(rng.integers(1, 3)),
        fell=bool(k % 2),
        stance_foot_xz=(float(rng.normal()), float(rng.normal())),
        joint_names=JOINTS,
        sample_offset_ns=np.arange(k, dtype=np.int64) * 10_000_000,
        position=rng.normal(size=(k, 4)),
        velocity=rng.normal(size=(k, 4)),
        effort=rng.normal(size=(k, 4)),
        base_pose=rng.normal(size=(k, 3)),
        base_rate=rng.normal(size=(k, 3)),
    )
    f.update(over)
    return f


def _rclpy_bytes(f: dict) -> bytes:
    from metastable_msgs.msg import StepMotion
    from rclpy.serialization import serialize_message

    m = StepMotion()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(f['stamp_ns'], 1_000_000_000)
    m.header.frame_id = f['frame_id']
    m.global_step, m.walk, m.walk_step = f['global_step'], f['walk'], f['walk_step']
    m.stance_leg, m.slope = f['stance_leg'], f['slope_rad']
    m.controller, m.fell = f['controller'], f['fell']
    m.stance_foot.x, m.stance_foot.z = f['stance_foot_xz']
    m.joint_names = list(f['joint_names'])
    m.sample_offset_ns = array.array('q', np.asarray(f['sample_offset_ns']).tobytes())
    for name in cdr.MOTION_ARRAYS:
        setattr(m, name, array.array('d', np.ascontiguousarray(f[name]).tobytes()))
    return serialize_message(m)


def _same_message(data: bytes, f: dict) -> None:
    """Check ``data`` against rclpy's serialisation of ``f``: length, each read by the other."""
    from metastable_msgs.msg import StepMotion
    from rclpy.serialization import deserialize_message

    ref = _rclpy_bytes(f)
    assert len(data) == len(ref) or (len(f['sample_offset_ns']) == 0 and len(data) < len(ref))
    for raw in (data, ref):
        back = cdr.decode_step_motion(raw)
        for key, value in f.items():
            if isinstance(value, np.ndarray):
                assert np.array_equal(back[key], value.reshape(-1)), key
            elif key == 'joint_names':
                assert back[key] == list(value)
            else:
                assert back[key] == value, key
    assert deserialize_message(data, StepMotion) == deserialize_message(ref, StepMotion)
    # outside the padding the bytes are equal: padding is where ours has zeros and rclpy's not
    diff = [i for i, (a, b) in enumerate(zip(data, ref[:len(data)])) if a != b]
    assert all(data[i] == 0 for i in diff)
    assert len(diff) <= 7 * 12  # at most 7 bytes before each aligned field


@pytest.mark.parametrize('k', [0, 1, 2, 56])
def test_step_motion_bytes_are_rclpys(k):
    f = _fields(np.random.default_rng(k), k)
    _same_message(cdr.encode_step_motion(**f), f)


def test_odd_string_lengths_keep_the_alignment():
    """Strings of every length before 8-byte fields: the layout of rclpy's serialiser."""
    rng = np.random.default_rng(9)
    for n in range(9):
        f = _fields(rng, 3, frame_id='f' * n, stance_leg='s' * (8 - n),
                    joint_names=['j' * (i + n) for i in range(4)])
        _same_message(cdr.encode_step_motion(**f), f)


def test_a_buffer_filled_in_place_is_the_encoded_message():
    """step_motion_buffer's views, filled, give encode_step_motion's bytes (as the simulator)."""
    rng = np.random.default_rng(4)
    for k in (0, 1, 57):
        f = _fields(rng, k)
        arrays = {name: f.pop(name) for name in ('sample_offset_ns', *cdr.MOTION_ARRAYS)}
        buf, views = cdr.step_motion_buffer(**f, n_samples=k)
        assert {n: v.shape for n, v in views.items()} == {n: a.shape for n, a in arrays.items()}
        for name, a in arrays.items():
            views[name][...] = a
        assert bytes(buf) == cdr.encode_step_motion(**f, **arrays)
    with pytest.raises(ValueError, match='position has 8 values; 12 for 3 samples'):
        f = _fields(rng, 3)
        cdr.encode_step_motion(**dict(f, position=np.zeros((2, 4))))


def test_cut_or_foreign_bytes_are_a_value_error_naming_the_field():
    data = cdr.encode_step_motion(**_fields(np.random.default_rng(1), 3))
    for cut in range(len(data)):
        with pytest.raises(ValueError, match='StepMotion'):
            cdr.decode_step_motion(data[:cut])
    with pytest.raises(ValueError, match='not little-endian CDR'):
        cdr.decode_step_motion(b'\x00\x00\x00\x00' + data[4:])
    with pytest.raises(ValueError, match='truncated in base_rate'):
        cdr.decode_step_motion(data[:-4])


# -- the per-step messages: StepState, PolicyChoice, Clock -------------------------------------

def _padding_only_differs(data: bytes, ref: bytes) -> None:
    """Equal length; where bytes differ, ours are zeros (rclpy's padding: whatever was there)."""
    assert len(data) == len(ref)
    diff = [i for i, (a, b) in enumerate(zip(data, ref)) if a != b]
    assert all(data[i] == 0 for i in diff) and len(diff) <= 7 * 4


def _header(stamp_ns: int, frame_id: str):
    from std_msgs.msg import Header

    h = Header(frame_id=frame_id)
    h.stamp.sec, h.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return h


@pytest.mark.parametrize('frame', ['', 'b', 'base_link', 'a_frame_name'])
def test_step_state_bytes_are_rclpys_both_ways(frame):
    from metastable_msgs.msg import StepState
    from rclpy.serialization import deserialize_message, serialize_message

    rng = np.random.default_rng(len(frame))
    x = rng.normal(size=10)
    stamp = 1_234 * 1_000_000_000 + 567_890_123
    data = cdr.encode_step_state(stamp_ns=stamp, frame_id=frame, global_step=2**40 + 3, walk=7,
                                 walk_step=11, position=x[:5], velocity=x[5:])
    m = StepState(header=_header(stamp, frame), global_step=2**40 + 3, walk=7, walk_step=11,
                  position=x[:5], velocity=x[5:])
    ref = serialize_message(m)
    _padding_only_differs(data, ref)
    assert deserialize_message(data, StepState) == m
    for raw in (data, ref):
        d = cdr.decode_step_state(raw)
        assert d['header'] == cdr.Header(cdr.Stamp(1_234, 567_890_123), frame)
        assert (d['global_step'], d['walk'], d['walk_step']) == (2**40 + 3, 7, 11)
        assert d['position'] == tuple(x[:5]) and d['velocity'] == tuple(x[5:])


@pytest.mark.parametrize(
    'frame,far,nxt', [('base_link', False, -1), ('', True, 40), ('abc', True, 0)]
)
def test_policy_choice_bytes_are_rclpys_both_ways(frame, far, nxt):
    from metastable_msgs.msg import PolicyChoice
    from rclpy.serialization import deserialize_message, serialize_message

    f = dict(global_step=2**33 + 5, controller=2, mesh_index=40_819, slope_index=80,
             mesh_distance=0.012345, far=far, decision_latency=1.9e-4, next_slope_index=nxt)
    stamp = 99 * 1_000_000_000 + 1
    data = cdr.encode_policy_choice(stamp_ns=stamp, frame_id=frame, **f)
    m = PolicyChoice(header=_header(stamp, frame), **f)
    ref = serialize_message(m)
    _padding_only_differs(data, ref)
    assert deserialize_message(data, PolicyChoice) == m
    for raw in (data, ref):
        d = cdr.decode_policy_choice(raw)
        assert d.pop('header') == cdr.Header(cdr.Stamp(99, 1), frame) and d == f


def test_clock_bytes_are_rclpys():
    from rclpy.serialization import deserialize_message, serialize_message
    from rosgraph_msgs.msg import Clock

    m = Clock()
    m.clock.sec, m.clock.nanosec = 12, 345
    assert cdr.encode_clock(12_000_000_345) == serialize_message(m)
    assert deserialize_message(cdr.encode_clock(12_000_000_345), Clock) == m


def test_step_messages_refuse_bad_fields_and_cut_bytes():
    with pytest.raises(ValueError, match='position must have 5 values'):
        cdr.encode_step_state(stamp_ns=0, frame_id='', global_step=0, walk=0, walk_step=0,
                              position=np.zeros(4), velocity=np.zeros(5))
    with pytest.raises(ValueError, match='outside builtin_interfaces/Time'):
        cdr.encode_clock(-1)
    data = cdr.encode_step_state(stamp_ns=5, frame_id='base_link', global_step=1, walk=0,
                                 walk_step=1, position=np.ones(5), velocity=np.ones(5))
    for cut in range(len(data)):
        with pytest.raises(ValueError, match='StepState'):
            cdr.decode_step_state(data[:cut])
    with pytest.raises(ValueError, match='truncated in velocity'):
        cdr.decode_step_state(data[:-8])
    choice = cdr.encode_policy_choice(stamp_ns=5, frame_id='base_link', global_step=1,
                                      controller=1, mesh_index=0, slope_index=0,
                                      mesh_distance=0.0, far=False, decision_latency=0.0,
                                      next_slope_index=-1)
    for cut in range(len(choice)):
        with pytest.raises(ValueError, match='PolicyChoice'):
            cdr.decode_policy_choice(choice[:cut])
