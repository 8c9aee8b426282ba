# The swing phase of one step of the five-link biped, sampled in sim time. Published once per step
# by biped_sim_node on /biped/motion; the recorder (and `metastable replay`) turn it into
# /joint_states, /tf and /terrain/markers. Arrays are row-major, one row per sample.

# stamp: sim time of the pre-impact state the step starts from (the step's join key, the same
# stamp as its /biped/pre_impact_state); frame_id: the frame of the poses below (odom).
std_msgs/Header header

# step identity
uint64 global_step
uint32 walk
uint32 walk_step
# leg on the ground during this swing phase: left (even walk_step) or right (odd)
string stance_leg
# true slope of this step [rad], positive uphill in +x
float64 slope
# controller applied (1 or 2)
uint8 controller
# the step failed (the samples end at the failure)
bool fell
# stance foot in frame_id [m] (y = 0: the sagittal plane is x-z)
geometry_msgs/Point stance_foot

# the URDF's revolute joints, the column order of position, velocity and effort
string[] joint_names
# offset of each sample from header.stamp [ns]
int64[] sample_offset_ns
# joint positions [rad], velocities [rad/s], applied torques [N m]: samples x joints
float64[] position
float64[] velocity
float64[] effort
# planar pose of base_link in frame_id, samples x 3: x [m], z [m], torso angle about -y [rad]
float64[] base_pose
# its rate, samples x 3 [m/s, m/s, rad/s]
float64[] base_rate
