# Default parameters of walk.launch.yaml: what metastable-walk gives the nodes with its default
# arguments on N(0, 1) deg terrain and the default model (runner.launch_default_params; a test
# keeps the two equal: regenerate with runner.write_launch_defaults()). policy_path '' =
# $METASTABLE_POLICY or ./policies/default.npz. model_config_json '' = the default model: give
# the one the table was built for (metastable-walk --model-config table does) or use a run's
# params.yaml. speculate_policy_path '' = the simulator guesses from its counts only; set it to
# the policy's table to guess from that where the counts are unsure, as metastable-walk does
# (it passes the walk's own table).
/**/biped_sim_node:
  ros__parameters:
    expected_state_subscribers: 2
    gait_controller: 1
    gait_slope_deg: 0.0
    live_viewer: false
    max_falls: 100
    max_steps: 1000
    model_config_json: ''
    motion_rate_hz: 100.0
    qos_depth: 5000
    real_time_factor: 0.0
    reset_on_fall: true
    slopes_ahead: true
    speculate: true
    speculate_policy_path: ''
    start_timeout_s: 60.0
/**/switching_policy_node:
  ros__parameters:
    far_factor: 1.0
    policy_path: ''
    qos_depth: 5000
    slopes_ahead: true
/**/terrain_node:
  ros__parameters:
    ahead_steps: 512
    discretisation: pdf
    echo_states: false
    lookahead_noise_deg: 0.0
    lookahead_steps: 1
    mean_deg: 0.0
    qos_depth: 5000
    seed: 0
    sigma_deg: 1.0
    slope_file: ''
