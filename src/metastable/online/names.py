"""Names of the online stack, defined once: topics, their types and QoS, frames, joint names.

Everything that names a topic uses this module: the nodes (``metastable_node_common.loop`` turns
the QoS specs below into rclpy profiles), the runner, the recorder, ``metastable replay`` and the
reader of recordings (:mod:`metastable.io.recording`). No rclpy here: the library must import
without ROS.

Topic names are relative to the run's namespace (a node started by hand resolves them in the
root namespace), except the conventional absolute ``/clock``, ``/diagnostics``, ``/tf`` and
``/tf_static``. Recordings keep every topic under its root-namespace name (:func:`recorded`),
whatever namespace isolated the live run. Types, units and fields: docs/ros.md.
"""

from __future__ import annotations

import dataclasses

from metastable.viewer.robot import BASE_FRAME, JOINTS as URDF_JOINTS, ODOM_FRAME, WORLD_FRAME  # noqa: F401

STATE_DIM = 10
"""Length of a pre-impact state x = [q1..q5, dq1..dq5] (rad, rad/s)."""
NUM_JOINTS = 5
JOINT_NAMES = ("q1_stance_hip", "q2_swing_hip", "q3_stance_knee", "q4_swing_knee", "q5_torso")
"""Names of the five generalised coordinates on ``biped/pre_impact_state`` (q5 is the torso's
absolute angle). The URDF's joint names (on /joint_states) are :data:`URDF_JOINTS`, defined with the
URDF in :mod:`metastable.viewer.robot`."""

# -- the step loop ------------------------------------------------------------------------------
STATE = "biped/pre_impact_state"      # metastable_msgs/StepState: the state and its step indices
SLOPE = "terrain/slope"               # metastable_msgs/StepSlope: true slope and lookahead
SLOPES_AHEAD = "terrain/slopes_ahead"  # metastable_msgs/SlopesAhead: by step index, ahead
CHOICE = "policy/choice"              # metastable_msgs/PolicyChoice: controller, mesh, latency
PROGRESS = "biped/progress"           # metastable_msgs/StepInfo: the simulator's step, now and then
# topics of recordings made before the step loop had its own messages (still read, never written)
STEP_INFO = "biped/step_info"         # metastable_msgs/StepInfo beside a sensor_msgs/JointState
LOOKAHEAD = "terrain/lookahead"       # geometry_msgs/Vector3Stamped, x = lookahead
DISTANCE = "policy/mesh_distance"     # geometry_msgs/Vector3Stamped, x/y/z = distance/far/latency
FALL = "biped/fall"
STATS = "biped/walk_stats"
MOTION = "biped/motion"
ROBOT_DESCRIPTION = "robot_description"
CLOCK = "/clock"
DIAGNOSTICS = "/diagnostics"
RECORDER_STATUS = "recorder/status"

# -- viewer topics (written by the recorder from biped/motion; live with live_viewer) ----------
JOINT_STATES = "joint_states"
TF = "/tf"
TF_STATIC = "/tf_static"
MARKERS = "terrain/markers"

GLOBAL = (CLOCK, DIAGNOSTICS, TF, TF_STATIC)
"""Absolute names in the nodes' code; the runner remaps them into the run's namespace."""

# header.frame_id of the step-loop messages: real frames of the URDF (metastable.viewer.robot); a step is
# identified by its header stamp and named on STEP_INFO
ROBOT_FRAME = BASE_FRAME
GROUND_FRAME = WORLD_FRAME



# -- QoS --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class QosSpec:
    """A QoS profile without rclpy: reliability, durability and keep-last depth.

    Attributes
    ----------
    reliability : str
        ``"reliable"`` or ``"best_effort"``.
    durability : str
        ``"transient_local"`` (late subscribers get the history) or ``"volatile"``.
    depth : int or None
        Keep-last history depth; None = the run's step depth (``qos_depth`` parameter,
        :data:`STEP_QOS_DEPTH` by default); 0 = keep all.
    """

    reliability: str
    durability: str
    depth: int | None

    @property
    def keep_all(self) -> bool:
        """Whether the history keeps every message (depth 0) instead of the last ``depth``."""
        return self.depth == 0

    def resolved_depth(self, step_depth: int) -> int:
        """The keep-last depth, with ``step_depth`` for the step profile."""
        return int(step_depth if self.depth is None else self.depth)


STEP_QOS_DEPTH = 5000
QOS = {
    "step": QosSpec("reliable", "transient_local", None),      # the step loop: late matches get all
    "latched": QosSpec("reliable", "transient_local", 1),      # /robot_description, /tf_static
    "diagnostics": QosSpec("reliable", "volatile", 100),       # /diagnostics, recorder/status
    "volatile": QosSpec("reliable", "volatile", 1000),         # live /joint_states, /tf
    "replay": QosSpec("reliable", "volatile", 0),              # metastable replay: keep all
}
"""QoS kinds by name; every publisher and subscription of the stack uses one of these."""


@dataclasses.dataclass(frozen=True)
class Topic:
    """A topic of the stack: name (relative or absolute), ROS type, QoS kind (:data:`QOS`)."""

    name: str
    msgtype: str
    qos: str

    @property
    def recorded(self) -> str:
        """The name a recording keeps it under (root namespace, leading slash)."""
        return recorded(self.name)


LOOP_TOPICS = (
    Topic(STATE, "metastable_msgs/msg/StepState", "step"),
    Topic(SLOPE, "metastable_msgs/msg/StepSlope", "step"),
    Topic(CHOICE, "metastable_msgs/msg/PolicyChoice", "step"),
    Topic(FALL, "diagnostic_msgs/msg/DiagnosticArray", "step"),
    Topic(STATS, "diagnostic_msgs/msg/DiagnosticArray", "step"),
    Topic(SLOPES_AHEAD, "metastable_msgs/msg/SlopesAhead", "step"),
    Topic(PROGRESS, "metastable_msgs/msg/StepInfo", "step"),
    Topic(MOTION, "metastable_msgs/msg/StepMotion", "step"),
    Topic(ROBOT_DESCRIPTION, "std_msgs/msg/String", "latched"),
    Topic(CLOCK, "rosgraph_msgs/msg/Clock", "step"),
    Topic(DIAGNOSTICS, "diagnostic_msgs/msg/DiagnosticArray", "diagnostics"),
)
"""Every topic of a run the recorder subscribes to."""

VIEWER_TOPICS = (
    Topic(JOINT_STATES, "sensor_msgs/msg/JointState", "volatile"),
    Topic(TF, "tf2_msgs/msg/TFMessage", "volatile"),
    Topic(TF_STATIC, "tf2_msgs/msg/TFMessage", "latched"),
    Topic(MARKERS, "visualization_msgs/msg/MarkerArray", "step"),
)
"""What a ROS viewer needs; the recorder writes them from biped/motion and robot_description."""

FOREIGN_PREFIX = "/_foreign"
"""Recordings keep messages of publishers that are not the run's own on ``/_foreign<topic>``."""


def recorded(name: str) -> str:
    """Root-namespace name of a topic with a leading slash (``biped/fall`` -> ``/biped/fall``)."""
    return "/" + name.lstrip("/")
