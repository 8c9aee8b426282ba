# The controller for one step, published by switching_policy_node on /policy/choice.

# stamp: the step's (its pre-impact state's sim time); frame_id: base_link
std_msgs/Header header
uint64 global_step
# controller zeta to apply: 1 or 2
uint8 controller
# index of the nearest mesh state of the policy table
uint32 mesh_index
# index into the slope set S of the lookahead the table was read at
uint8 slope_index
# squared weighted distance to the nearest mesh state (paper eq. 15; units of the table's d_max)
float64 mesh_distance
# mesh_distance > far_factor * d_max: the state is outside the mesh's resolution
bool far
# decision latency [s]: from the later of the state and its lookahead received to the choice
# ready to publish
float64 decision_latency
# index into S of the next step's lookahead the table was read at (a two-step table, format
# version 2); -1 for a one-step table, which reads one slope. Absent in older recordings.
int16 next_slope_index
