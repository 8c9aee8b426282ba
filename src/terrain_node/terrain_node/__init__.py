"""terrain_node: per-step slopes for the metastable ROS 2 stack (adapter over metastable.online)."""
