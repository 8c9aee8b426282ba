# The pre-impact state of one step, published by biped_sim_node on /biped/pre_impact_state. It
# names the step too: every other message of the step (slope, choice, fall, motion) carries the
# same header stamp, the join key, and its global_step.

# stamp: sim time of the pre-impact state; frame_id: base_link
std_msgs/Header header
# index of the state over the whole run, across walks (0, 1, 2, ...)
uint64 global_step
# walk (0 = the first; a new walk starts after each fall)
uint32 walk
# index of the state within its walk
uint32 walk_step
# q1..q5 [rad]: stance hip, swing hip (femur relative to torso), stance knee, swing knee (tibia
# relative to femur), torso (absolute angle from the upward vertical, counter-clockwise)
float64[5] position
# dq1..dq5 [rad/s]
float64[5] velocity
