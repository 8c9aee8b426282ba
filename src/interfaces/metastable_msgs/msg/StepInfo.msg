# Identity of a step of the walk, published by biped_sim_node on /biped/step_info just before the
# step's pre-impact state. Every message of the step (state, slopes, choice, mesh distance, fall,
# motion) carries the same header stamp: the stamp is the join key, this message names the step.

# stamp: sim time of the step's pre-impact state; frame_id: odom
std_msgs/Header header
# index of the pre-impact state over the whole run, across walks (0, 1, 2, ...)
uint64 global_step
# walk (0 = the first; a new walk starts after each fall)
uint32 walk
# index of the state within its walk
uint32 walk_step
