"""The topics of the step loop (names as resolved in the root namespace), their types and QoS."""

from __future__ import annotations

STEP_QOS_DEPTH = 5000

# (topic, type, qos) -- qos "step": reliable, transient local, keep last STEP_QOS_DEPTH;
# "diagnostics": reliable, volatile, keep last 100.
LOOP_TOPICS = (
    ("/biped/pre_impact_state", "sensor_msgs/msg/JointState", "step"),
    ("/terrain/lookahead", "geometry_msgs/msg/Vector3Stamped", "step"),
    ("/terrain/slope", "geometry_msgs/msg/Vector3Stamped", "step"),
    ("/policy/choice", "geometry_msgs/msg/Vector3Stamped", "step"),
    ("/policy/mesh_distance", "geometry_msgs/msg/Vector3Stamped", "step"),
    ("/biped/fall", "diagnostic_msgs/msg/DiagnosticArray", "step"),
    ("/biped/walk_stats", "diagnostic_msgs/msg/DiagnosticArray", "step"),
    ("/clock", "rosgraph_msgs/msg/Clock", "step"),
    ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", "diagnostics"),
)
STATE_TOPIC = "/biped/pre_impact_state"
STATS_TOPIC = "/biped/walk_stats"
RECORDER_STATUS_TOPIC = "/recorder/status"


def qos_profile(kind: str, depth: int = STEP_QOS_DEPTH):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    if kind == "step":
        return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                          history=HistoryPolicy.KEEP_LAST, depth=depth)
    if kind == "diagnostics":
        return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
                          history=HistoryPolicy.KEEP_LAST, depth=100)
    raise ValueError(f"unknown QoS kind {kind!r}")


def message_class(msgtype: str):
    """The Python class of 'pkg/msg/Type'."""
    import importlib
    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)
