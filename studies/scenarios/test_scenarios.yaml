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
    model_url: package://ffc_twin_models/arm/arm6.urdf
    base_xyz: [-0.3, 0.0, -0.1]
    kp: [20000.0, 20000.0, 10000.0, 2000.0, 2000.0, 1000.0]
    kd: [400.0, 400.0, 200.0, 40.0, 40.0, 20.0]
    ik_position_tolerance: 1.0e-7
    ik_orientation_tolerance: 1.0e-6
    max_lateral_mm: 6.0
    tracking_tolerance: 1.0e-4
  gripper:
    grasp_offset: 0.06
    mass: 0.35
  pad:
    force_stiffness: [2000.0, 2000.0, 5000.0]
    force_damping: [5.0, 5.0, 10.0]
    torque_stiffness: [0.5, 0.5, 0.5]
    torque_damping: [0.002, 0.002, 0.002]
    mass: 0.02
    inertia: 2.0e-6
    size: [0.018, 0.01, 0.001]
  ffc:
    pins: 15
    pitch: 0.001
    width: 0.016
    thickness: 0.0003
    free_length: 0.008
    tip_length: 0.003
    model: strip
    links: 4
    bending_stiffness: 0.05
    bending_damping: 0.0001
    joint_inertia: 1.0e-7
    density: 1400.0
    hydroelastic_modulus: 1.0e+9
    friction: 0.3
    relaxation_time: 0.12
    roll: 0.005
  socket:
    clearance: 0.0005
    chamfer: 0.00015
    chamfer_depth: 0.0003
    slot_depth: 0.003
    slot_gap: 0.0007
    housing_width: 0.022
    housing_depth: 0.004
    housing_height: 0.003
    pcb_thickness: 0.0016
    friction: 0.3
    compliance: rigid
    hydroelastic_modulus: 5.0e+8
    relaxation_time: 0.08
    lip_height: 0.0005
    lip_distance: 0.0012
    contact_depth: 0.0003
    contact_gap: 0.0002
    contact_length: 0.0002
    contact_modulus: 3.0e+5
    contact_friction: 0.25
    contact_relaxation_time: 0.15
  motion:
    approach_height: 0.002
    insert_depth: 0.0015
    insert_speed: 0.004
    ascend_speed: 0.01
    translate_speed: 0.01
    settle_time: 0.05
    stroke_includes_ascent: false
    inserted_depth: 0.00075
    max_penetration: 0.0003
    poll_period: 0.002
    monitor_period: 0.01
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
    # Paths are read from the working directory: the tests run from the repository root.
    model_dir: perception/default_model
    length: 66
    normalize: false
    poll_period: 0.01
    # a session the default model has a label map for (its session_transitions.json)
    session: "240624"
  memory:
    gamma_target: 0.999
    max_iterations: 10
    alpha: 0.0
    counts_file: perception/default_model/perception_matrix.json
    actuation_sigma_mm: 0.05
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
    # this scenario's 0.925 s stroke gives at most 42 samples at 45 Hz (hardware_fit)
    min_stroke_samples: 40
    min_sample_fraction: 0.7
    min_stroke_peak_counts: 25.0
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
