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
at
``motion_rate_hz`` of sim time): a few kilobytes instead of ~60 JointState and ~60 TFMessage
publishes per step, which would cost the loop ~9 ms a step through rclpy. The recorder turns each
into the standard viewer topics, like robot_state_publisher would, with the kinematics read from
/robot_description (the URDF of :func:`metastable.robot.urdf_xml`), and ``metastable replay``
publishes them live. Every sample becomes one sensor_msgs/JointState and one tf2_msgs/TFMessage
stamped with the sample's sim time.

Encoding: the messages of a run have a fixed layout (fixed frame and joint names), so each is
serialised once with rosbags' Jazzy typestore as a template and the samples' numbers are written
into copies of it at their offsets, vectorised over the step (rosbags' own serialiser would cost
~3 ms a step in Python).
"""

from __future__ import annotations

import struct

import numpy as np

from metastable.viewer import robot
from metastable.online import names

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


class _Template:
    """A serialised message whose numbers sit at fixed offsets, found through sentinel values."""

    def __init__(self, data: bytes, float_sentinels: list, time_sentinels: list):
        self.data = np.frombuffer(data, dtype=np.uint8)
        self.float_offsets = [self._find(struct.pack("<d", v)) for v in float_sentinels]
        self.time_offsets = [self._find(struct.pack("<i", s)) for s in time_sentinels]

    def _find(self, pattern: bytes) -> int:
        raw = self.data.tobytes()
        i = raw.find(pattern)
        if i < 0 or raw.find(pattern, i + 1) >= 0:
            raise RuntimeError("message template: sentinel not unique")
        return i

    def fill(self, floats: np.ndarray, stamps_ns: np.ndarray) -> list:
        """``floats`` (K, n_float) and ``stamps_ns`` (K, n_time) into K serialised messages."""
        k = floats.shape[0]
        buf = np.tile(self.data, (k, 1))
        f = np.ascontiguousarray(floats, dtype="<f8").view(np.uint8).reshape(k, -1, 8)
        for j, off in enumerate(self.float_offsets):
            buf[:, off: off + 8] = f[:, j]
        st = np.asarray(stamps_ns, dtype=np.int64).reshape(k, -1)
        sec = (st // 1_000_000_000).astype("<i4").view(np.uint8).reshape(k, -1, 4)
        nsec = (st % 1_000_000_000).astype("<u4").view(np.uint8).reshape(k, -1, 4)
        for j, off in enumerate(self.time_offsets):
            buf[:, off: off + 4] = sec[:, j]
            buf[:, off + 4: off + 8] = nsec[:, j]
        return [row.tobytes() for row in buf]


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

    def static_tf(self, stamp_ns: int = 0) -> bytes:
        """/tf_static: world -> odom and the fixed shin -> sole joints."""
        ts = typestore()
        trs = robot.static_transforms(self.lengths)
        return ts.serialize_cdr(
            _tf_message(ts, trs, [stamp_ns] * len(trs)), "tf2_msgs/msg/TFMessage"
        )

    def motion(self, m) -> list:
        """(topic, log_time_ns, bytes) for one StepMotion ``m`` (rclpy or rosbags message)."""
        t0 = int(m.header.stamp.sec) * 1_000_000_000 + int(m.header.stamp.nanosec)
        offs = np.asarray(m.sample_offset_ns, dtype=np.int64)
        k = offs.size
        out = []
        if k:
            n = len(robot.JOINTS)
            stamps = t0 + offs
            pos = np.asarray(m.position, dtype=float).reshape(k, n)
            vel = np.asarray(m.velocity, dtype=float).reshape(k, n)
            eff = np.asarray(m.effort, dtype=float).reshape(k, n)
            base = np.asarray(m.base_pose, dtype=float).reshape(k, 3)
            js = self.joint_state.fill(np.hstack([pos, vel, eff]), stamps[:, None])
            tf = self.tf.fill(
                robot.moving_transform_array(base, pos, self.lengths).reshape(k, -1),
                np.repeat(stamps[:, None], self.n_tf, axis=1),
            )
            for i in range(k):
                out.append((JOINT_STATES_TOPIC, int(stamps[i]), js[i]))
                out.append((TF_TOPIC, int(stamps[i]), tf[i]))
        foot = (float(m.stance_foot.x), float(m.stance_foot.z))
        self.footholds.append(foot)
        out.append((MARKERS_TOPIC, t0, self.markers(t0, float(m.slope))))
        return out

    def markers(self, t_ns: int, slope_ahead: float | None) -> bytes:
        """
        Encode /terrain/markers: the ground walked so far and the slope ahead.

        /terrain/markers: the ground walked so far (line strip through the footholds) and the
        ground of the step being taken, in frame world.
        """
        ts = typestore()
        T = ts.types
        walked, ahead = robot.terrain_lines(self.footholds, slope_ahead)
        self.footholds = [tuple(p) for p in walked]  # keep the window bounded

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

        ms = [marker("ground_walked", 0, walked, (0.35, 0.35, 0.35, 1.0), 0.02)]
        if ahead is not None:
            ms.append(marker("ground_ahead", 1, ahead, (0.1, 0.7, 0.2, 1.0), 0.03))
        return ts.serialize_cdr(
            T["visualization_msgs/msg/MarkerArray"](markers=ms),
            "visualization_msgs/msg/MarkerArray",
        )
