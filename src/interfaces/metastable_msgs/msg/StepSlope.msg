# The ground of one step, published by terrain_node on /terrain/slope for every pre-impact state
# (the same values terrain/slopes_ahead announced for its global_step, bit for bit).

# stamp: the step's (its pre-impact state's sim time); frame_id: world
std_msgs/Header header
uint64 global_step
# true slope gamma of the step [rad], a member of the slope set S, positive uphill in +x
float64 slope
# the slope the policy is told [rad]: the true slope plus lookahead noise, clipped to S's range
float64 lookahead
# the slopes the policy is told for the steps after this one [rad]: empty when terrain_node tells
# one slope per state (lookahead_steps 1, the default); with lookahead_steps 2 one value, the
# lookahead of step global_step + 1 (its own noise draw: the value its own state is told later).
# Recordings made before this field have none (their schema has no such field).
float64[] next_lookahead
