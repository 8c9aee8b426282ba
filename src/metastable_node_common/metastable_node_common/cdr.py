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
The step loop's messages as CDR bytes, written and read without rclpy's message objects.

``metastable_msgs/StepMotion``, ``StepState`` and ``PolicyChoice``, and ``rosgraph_msgs/Clock``.

The simulator publishes one StepMotion a step (~10 kB: five float64 arrays of the sampled swing
phase) and the recorder reads every one. Through rclpy, building the Python message and
serialising it cost the simulator ~60 us a step in a loop (more between the other processes'
work), and the recorder's deserialisation plus the conversion of its arrays ~80-150 us. Here the
bytes are assembled from the arrays and read back into numpy views. The layout is little-endian
CDR (XCDR1, what rmw_fastrtps writes for ROS 2): a 4-byte encapsulation header, then the fields of
``StepMotion.msg`` in order, each aligned to its size relative to the end of the header; strings
are a uint32 length (with the terminating NUL) and the bytes; sequences a uint32 count and the
elements. ``test_cdr.py`` checks the bytes against rclpy's ``serialize_message``.

The per-step messages of the loop go the same way: the simulator publishes each pre-impact state
(StepState) and its /clock as bytes and reads the policy's choice raw, the policy reads the state
raw and publishes its choice as bytes. Building and converting the rclpy messages cost each of
them ~20-30 us a message in a loop here (the message's field checks in Python, the conversion to
C), on the critical path of every step.
"""

from __future__ import annotations

import functools
import struct
from typing import NamedTuple

import numpy as np

ENCAPSULATION = b'\x00\x01\x00\x00'  # CDR, little endian

_U32 = struct.Struct('<I')
_F64 = struct.Struct('<d')
# the fixed-size fields of StepMotion, one layout for the writer and the reader
_HEAD = struct.Struct('<iI')  # header.stamp: sec, nanosec
_GLOBAL = struct.Struct('<Q')  # global_step
_IDS = struct.Struct('<II')  # walk, walk_step
_FLAGS = struct.Struct('<BB')  # controller, fell
_POINT = struct.Struct('<ddd')  # stance_foot
_STATE_DIM = 5  # StepState's float64[5] position and velocity
_VEC5 = struct.Struct('<5d')
_I16 = struct.Struct('<h')
_U8 = struct.Struct('<B')


class Stamp(NamedTuple):
    """A header stamp read from bytes (``builtin_interfaces/Time``'s fields)."""

    sec: int
    nanosec: int


class Header(NamedTuple):
    """A ``std_msgs/Header`` read from bytes: what ``stamp_key`` and the nodes' errors read."""

    stamp: Stamp
    frame_id: str


class _Writer:
    """Appends CDR fields to a list of byte strings, keeping the alignment."""

    def __init__(self):
        self.parts = [ENCAPSULATION]
        self.pos = 0  # bytes after the encapsulation header

    def _pad(self, align: int) -> None:
        pad = -self.pos % align
        if pad:
            self.parts.append(b'\x00' * pad)
            self.pos += pad

    def raw(self, data: bytes, align: int) -> None:
        self._pad(align)
        self.parts.append(data)
        self.pos += len(data)

    def string(self, text: str) -> None:
        data = text.encode('utf-8') + b'\x00'
        self.raw(_U32.pack(len(data)), 4)
        self.raw(data, 1)

    def bytes(self) -> bytes:
        return b''.join(self.parts)

    def header(self, stamp_ns: int, frame_id: str) -> None:
        """Write a std_msgs/Header (stamp [ns] at least 0, frame)."""
        self.raw(_HEAD.pack(*_split_stamp(stamp_ns)), 4)
        self.string(frame_id)


def _split_stamp(stamp_ns: int) -> tuple:
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    if not 0 <= sec < 2**31:
        raise ValueError(f'stamp {stamp_ns} ns is outside builtin_interfaces/Time (0 to 2^31 s)')
    return sec, nanosec


def _vec5(values, field: str) -> bytes:
    v = np.ascontiguousarray(values, dtype='<f8').reshape(-1)
    if v.size != _STATE_DIM:
        raise ValueError(f'{field} must have {_STATE_DIM} values, got {v.size}')
    return v.tobytes()


def encode_clock(stamp_ns: int) -> bytes:
    """Return the CDR bytes of a ``rosgraph_msgs/Clock`` at ``stamp_ns`` [ns]."""
    return ENCAPSULATION + _HEAD.pack(*_split_stamp(stamp_ns))


def encode_step_state(*, stamp_ns: int, frame_id: str, global_step: int, walk: int, walk_step: int,
                      position, velocity) -> bytes:
    """
    Return the CDR bytes of a ``metastable_msgs/StepState`` (what ``serialize_message`` gives).

    Parameters
    ----------
    stamp_ns : int
        Header stamp [ns]: the sim time of the pre-impact state, at least 0.
    frame_id : str
        Header frame.
    global_step, walk, walk_step : int
        The state's step identity.
    position, velocity : array_like, shape (5,)
        q1..q5 [rad] and dq1..dq5 [rad/s].

    """
    w = _Writer()
    w.header(stamp_ns, frame_id)
    w.raw(_GLOBAL.pack(int(global_step)), 8)
    w.raw(_IDS.pack(int(walk), int(walk_step)), 4)
    w.raw(_vec5(position, 'position'), 8)
    w.raw(_vec5(velocity, 'velocity'), 8)
    return w.bytes()


def encode_policy_choice(*, stamp_ns: int, frame_id: str, global_step: int, controller: int,
                         mesh_index: int, slope_index: int, mesh_distance: float, far: bool,
                         decision_latency: float, next_slope_index: int) -> bytes:
    """
    Return the CDR bytes of a ``metastable_msgs/PolicyChoice`` (fields as in PolicyChoice.msg).

    Parameters
    ----------
    stamp_ns : int
        Header stamp [ns]: the stamp of the state decided on.
    frame_id : str
        Header frame (the state's).
    global_step : int
        Step index of that state.
    controller : int
        The choice, 1 or 2.
    mesh_index : int
        Nearest mesh state.
    slope_index : int
        The lookahead's member of S.
    mesh_distance : float
        Squared weighted distance to the nearest mesh state.
    far : bool
        Whether that distance is beyond the table's far threshold.
    decision_latency : float
        State (and lookahead) received to choice ready [s].
    next_slope_index : int
        The next lookahead's member of S, -1 for a one-step table.

    """
    w = _Writer()
    w.header(stamp_ns, frame_id)
    w.raw(_GLOBAL.pack(int(global_step)), 8)
    w.raw(_U8.pack(int(controller)), 1)
    w.raw(_U32.pack(int(mesh_index)), 4)
    w.raw(_U8.pack(int(slope_index)), 1)
    w.raw(_F64.pack(float(mesh_distance)), 8)
    w.raw(_U8.pack(bool(far)), 1)
    w.raw(_F64.pack(float(decision_latency)), 8)
    w.raw(_I16.pack(int(next_slope_index)), 2)
    return w.bytes()


#: The sampled arrays of a StepMotion in message order: (name, dtype, columns per sample; 1 = a
#: sequence of scalars, None = one column a joint).
MOTION_LAYOUT = (
    ('sample_offset_ns', '<i8', 1),
    ('position', '<f8', None),
    ('velocity', '<f8', None),
    ('effort', '<f8', None),
    ('base_pose', '<f8', 3),
    ('base_rate', '<f8', 3),
)


def step_motion_buffer(
    *,
    stamp_ns: int,
    frame_id: str,
    global_step: int,
    walk: int,
    walk_step: int,
    stance_leg: str,
    slope_rad: float,
    controller: int,
    fell: bool,
    stance_foot_xz,
    joint_names,
    n_samples: int,
) -> tuple:
    """
    Lay out a ``metastable_msgs/StepMotion`` of ``n_samples`` samples, all but the samples written.

    The simulator samples each swing phase straight into the message this way: it fills the
    views, then publishes ``bytes(buffer)``.

    Parameters
    ----------
    stamp_ns : int
        Header stamp [ns] (sim time of the step's pre-impact state), at least 0.
    frame_id : str
        Header frame of the poses.
    global_step, walk, walk_step : int
        Step identity.
    stance_leg : str
        ``'left'`` or ``'right'``.
    slope_rad : float
        True slope of the step [rad].
    controller : int
        Controller applied (1 or 2).
    fell : bool
        Whether the step failed.
    stance_foot_xz : (float, float)
        Stance foot in ``frame_id`` [m] (y = 0).
    joint_names : sequence of str
        Column order of the joint arrays.
    n_samples : int
        Samples K of the swing phase.

    Returns
    -------
    (bytearray, dict)
        The message's bytes, and writable numpy views into them by field: ``sample_offset_ns``
        int64 (K,), ``position``, ``velocity``, ``effort`` float64 (K, J), ``base_pose`` and
        ``base_rate`` float64 (K, 3), K = ``n_samples``, J = ``len(joint_names)``.

    """
    n = int(n_samples)
    if n < 0:
        raise ValueError(f'n_samples must be at least 0, got {n}')
    w = _Writer()
    w.header(stamp_ns, frame_id)
    w.raw(_GLOBAL.pack(int(global_step)), 8)
    w.raw(_IDS.pack(int(walk), int(walk_step)), 4)
    w.string(stance_leg)
    w.raw(_F64.pack(float(slope_rad)), 8)
    w.raw(_FLAGS.pack(int(controller), bool(fell)), 1)
    w.raw(_POINT.pack(float(stance_foot_xz[0]), 0.0, float(stance_foot_xz[1])), 8)
    w.raw(_joint_names_block(tuple(joint_names)), 4)
    head = w.bytes()
    places, size = _motion_places(w.pos, n, len(joint_names))
    buf = bytearray(size)
    buf[:len(head)] = head
    views = {}
    for name, dtype, shape, count_at, start, count in places:
        _U32.pack_into(buf, count_at, count)
        views[name] = (
            np.frombuffer(buf, dtype=dtype, count=count, offset=start).reshape(shape)
            if count else np.zeros(shape, dtype=dtype)
        )
    return buf, views


@functools.lru_cache(maxsize=16)
def _joint_names_block(joint_names: tuple) -> bytes:
    """Return the joint_names field (count, then the strings) written from a 4-aligned place."""
    w = _Writer()
    w.raw(_U32.pack(len(joint_names)), 4)
    for name in joint_names:
        w.string(name)
    return w.bytes()[len(ENCAPSULATION):]


@functools.lru_cache(maxsize=512)
def _motion_places(pos: int, n: int, joints: int) -> tuple:
    """
    Place the sampled arrays after a head that ends ``pos`` bytes after the encapsulation.

    Returns ((name, dtype, shape, count offset, data offset, count) in message order, the size of
    the whole message), offsets from the start of the bytes.
    """
    places = []
    for name, dtype, cols in MOTION_LAYOUT:
        shape = (n,) if cols == 1 else (n, joints if cols is None else cols)
        count = n * (1 if cols == 1 else shape[1])
        pos += -pos % 4
        count_at = pos
        pos += 4
        if count:  # an empty sequence is its count alone (no alignment), as Fast CDR writes it
            pos += -pos % 8
        places.append((name, dtype, shape, len(ENCAPSULATION) + count_at,
                       len(ENCAPSULATION) + pos, count))
        pos += 8 * count
    return tuple(places), len(ENCAPSULATION) + pos


def encode_step_motion(*, sample_offset_ns, position, velocity, effort, base_pose, base_rate,
                       **fields) -> bytes:
    """
    Return the CDR bytes of a ``metastable_msgs/StepMotion`` (what ``serialize_message`` gives).

    Parameters
    ----------
    sample_offset_ns : array_like of int, shape (K,)
        Offset of each sample from the stamp [ns].
    position, velocity, effort : array_like, shape (K, J)
        Joint positions [rad], velocities [rad/s], torques [N m], row-major.
    base_pose, base_rate : array_like, shape (K, 3)
        Planar pose of the base (x [m], z [m], angle [rad]) and its rate, row-major.
    **fields
        The message's other fields, as :func:`step_motion_buffer` takes them (``stamp_ns``,
        ``frame_id``, ``global_step``, ``walk``, ``walk_step``, ``stance_leg``, ``slope_rad``,
        ``controller``, ``fell``, ``stance_foot_xz``, ``joint_names``).

    Raises
    ------
    ValueError
        An array whose size is not that of K samples (K = the number of offsets).

    """
    arrays = dict(sample_offset_ns=sample_offset_ns, position=position, velocity=velocity,
                  effort=effort, base_pose=base_pose, base_rate=base_rate)
    buf, views = step_motion_buffer(**fields, n_samples=np.size(sample_offset_ns))
    for name, view in views.items():
        a = np.asarray(arrays[name]).reshape(-1)
        if a.size != view.size:
            raise ValueError(f'{name} has {a.size} values; {view.size} for '
                             f'{view.shape[0]} samples of shape {view.shape[1:]}')
        view.reshape(-1)[:] = a
    return bytes(buf)


class _Reader:
    """Reads CDR fields in order, bounds checked: a ValueError names the field that is cut."""

    def __init__(self, data, what: str):
        self.data = memoryview(data).cast('B')
        self.what = what
        if len(self.data) < 4 or bytes(self.data[:2]) != ENCAPSULATION[:2]:
            raise ValueError(f'{what}: not little-endian CDR ({len(self.data)} bytes)')
        self.pos = 4

    def _take(self, size: int, align: int, field: str) -> int:
        self.pos += -(self.pos - 4) % align
        start, self.pos = self.pos, self.pos + size
        if self.pos > len(self.data):
            raise ValueError(f'{self.what}: truncated in {field} ({len(self.data)} bytes)')
        return start

    def unpack(self, fmt: struct.Struct, align: int, field: str) -> tuple:
        return fmt.unpack_from(self.data, self._take(fmt.size, align, field))

    def string(self, field: str) -> str:
        (n,) = self.unpack(_U32, 4, field)
        start = self._take(n, 1, field)
        raw = bytes(self.data[start: start + n])
        if n == 0 or raw[-1] != 0:
            raise ValueError(f'{self.what}: {field} is not a terminated string')
        return raw[:-1].decode('utf-8', errors='replace')

    def sequence(self, dtype: str, field: str) -> np.ndarray:
        """Read a sequence of 8-byte numbers (``dtype`` '<f8' or '<i8') as a view."""
        (n,) = self.unpack(_U32, 4, field)
        if n == 0:  # no alignment after the count of an empty sequence
            return np.zeros(0, dtype=dtype)
        start = self._take(8 * n, 8, field)
        return np.frombuffer(self.data, dtype=dtype, count=n, offset=start)


def _read_header(r: '_Reader') -> Header:
    sec, nanosec = r.unpack(_HEAD, 4, 'header.stamp')
    return Header(Stamp(sec, nanosec), r.string('header.frame_id'))


def decode_step_state(data) -> dict:
    """
    Read a ``metastable_msgs/StepState`` from its CDR bytes.

    Returns
    -------
    dict
        ``header`` (:class:`Header`), ``global_step``, ``walk``, ``walk_step``, and ``position``
        and ``velocity`` as tuples of 5 floats (not yet checked for finiteness).

    Raises
    ------
    ValueError
        If the bytes are not little-endian CDR, or end inside a field (named).

    """
    r = _Reader(data, 'StepState')
    out = {'header': _read_header(r)}
    (out['global_step'],) = r.unpack(_GLOBAL, 8, 'global_step')
    out['walk'], out['walk_step'] = r.unpack(_IDS, 4, 'walk, walk_step')
    out['position'] = r.unpack(_VEC5, 8, 'position')
    out['velocity'] = r.unpack(_VEC5, 8, 'velocity')
    return out


def decode_policy_choice(data) -> dict:
    """
    Read a ``metastable_msgs/PolicyChoice`` from its CDR bytes.

    Returns
    -------
    dict
        ``header`` (:class:`Header`) and the message's other fields by name (``far`` a bool).

    Raises
    ------
    ValueError
        If the bytes are not little-endian CDR, or end inside a field (named).

    """
    r = _Reader(data, 'PolicyChoice')
    out = {'header': _read_header(r)}
    (out['global_step'],) = r.unpack(_GLOBAL, 8, 'global_step')
    (out['controller'],) = r.unpack(_U8, 1, 'controller')
    (out['mesh_index'],) = r.unpack(_U32, 4, 'mesh_index')
    (out['slope_index'],) = r.unpack(_U8, 1, 'slope_index')
    (out['mesh_distance'],) = r.unpack(_F64, 8, 'mesh_distance')
    (far,) = r.unpack(_U8, 1, 'far')
    out['far'] = bool(far)
    (out['decision_latency'],) = r.unpack(_F64, 8, 'decision_latency')
    (out['next_slope_index'],) = r.unpack(_I16, 2, 'next_slope_index')
    return out


#: The sampled float64 arrays of a StepMotion, in message order.
MOTION_ARRAYS = tuple(name for name, dtype, _ in MOTION_LAYOUT if dtype == '<f8')


def decode_step_motion(data) -> dict:
    """
    Read a ``metastable_msgs/StepMotion`` from its CDR bytes.

    Returns
    -------
    dict
        The keyword arguments of :func:`encode_step_motion`; the arrays are flat views of
        ``data`` (``sample_offset_ns`` int64, the others float64), not yet checked or shaped.

    Raises
    ------
    ValueError
        If the bytes are not little-endian CDR, or end inside a field (named).

    """
    r = _Reader(data, 'StepMotion')
    h = _read_header(r)
    out = {'stamp_ns': h.stamp.sec * 1_000_000_000 + h.stamp.nanosec, 'frame_id': h.frame_id}
    (out['global_step'],) = r.unpack(_GLOBAL, 8, 'global_step')
    out['walk'], out['walk_step'] = r.unpack(_IDS, 4, 'walk, walk_step')
    out['stance_leg'] = r.string('stance_leg')
    (out['slope_rad'],) = r.unpack(_F64, 8, 'slope')
    controller, fell = r.unpack(_FLAGS, 1, 'controller, fell')
    out['controller'], out['fell'] = controller, bool(fell)
    x, _, z = r.unpack(_POINT, 8, 'stance_foot')
    out['stance_foot_xz'] = (x, z)
    (n,) = r.unpack(_U32, 4, 'joint_names')
    out['joint_names'] = [r.string('joint_names') for _ in range(n)]
    for field, dtype, _ in MOTION_LAYOUT:
        out[field] = r.sequence(dtype, field)
    return out
