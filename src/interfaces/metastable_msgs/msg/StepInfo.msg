# Identity of a step of the walk. biped_sim_node publishes it on /biped/progress for the first
# state, every progress_every_steps states and for a state whose slope is not announced yet: the
# terrain tops up /terrain/slopes_ahead from it. (Recordings made before metastable_msgs/StepState
# carry it on /biped/step_info, just before each pre-impact state.) Every message of a step (state,
# slopes, choice, fall, motion) carries the same header stamp: the stamp is the join key, this
# message names the step.

# stamp: sim time of the step's pre-impact state; frame_id: base_link (older recordings: odom)
std_msgs/Header header
# index of the pre-impact state over the whole run, across walks (0, 1, 2, ...)
uint64 global_step
# walk (0 = the first; a new walk starts after each fall)
uint32 walk
# index of the state within its walk
uint32 walk_step
