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
  perception:
    length: 66
    normalize: false
    poll_period: 0.01
  memory:
    enabled: true
    gamma_target: 0.999
    max_iterations: 10
    alpha: 0.0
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
