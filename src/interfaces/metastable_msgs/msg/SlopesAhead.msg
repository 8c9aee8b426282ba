# Slopes of coming steps, keyed by global step index: published ahead of the walk by terrain_node on
# /terrain/slopes_ahead (reliable, transient local), so that the simulator and the policy have the
# slope of step g before its pre-impact state exists and the loop needs no terrain round trip.
# slope[i] and lookahead[i] belong to step first_step + i; they are the values terrain_node's
# per-state /terrain/slope and /terrain/lookahead carry for that step, bit for bit.

# stamp: unused (0); frame_id: world
std_msgs/Header header
uint64 first_step
# true slope of each step [rad], positive uphill in +x (the simulator's)
float64[] slope
# the slope the policy is told [rad] (true slope + lookahead noise)
float64[] lookahead
# how many coming slopes the policy is told at each state (terrain_node's lookahead_steps): 1 =
# lookahead[i] at the state of step first_step + i; 2 = also the next step's lookahead (that of
# step first_step + i + 1, announced in this or the next message). 0 in recordings made before
# this field.
uint8 lookahead_steps
