# Scenarios for the tests: every default must be valid, and every section must parse.
Defaults: {}

OneOfEverything:
  random_seed: 7
  plant_config:
    time_step: 0.001
    discrete_contact_approximation: sap
    contact_model: hydroelastic_with_fallback
    sap_near_rigid_threshold: 0.0
  simulator_config:
    target_realtime_rate: 0.0
    publish_every_time_step: false
  visualization:
    lcm_bus: ""
    publish_period: 0.03125
    enable_meshcat_creation: false
  regions:
    width_mm: 0.5
    n: 3
    edges_mm: [-0.3, 0.3]
  arm:
    base_xyz: [-0.3, 0.0, -0.1]
  gripper:
    grasp_offset: 0.06
  pad:
    force_stiffness: [2000.0, 2000.0, 5000.0]
    mass: 0.002
  ffc:
    model: strip
    links: 4
    friction: 0.3
  socket:
    clearance: 0.0005
    chamfer: 0.00015
    compliance: rigid
  motion:
    insert_speed: 0.004
  sensor:
    sample_rate: 45.0
    gain: [200.0, 200.0, 200.0]
    wavelength: 0.004
    gap: 0.001
    x0: 0.0
    y0: 0.0
    chip_position: [0.0, 0.0]
    min_gap_fraction: 0.1
    offset: [0.0, 0.0, 0.0]
    noise_std: [1.0, 1.0, 1.0]
    lsb: 1.0
    saturation: 32767.0
    drift: [0.0, 0.0, 0.0]
    latency: 0.0
    zero_samples: 8
    max_samples: 2000
    randomization:
      enabled: true
      gain_scale_range: [0.9, 1.1]
      channel_gain_scale_range: [0.97, 1.03]
      noise_scale_range: [0.8, 1.25]
      friction_scale_range: [0.8, 1.2]
      pad_stiffness_scale_range: [0.9, 1.1]
      ffc_stiffness_scale_range: [0.8, 1.2]
      yaw_deg_range: [-0.3, 0.3]
      pitch_deg_range: [-0.5, 0.5]
      speed_scale_range: [0.99, 1.01]
      depth_scale_range: [0.98, 1.02]
    surrogate:
      insert_speed: 0.0025
      approach_height: 0.0028
      insert_depth: 0.0009
      step_height: 0.0005
      step_distance: 0.001
      step_width: 0.00003
      step_stiffness_ratio: 1.0
      insert_contact_depth: 0.00025
      insert_stiffness_ratio: 0.5
      insert_peak_travel: 0.00025
      insert_hold_fraction: 0.6
      tilt: 0.0
      axial_ratio: 1.0
      lateral_fraction: 0.1
      lateral_fraction_slope: 0.0
      step_lateral_fraction: 0.0
      insert_lateral_bias: 0.0
      insert_lateral_slope: 0.0
      normal_lever: 0.001
      height_jitter: 0.0001
  perception:
    length: 66
    normalize: false
    poll_period: 0.01
  memory:
    enabled: true
    gamma_target: 0.999
    max_iterations: 10
    alpha: 0.0
    boundary: drop
  study:
    trials: 4
    workers: 1
    offset_margin_mm: 1.5
    offset_range_mm: [-1.75, 1.75]
    out_dir: results/study
    bank_neighbors: 5
  hardware:
    arm_host: 127.0.0.1
    arm_port: 30010
    read_timeout: 1.0
    sensor_device: /tmp/ffc-twin-tactile
    sensor_baud: 115200
    allow_remote: false
    motion_timeout: 10.0
    stall_timeout: 0.5
    max_bad_lines: 0
    update_period: 0.005
    target_realtime_rate: 1.0
    workspace_min: [-0.004, -0.003, -0.003]
    workspace_max: [0.004, 0.003, 0.02]
    joint_lower: [-3.0, -3.0, -3.0, -3.0, -3.0, -3.0]
    joint_upper: [3.0, 3.0, 3.0, 3.0, 3.0, 3.0]
    max_action_regions: 3
    counts_per_newton: [100.0, 100.0, 100.0]
    max_force: 15.0
    home_pose: [0.0, 0.0, 0.002, 3.141592653589793, 0.0, 0.0]
    emulator_backend: replay
    emulator_data_dir: ""
    emulator_offset_mm: 0.0
    emulator_sample_rate: 0.0
    emulator_speed: 1.0
    fault: ""
    fault_stroke: 1
    log_file: ""
