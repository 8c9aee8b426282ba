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
The viewer topics from the simulator's per-step motion, as CDR bytes.

What a ROS viewer needs, from the simulator's per-step motion: /joint_states, /tf, /tf_static and
/terrain/markers as CDR bytes with their sim-time stamps.

``biped_sim_node`` publishes one ``metastable_msgs/StepMotion`` per step (the swing phase sampled
at ``motion_rate_hz`` of sim time): a few kilobytes instead of ~60 JointState and ~60 TFMessage
publishes per step, which would cost the loop ~9 ms a step through rclpy. The recorder turns each
into the standard viewer topics, like robot_state_publisher would, with the kinematics read from
/robot_description (the URDF of :func:`metastable.robot.urdf_xml`), and ``metastable replay``
publishes them live. Every sample becomes one sensor_msgs/JointState and one tf2_msgs/TFMessage
stamped with the sample's sim time.

Encoding: the messages of a run have a fixed layout (fixed frame and joint names), so each is
serialised once with rosbags' Jazzy typestore as a template and the samples' numbers are written
into copies of it at their offsets, vectorised over the steps of a recorder poll (rosbags' own
serialiser would cost ~3 ms a step in Python). The recorder reads each StepMotion from its CDR
bytes (:func:`parse_step_motion`).
"""

from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np

from metastable.viewer import robot
from metastable.online import names
from metastable_node_common import cdr

JOINT_STATES_TOPIC = names.recorded(names.JOINT_STATES)
TF_TOPIC = names.recorded(names.TF)
TF_STATIC_TOPIC = names.recorded(names.TF_STATIC)
MARKERS_TOPIC = names.recorded(names.MARKERS)
TOPICS = tuple((t.recorded, t.msgtype) for t in names.VIEWER_TOPICS)

_TYPESTORE = None


def typestore():
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def _time(ts, t_ns: int):
    return ts.types["builtin_interfaces/msg/Time"](
        sec=int(t_ns) // 1_000_000_000, nanosec=int(t_ns) % 1_000_000_000
    )


def _header(ts, t_ns, frame):
    return ts.types["std_msgs/msg/Header"](stamp=_time(ts, t_ns), frame_id=frame)


def _tf_message(ts, transforms, stamps_ns):
    T = ts.types
    out = []
    for tr, t in zip(transforms, stamps_ns):
        out.append(
            T["geometry_msgs/msg/TransformStamped"](
                header=_header(ts, t, tr.parent),
                child_frame_id=tr.child,
                transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](*map(float, tr.translation)),
                    rotation=T["geometry_msgs/msg/Quaternion"](*map(float, tr.rotation)),
                ),
            )
        )
    return T["tf2_msgs/msg/TFMessage"](transforms=out)


class MotionArrays(NamedTuple):
    """
    One ``metastable_msgs/StepMotion`` as checked arrays (what the viewer topics need of it).

    Attributes
    ----------
    stamp_ns : int
        Sim time of the step's pre-impact state [ns] (the message's header stamp).
    sample_stamps_ns : ndarray of int64, shape (K,)
        Sim time of each sample [ns].
    position, velocity, effort : ndarray, shape (K, 4)
        Joint positions [rad], velocities [rad/s] and torques [N m], columns in the order of
        :data:`metastable.viewer.robot.JOINTS`.
    base_pose : ndarray, shape (K, 3)
        Planar pose of base_link in odom: x [m], z [m], torso angle about -y [rad].
    stance_foot_xz : (float, float)
        Stance foot in odom [m].
    slope_rad : float
        True slope of the step [rad].

    """

    stamp_ns: int
    sample_stamps_ns: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray
    base_pose: np.ndarray
    stance_foot_xz: tuple
    slope_rad: float


def _checked_motion(stamp_ns, offsets_ns, joint_names, arrays, foot, slope) -> MotionArrays:
    """Return the arrays of one StepMotion, or raise ValueError naming what does not fit."""
    names_ = tuple(joint_names)
    if names_ != robot.JOINTS:
        raise ValueError(
            f"StepMotion: joint_names {list(names_)} are not the URDF's {list(robot.JOINTS)}"
        )
    offs = np.asarray(offsets_ns, dtype=np.int64).reshape(-1)
    k = offs.size
    shaped = {}
    for field, cols in _MOTION_ARRAYS:
        v = np.asarray(arrays[field], dtype=float).reshape(-1)
        if v.size != k * cols:
            raise ValueError(
                f"StepMotion: {field} has {v.size} values, expected {k * cols} "
                f"({k} samples x {cols})"
            )
        shaped[field] = v.reshape(k, cols)
    if k and not np.isfinite(np.concatenate([v.reshape(-1) for v in shaped.values()])).all():
        bad = next(f for f, v in shaped.items() if not np.isfinite(v).all())
        raise ValueError(f"StepMotion: {bad} is not finite")
    foot = (float(foot[0]), float(foot[1]))
    if not (np.isfinite(foot).all() and np.isfinite(slope)):
        raise ValueError("StepMotion: stance_foot or slope is not finite")
    return MotionArrays(
        int(stamp_ns),
        int(stamp_ns) + offs,
        shaped["position"],
        shaped["velocity"],
        shaped["effort"],
        shaped["base_pose"],
        foot,
        float(slope),
    )


# the sampled float64 arrays of a StepMotion (in message order) and their columns per sample
_MOTION_ARRAYS = tuple(
    (name, len(robot.JOINTS) if cols is None else cols)
    for name, _, cols in cdr.MOTION_LAYOUT
    if name in cdr.MOTION_ARRAYS
)


def motion_arrays(m) -> MotionArrays:
    """
    Return the :class:`MotionArrays` of a StepMotion message object (rclpy, rosbags or alike).

    Raises
    ------
    ValueError
        If its joint names are not the URDF's, an array's size is not a whole number of samples,
        or a value is not finite.

    """
    stamp = int(m.header.stamp.sec) * 1_000_000_000 + int(m.header.stamp.nanosec)
    arrays = {f: getattr(m, f, None) for f, _ in _MOTION_ARRAYS}
    if arrays["base_rate"] is None:  # a message object without it (older recordings, tests)
        arrays["base_rate"] = np.zeros(3 * len(np.asarray(m.sample_offset_ns).reshape(-1)))
    names_ = getattr(m, "joint_names", None)
    return _checked_motion(
        stamp,
        m.sample_offset_ns,
        robot.JOINTS if names_ is None else names_,
        arrays,
        (m.stance_foot.x, m.stance_foot.z),
        m.slope,
    )


def parse_step_motion(data) -> MotionArrays:
    """
    Read the :class:`MotionArrays` of a ``metastable_msgs/StepMotion`` from its CDR bytes.

    :func:`metastable_node_common.cdr.decode_step_motion` (the fields straight into arrays, ~50
    us for a 56-sample step in a loop here, against ~80-150 us for rclpy's
    ``deserialize_message`` and :func:`motion_arrays` of its message), then the checks of
    :func:`motion_arrays`. The arrays are views of ``data``.

    Raises
    ------
    ValueError
        If the bytes are not little-endian CDR, end inside a field, or the message fails the
        checks of :func:`motion_arrays`.

    """
    f = cdr.decode_step_motion(data)
    return _checked_motion(
        f["stamp_ns"], f["sample_offset_ns"], f["joint_names"], f, f["stance_foot_xz"],
        f["slope_rad"],
    )


_STAMP_DTYPE = np.dtype([("sec", "<i4"), ("nanosec", "<u4")])  # builtin_interfaces/Time


def _stamp_array(stamps_ns) -> np.ndarray:
    """Sim times [ns] as builtin_interfaces/Time records (sec, nanosec), shape of the input."""
    st = np.asarray(stamps_ns, dtype=np.int64)
    out = np.empty(st.shape, dtype=_STAMP_DTYPE)
    out["sec"] = st // 1_000_000_000
    out["nanosec"] = st % 1_000_000_000
    return out


class _Template:
    """
    A serialised message whose numbers sit at fixed offsets, found through sentinel values.

    Filling K messages writes one structured array whose fields are the message's runs of
    consecutive float64 values and its stamps, over copies of the template's bytes: a few numpy
    assignments however many numbers the message holds.
    """

    def __init__(self, data: bytes, float_sentinels: list, time_sentinels: list):
        self.data = np.frombuffer(data, dtype=np.uint8)
        self.float_offsets = [_unique(data, struct.pack("<d", v)) for v in float_sentinels]
        self.time_offsets = [_unique(data, struct.pack("<i", s)) for s in time_sentinels]
        names, formats, offsets = [], [], []
        # runs of values that follow each other in the message: (field, first value, count)
        self._float_runs = []
        start, offs = 0, self.float_offsets
        for i in range(1, len(offs) + 1):
            if i == len(offs) or offs[i] != offs[i - 1] + 8:
                name = f"f{len(self._float_runs)}"
                self._float_runs.append((name, start, i - start))
                names.append(name)
                formats.append(("<f8", (i - start,)))
                offsets.append(self.float_offsets[start])
                start = i
        self._time_fields = [f"t{j}" for j in range(len(self.time_offsets))]
        names += self._time_fields
        formats += [_STAMP_DTYPE] * len(self.time_offsets)
        offsets += self.time_offsets
        self._dtype = np.dtype(
            {"names": names, "formats": formats, "offsets": offsets, "itemsize": self.data.size}
        )

    def fill(self, floats: np.ndarray, stamps_ns: np.ndarray) -> list:
        """``floats`` (K, n_float) and ``stamps_ns`` (K, n_time) into K serialised messages."""
        return [row.tobytes() for row in self.fill_rows(floats, stamps_ns)]

    def fill_rows(self, floats: np.ndarray, stamps_ns: np.ndarray) -> np.ndarray:
        """
        As :meth:`fill`, the K messages as the rows of a (K, length) uint8 array.

        ``stamps_ns`` may also be (K,) or (K, 1): the one stamp of each sample in every stamp of
        its message.
        """
        floats = np.asarray(floats, dtype=float)
        k = floats.shape[0]
        rows = np.empty(k, dtype=self._dtype)
        out = rows.view(np.uint8).reshape(k, self.data.size)
        out[:] = self.data
        for name, start, n in self._float_runs:
            rows[name] = floats[:, start: start + n]
        st = np.asarray(stamps_ns, dtype=np.int64).reshape(k, -1)
        if st.shape[1] == 1:
            stamps = _stamp_array(st[:, 0])
            for name in self._time_fields:
                rows[name] = stamps
        else:
            for j, name in enumerate(self._time_fields):
                rows[name] = _stamp_array(st[:, j])
        return out


class ViewerEncoder:
    """
    Turns StepMotion messages into (topic, log_time_ns, cdr bytes) of the viewer topics.

    Parameters
    ----------
    urdf : str
        The robot description; its joint origins are the link lengths of the transforms.

    """

    def __init__(self, urdf: str):
        self.urdf = urdf
        self.lengths = robot.lengths_from_urdf(urdf)
        ts = typestore()
        T = ts.types
        n = len(robot.JOINTS)
        # JointState: position, velocity, effort of each joint; one stamp
        sent = [1.0e6 + 0.123 * (i + 1) for i in range(3 * n)]
        js = T["sensor_msgs/msg/JointState"](
            header=_header(ts, 0, ""),
            name=list(robot.JOINTS),
            position=np.array(sent[:n]),
            velocity=np.array(sent[n: 2 * n]),
            effort=np.array(sent[2 * n:]),
        )
        js.header.stamp.sec = 0x5EED0001
        self.joint_state = _Template(
            ts.serialize_cdr(js, "sensor_msgs/msg/JointState"), sent, [0x5EED0001]
        )
        # TFMessage of the moving transforms: translation (3) + rotation (4) each; one stamp each
        trs = robot.moving_transforms(np.zeros(3), np.zeros(n), self.lengths)
        self.n_tf = len(trs)
        fs = [2.0e6 + 0.317 * (i + 1) for i in range(7 * self.n_tf)]
        trs = [
            robot.Transform(
                tr.parent, tr.child, tuple(fs[7 * i: 7 * i + 3]), tuple(fs[7 * i + 3: 7 * i + 7])
            )
            for i, tr in enumerate(trs)
        ]
        tss = [0x5EED0100 + i for i in range(self.n_tf)]
        msg = _tf_message(ts, trs, [0] * self.n_tf)
        for tr, s in zip(msg.transforms, tss):
            tr.header.stamp.sec = s
        self.tf = _Template(ts.serialize_cdr(msg, "tf2_msgs/msg/TFMessage"), fs, tss)
        self.footholds = []
        self._line_templates = {}

    def static_tf(self, stamp_ns: int = 0) -> bytes:
        """/tf_static: world -> odom and the fixed shin -> sole joints."""
        ts = typestore()
        trs = robot.static_transforms(self.lengths)
        return ts.serialize_cdr(
            _tf_message(ts, trs, [stamp_ns] * len(trs)), "tf2_msgs/msg/TFMessage"
        )

    def motion(self, m) -> list:
        """(topic, log_time_ns, bytes) for one StepMotion ``m`` (rclpy or rosbags message)."""
        return self.motions([m])

    def motions(self, motions) -> list:
        """
        Return (topic, log_time_ns, bytes) of several StepMotions, ordered as motions_samples.

        The samples of every step (/joint_states and /tf of each sample in turn), then the markers
        of every step.
        """
        stamps, blocks, markers = self.motions_samples(motions)
        out = [
            (topic, int(t), buf[i].tobytes())
            for i, t in enumerate(stamps)
            for topic, buf in blocks
        ]
        return out + markers

    def motions_samples(self, motions):
        """
        Encode several StepMotions at once (the samples of all in one array per topic).

        Parameters
        ----------
        motions : sequence of MotionArrays or StepMotion messages
            Steps in the order they were taken (the markers' ground grows step by step).

        Returns
        -------
        stamps_ns : ndarray of int64, shape (K,)
            Sim time of each sample of every step [ns], step after step.
        blocks : list of (topic, ndarray of uint8, shape (K, L))
            /joint_states and /tf, one serialised message per sample and row (none if K = 0).
        markers : list of (topic, log_time_ns, bytes)
            /terrain/markers at each step's start.

        """
        ms = [m if isinstance(m, MotionArrays) else motion_arrays(m) for m in motions]
        stamps, pos, vel, eff, base = (
            np.concatenate([getattr(m, f) for m in ms])
            for f in ("sample_stamps_ns", "position", "velocity", "effort", "base_pose")
        )
        k = stamps.size
        blocks = []
        if k:
            js = self.joint_state.fill_rows(np.hstack([pos, vel, eff]), stamps)
            tf = self.tf.fill_rows(
                robot.moving_transform_array(base, pos, self.lengths).reshape(k, -1), stamps
            )
            blocks = [(JOINT_STATES_TOPIC, js), (TF_TOPIC, tf)]
        markers = []
        for m in ms:
            self.footholds.append(m.stance_foot_xz)
            markers.append((MARKERS_TOPIC, m.stamp_ns, self.markers(m.stamp_ns, m.slope_rad)))
        return stamps, blocks, markers

    def motion_reference(self, m) -> list:
        """
        :meth:`motion` with every message serialised by rosbags' Jazzy typestore (the reference).

        Slow (~3 ms a step): for tests of the templates.
        """
        m = m if isinstance(m, MotionArrays) else motion_arrays(m)
        ts = typestore()
        T = ts.types
        out = []
        transforms = robot.moving_transform_array(m.base_pose, m.position, self.lengths)
        for i, t in enumerate(m.sample_stamps_ns.tolist()):
            js = T["sensor_msgs/msg/JointState"](
                header=_header(ts, t, ""),
                name=list(robot.JOINTS),
                position=m.position[i].copy(),
                velocity=m.velocity[i].copy(),
                effort=m.effort[i].copy(),
            )
            js_cdr = ts.serialize_cdr(js, "sensor_msgs/msg/JointState")
            out.append((JOINT_STATES_TOPIC, t, bytes(js_cdr)))
            trs = [
                robot.Transform(pa, ch, tuple(transforms[i, e, :3]), tuple(transforms[i, e, 3:]))
                for e, (pa, ch) in enumerate(robot.MOVING_EDGES)
            ]
            tf = ts.serialize_cdr(_tf_message(ts, trs, [t] * len(trs)), "tf2_msgs/msg/TFMessage")
            out.append((TF_TOPIC, t, bytes(tf)))
        return out

    def markers(self, t_ns: int, slope_ahead: float | None) -> bytes:
        """
        Encode /terrain/markers: the ground walked so far and the slope ahead.

        /terrain/markers: the ground walked so far (line strip through the footholds) and the
        ground of the step being taken, in frame world. The bytes are those of
        :meth:`markers_reference`, written into a template of the message's fixed layout.
        """
        walked, ahead = robot.terrain_lines(self.footholds, slope_ahead)
        self.footholds = walked.tolist()  # keep the window bounded
        lines = [walked] if ahead is None else [walked, ahead]
        if len(lines) not in self._line_templates:
            try:
                tpl = _LineStripsTemplate(self._marker_array_cdr, len(lines))
            except RuntimeError:  # a layout the template does not know: the serialiser, always
                tpl = None
            self._line_templates[len(lines)] = tpl
        tpl = self._line_templates[len(lines)]
        if tpl is None:
            return self._marker_array_cdr(t_ns, lines)
        return tpl.fill(t_ns, lines)

    def markers_reference(self, t_ns: int, lines) -> bytes:
        """/terrain/markers for the line strips ``lines`` ((N, 2) x, z each), by rosbags."""
        return self._marker_array_cdr(t_ns, lines)

    @staticmethod
    def _marker_array_cdr(t_ns: int, lines) -> bytes:
        ts = typestore()
        T = ts.types

        def marker(ns, mid, pts, rgba, width):
            return T["visualization_msgs/msg/Marker"](
                header=_header(ts, t_ns, robot.WORLD_FRAME),
                ns=ns,
                id=mid,
                type=4,
                action=0,
                pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](0.0, 0.0, 0.0),
                    orientation=T["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0),
                ),
                scale=T["geometry_msgs/msg/Vector3"](width, 0.0, 0.0),
                color=T["std_msgs/msg/ColorRGBA"](*rgba),
                lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
                frame_locked=False,
                points=[T["geometry_msgs/msg/Point"](float(x), 0.0, float(z)) for x, z in pts],
                colors=[],
                texture_resource="",
                texture=T["sensor_msgs/msg/CompressedImage"](
                    header=_header(ts, 0, ""), format="", data=np.zeros(0, dtype=np.uint8)
                ),
                uv_coordinates=[],
                text="",
                mesh_resource="",
                mesh_file=T["visualization_msgs/msg/MeshFile"](
                    filename="", data=np.zeros(0, dtype=np.uint8)
                ),
                mesh_use_embedded_materials=False,
            )

        ms = [
            marker(ns, j, np.asarray(pts, dtype=float).reshape(-1, 2), rgba, width)
            for j, (pts, (ns, rgba, width)) in enumerate(zip(lines, _LINE_STYLES))
        ]
        return bytes(
            ts.serialize_cdr(
                T["visualization_msgs/msg/MarkerArray"](markers=ms),
                "visualization_msgs/msg/MarkerArray",
            )
        )


# the markers' line strips: namespace, colour, width [m]
_LINE_STYLES = (
    ("ground_walked", (0.35, 0.35, 0.35, 1.0), 0.02),
    ("ground_ahead", (0.1, 0.7, 0.2, 1.0), 0.03),
)


class _LineStripsTemplate:
    """
    A MarkerArray of line strips whose stamps and points vary, from one serialisation.

    The array's bytes are fixed segments around each marker's point count and points; a point
    sequence keeps the stream's alignment (24 bytes a point), so the segments do not depend on
    the number of points. Found through sentinel values in a serialisation by ``serialize`` and
    checked against it on construction (RuntimeError if it does not reproduce it); an empty strip
    falls back to ``serialize``.
    """

    _SEC = 0x5EED0200

    def __init__(self, serialize, n_lines: int):
        self.serialize = serialize
        self.n_lines = n_lines
        t_ns = self._SEC * 1_000_000_000
        one = [np.array([[1.0e6 + 0.5 + j, 3.0e6 + 0.25 + j]]) for j in range(n_lines)]
        ref = bytes(serialize(t_ns, one))
        cuts = []  # (count offset, points offset) of each line
        for j, pts in enumerate(one):
            p = _unique(ref, struct.pack("<d", pts[0, 0]))
            if ref[p + 8: p + 24] != struct.pack("<dd", 0.0, pts[0, 1]):
                raise RuntimeError("marker template: point layout not x, y, z")
            two = [np.vstack([q, q]) if i == j else q for i, q in enumerate(one)]
            ref2 = bytes(serialize(t_ns, two))
            one_two = (struct.pack("<I", 1), struct.pack("<I", 2))
            c = next(
                (c for c in (p - 4, p - 8) if (ref[c: c + 4], ref2[c: c + 4]) == one_two), None
            )
            if c is None:
                raise RuntimeError("marker template: point count not found")
            cuts.append((c, p))
        self.segments = []  # between the cuts: before count 0, count-to-points gap 0, ...
        start = 0
        for c, p in cuts:
            self.segments += [ref[start:c], ref[c + 4: p]]
            start = p + 24
        self.segments.append(ref[start:])
        self.stamps = []  # (segment, offset) of each header stamp
        sec = struct.pack("<i", self._SEC)
        for si, seg in enumerate(self.segments):
            i = seg.find(sec)
            while i >= 0:
                self.stamps.append((si, i))
                i = seg.find(sec, i + 1)
        if len(self.stamps) != n_lines:
            raise RuntimeError("marker template: header stamps not found")
        rng = np.random.default_rng(0)
        probe = [rng.normal(size=(3 + j, 2)) for j in range(n_lines)]
        if self.fill(123_456_789_012, probe) != bytes(serialize(123_456_789_012, probe)):
            raise RuntimeError("marker template: does not reproduce the serialiser")

    def fill(self, t_ns: int, lines) -> bytes:
        """Return the MarkerArray of ``lines`` ((N, 2) x, z each) stamped ``t_ns`` [ns]."""
        pts = [np.asarray(q, dtype=float).reshape(-1, 2) for q in lines]
        if len(pts) != self.n_lines or any(q.shape[0] == 0 for q in pts):
            return bytes(self.serialize(t_ns, pts))
        segs = list(self.segments)
        stamp = struct.pack("<iI", int(t_ns) // 1_000_000_000, int(t_ns) % 1_000_000_000)
        for si, off in self.stamps:
            b = bytearray(segs[si])
            b[off: off + 8] = stamp
            segs[si] = bytes(b)
        parts = []
        for j, q in enumerate(pts):
            xyz = np.zeros((q.shape[0], 3), dtype="<f8")
            xyz[:, 0] = q[:, 0]
            xyz[:, 2] = q[:, 1]
            parts += [segs[2 * j], struct.pack("<I", q.shape[0]), segs[2 * j + 1], xyz.tobytes()]
        parts.append(segs[-1])
        return b"".join(parts)


def _unique(data, pattern: bytes) -> int:
    data = bytes(data)
    i = data.find(pattern)
    if i < 0 or data.find(pattern, i + 1) >= 0:
        raise RuntimeError("message template: sentinel not unique")
    return i
