"""Names and QoS of the step loop's topics, the one definition the three nodes share.

Names are relative (resolved in the run's namespace, see metastable_launch.topics) except the
conventional absolute /clock and /diagnostics. Types, units and fields: docs/ros.md.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

STATE_TOPIC = "biped/pre_impact_state"
STEP_INFO_TOPIC = "biped/step_info"
SLOPE_TOPIC = "terrain/slope"
LOOKAHEAD_TOPIC = "terrain/lookahead"
CHOICE_TOPIC = "policy/choice"
DISTANCE_TOPIC = "policy/mesh_distance"
FALL_TOPIC = "biped/fall"
STATS_TOPIC = "biped/walk_stats"
SLOPES_AHEAD_TOPIC = "terrain/slopes_ahead"
MOTION_TOPIC = "biped/motion"
ROBOT_DESCRIPTION_TOPIC = "robot_description"
CLOCK_TOPIC = "/clock"
DIAGNOSTICS_TOPIC = "/diagnostics"

# header.frame_id of the step-loop messages (real frames of metastable.robot; the step itself is
# identified by the header stamp and named on STEP_INFO_TOPIC)
ROBOT_FRAME = "base_link"
GROUND_FRAME = "world"


def step_qos(depth: int) -> QoSProfile:
    """QoS of the step loop: reliable, transient-local (late matches still get every sample), deep keep-last."""
    return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                      history=HistoryPolicy.KEEP_LAST, depth=depth)


def latched_qos() -> QoSProfile:
    """QoS of /robot_description: reliable, transient local, keep last 1 (as robot_state_publisher)."""
    return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                      history=HistoryPolicy.KEEP_LAST, depth=1)
