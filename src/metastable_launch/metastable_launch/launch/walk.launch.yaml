# The closed loop of metastable as a ROS 2 launch description (YAML launch format).
#
#   ros2 launch metastable_launch walk.launch.yaml                       # the shipped defaults
#   ros2 launch metastable_launch walk.launch.yaml params_file:=runs/<run>/params.yaml
#
# A two-step table (format version 2) needs terrain_node's lookahead_steps 2: run it from the
# params.yaml of `metastable-walk --policy policies/two_step.npz` (the runner sets it for a
# version-2 table), or a params file of your own with `lookahead_steps: 2` under terrain_node and
# the table's `policy_path` under switching_policy_node (docs/ros.md, "Two-step lookahead").
#
# metastable-walk reads this same file to know which processes to start (package, executable,
# name, arguments, parameters, remappings; metastable_launch.launch_file), and adds what only a
# runner has: the run's params.yaml, its trust folder, the recording's custom data and the order
# in which it stops the nodes (docs/ros.md). Every node runs in the run's namespace; the global
# topics (/clock, /diagnostics, /tf, /tf_static) are remapped into it so that runs sharing a
# ROS_DOMAIN_ID cannot exchange a message. The namespace must not be the root here.
launch:
- arg: {name: namespace, default: /walk, description: "namespace of the run's nodes and topics"}
- arg:
    name: params_file
    default: $(find-pkg-share metastable_launch)/config/walk_params.yaml
    description: parameters of every node (metastable-walk writes one per run, RUN/params.yaml)
- arg: {name: bag, default: walk_bag, description: rosbag2 (MCAP) folder to record to; must not exist}
- arg: {name: executor, default: events, description: "rclpy executor of the loop nodes: events or single"}

- node:
    pkg: metastable_launch
    exec: metastable-record
    name: metastable_recorder
    namespace: $(var namespace)
    args: $(var bag) --namespace $(var namespace)

- node:
    pkg: switching_policy_node
    exec: switching_policy_node
    name: switching_policy_node
    namespace: $(var namespace)
    args: --executor $(var executor)
    param: [{from: $(var params_file)}]
    remap: &global_remaps
    - {from: /clock, to: $(var namespace)/clock}
    - {from: /diagnostics, to: $(var namespace)/diagnostics}
    - {from: /tf, to: $(var namespace)/tf}
    - {from: /tf_static, to: $(var namespace)/tf_static}

- node:
    pkg: terrain_node
    exec: terrain_node
    name: terrain_node
    namespace: $(var namespace)
    args: --executor $(var executor)
    param: [{from: $(var params_file)}]
    remap: *global_remaps

- node:
    pkg: biped_sim_node
    exec: biped_sim_node
    name: biped_sim_node
    namespace: $(var namespace)
    args: --executor $(var executor)
    param: [{from: $(var params_file)}]
    remap: *global_remaps
