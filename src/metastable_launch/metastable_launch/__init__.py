"""metastable_launch: runner (metastable-walk) and MCAP recorder (metastable-record) of the ROS 2 stack."""
