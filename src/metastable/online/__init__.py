"""Pure-Python cores of the online (ROS 2) stack: terrain stream, simulator session, policy agent.

One module per node's core: :mod:`.terrain_stream` (``terrain_node``), :mod:`.session`
(``biped_sim_node``), :mod:`.agent` (``switching_policy_node``), :mod:`.closed_loop` (all three in
one process); :mod:`.names` holds the topic, QoS, frame and joint names the whole stack uses and
:mod:`.common` the checks of what crosses a process boundary. Every public name is exported here.

The three node packages (``terrain_node``, ``biped_sim_node``, ``switching_policy_node``) are
thin adapters over these classes; :func:`closed_loop_walk` runs the same loop in one process and
is the reference the ROS integration test compares against (same seeds give the same per-step
states, slopes and choices, bit for bit). Nothing here imports rclpy.

Step protocol (one decision per pre-impact state)
-------------------------------------------------
Every pre-impact state the simulator produces gets a *global step index* ``g`` (0, 1, 2, ...
over the whole run, across walks) and a sim time ``t_ns`` (integer nanoseconds, strictly
increasing). For the state of index ``g``:

1. the terrain gives the true slope of the coming step ``slope(g)`` and the lookahead the policy
   sees ``lookahead(g)`` (equal unless ``lookahead_noise_deg > 0``);
2. the policy chooses the controller from the state and the lookahead;
3. the simulator applies the step map with that controller on the true slope; the result is the
   state ``g + 1`` (or a fall, after which a new walk starts from the initial state, also with
   index ``g + 1``, if the session resets on falls).

The slope of step ``g`` depends only on the seed and ``g`` (random access into a seeded stream),
never on arrival order or timing.
"""

from metastable.online.agent import Decision, PolicyAgent, default_policy_candidates, default_policy_path
from metastable.online.closed_loop import WalkLog, closed_loop_walk
from metastable.online.common import (CONTROLLERS, format_step_id, join_ns, parse_step_id, slope_deg_to_rad,
                     split_ns, state_from_joint_arrays, validate_controller, validate_slope_rad,
                     validate_state)
from metastable.online.names import JOINT_NAMES, NUM_JOINTS, STATE_DIM
from metastable.online.session import (PreImpact, SimulatorSession, StepOutcome, WalkStats, gait_initial_state,
                      sim_time_increment_ns)
from metastable.online.terrain_stream import (LOOKAHEAD_STEPS, MAX_STEP_INDEX, StepIndexGuard, TerrainExhausted, TerrainSample,
                             TerrainStream, check_lookahead_steps, load_slope_file)

__all__ = [
    "CONTROLLERS", "Decision", "JOINT_NAMES", "LOOKAHEAD_STEPS", "MAX_STEP_INDEX", "NUM_JOINTS", "PolicyAgent",
    "PreImpact", "STATE_DIM", "SimulatorSession", "StepIndexGuard", "StepOutcome",
    "TerrainExhausted", "TerrainSample", "TerrainStream", "WalkLog", "WalkStats",
    "check_lookahead_steps", "closed_loop_walk", "default_policy_candidates", "default_policy_path", "format_step_id",
    "gait_initial_state", "join_ns", "load_slope_file", "parse_step_id", "sim_time_increment_ns",
    "slope_deg_to_rad", "split_ns", "state_from_joint_arrays", "validate_controller",
    "validate_slope_rad", "validate_state",
]
