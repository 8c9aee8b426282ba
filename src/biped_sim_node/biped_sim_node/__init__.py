"""biped_sim_node: the full-model step map of the five-link biped as a ROS 2 node (adapter over metastable.online)."""
