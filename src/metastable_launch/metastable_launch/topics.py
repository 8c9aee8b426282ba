"""The topics of the step loop, their types and QoS, resolved in a run's namespace.

The nodes use relative names (``biped/pre_impact_state`` ...) plus the conventional absolute
``/clock`` and ``/diagnostics``. ``metastable-walk`` starts every node of a run in its own
namespace (default ``/walk_<pid>``) and remaps ``/clock`` and ``/diagnostics`` into it, so two runs
that happen to share a ROS_DOMAIN_ID still cannot exchange a single message.
"""

from __future__ import annotations

from metastable_node_common import loop

STEP_QOS_DEPTH = 5000

# (name relative to the run namespace, type, qos) -- qos "step": reliable, transient local, keep
# last STEP_QOS_DEPTH; "diagnostics": reliable, volatile, keep last 100; "latched": reliable,
# transient local, keep last 1 (/robot_description).
LOOP = (
    (loop.STEP_INFO_TOPIC, "metastable_msgs/msg/StepInfo", "step"),
    (loop.STATE_TOPIC, "sensor_msgs/msg/JointState", "step"),
    (loop.LOOKAHEAD_TOPIC, "geometry_msgs/msg/Vector3Stamped", "step"),
    (loop.SLOPE_TOPIC, "geometry_msgs/msg/Vector3Stamped", "step"),
    (loop.CHOICE_TOPIC, "geometry_msgs/msg/Vector3Stamped", "step"),
    (loop.DISTANCE_TOPIC, "geometry_msgs/msg/Vector3Stamped", "step"),
    (loop.FALL_TOPIC, "diagnostic_msgs/msg/DiagnosticArray", "step"),
    (loop.STATS_TOPIC, "diagnostic_msgs/msg/DiagnosticArray", "step"),
    (loop.SLOPES_AHEAD_TOPIC, "metastable_msgs/msg/SlopesAhead", "step"),
    (loop.MOTION_TOPIC, "metastable_msgs/msg/StepMotion", "step"),
    (loop.ROBOT_DESCRIPTION_TOPIC, "std_msgs/msg/String", "latched"),
    (loop.CLOCK_TOPIC.lstrip("/"), "rosgraph_msgs/msg/Clock", "step"),
    (loop.DIAGNOSTICS_TOPIC.lstrip("/"), "diagnostic_msgs/msg/DiagnosticArray", "diagnostics"),
)
GLOBAL_NAMES = (loop.CLOCK_TOPIC.lstrip("/"), loop.DIAGNOSTICS_TOPIC.lstrip("/"), "tf", "tf_static")  # absolute (/clock, /diagnostics) in the nodes' code
RECORDER_STATUS = "recorder/status"


def validate_namespace(ns: str) -> str:
    """'' (root) or '/a/b' with ROS name characters; returns it without a trailing slash."""
    ns = (ns or "").rstrip("/")
    if ns and not ns.startswith("/"):
        ns = "/" + ns
    for part in ns.split("/")[1:]:
        if not part or not (part[0].isalpha() or part[0] == "_") or not all(c.isalnum() or c == "_" for c in part):
            raise ValueError(f"invalid ROS namespace {ns!r}")
    return ns


def resolve(name: str, namespace: str = "") -> str:
    return f"{validate_namespace(namespace)}/{name}"


def recorded_name(topic: str, namespace: str = "") -> str:
    """The stable name a topic of the run in ``namespace`` is recorded under (the root-namespace
    name: ``/walk_4711/biped/fall`` -> ``/biped/fall``), so that saved viewer layouts keep working."""
    ns = validate_namespace(namespace)
    if ns and topic.startswith(ns + "/"):
        return topic[len(ns):]
    return topic


def loop_topics(namespace: str = "") -> tuple:
    """(absolute topic, type, qos kind) of every loop topic in ``namespace``."""
    return tuple((resolve(n, namespace), t, k) for n, t, k in LOOP)


def ros_remap_args(namespace: str) -> list:
    """ROS arguments that put a node into ``namespace`` with /clock and /diagnostics inside it."""
    ns = validate_namespace(namespace)
    if not ns:
        return []
    args = ["-r", f"__ns:={ns}"]
    for n in GLOBAL_NAMES:
        args += ["-r", f"/{n}:={ns}/{n}"]
    return args


def qos_profile(kind: str, depth: int = STEP_QOS_DEPTH):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    if kind == "step":
        return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                          history=HistoryPolicy.KEEP_LAST, depth=depth)
    if kind == "diagnostics":
        return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
                          history=HistoryPolicy.KEEP_LAST, depth=100)
    if kind == "latched":
        return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                          history=HistoryPolicy.KEEP_LAST, depth=1)
    raise ValueError(f"unknown QoS kind {kind!r}")


def message_class(msgtype: str):
    """The Python class of 'pkg/msg/Type'."""
    import importlib
    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


# root-namespace names (nodes started by hand, tests)
LOOP_TOPICS = loop_topics("")
STATE_TOPIC = resolve(loop.STATE_TOPIC)
STATS_TOPIC = resolve(loop.STATS_TOPIC)
RECORDER_STATUS_TOPIC = resolve(RECORDER_STATUS)
