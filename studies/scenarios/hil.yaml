# Hardware-in-the-loop against the emulator on this machine (loopback only):
#   ffc-twin hil emulator --scenario studies/scenarios/hil.yaml &      # replay of recordings
#   ffc-twin hil run --scenario studies/scenarios/hil.yaml             # one Algorithm 1 episode
# Run both from the repository root: emulator_data_dir below is a relative path, read from the
# working directory.
# The emulator links its pseudo-terminal at hardware.sensor_device and serves the arm protocol
# (twin/hardware.py) on hardware.arm_host:arm_port. For the real rig, set the serial device and
# the arm controller's address (allow_remote: true for a non-loopback controller).
Default:
  hardware:
    sensor_device: /tmp/ffc-twin-tactile
    arm_host: 127.0.0.1
    arm_port: 30010
    emulator_backend: replay
    emulator_data_dir: ../shared/data/published/offset_sweep
    emulator_offset_mm: 1.1
    emulator_speed: 2.0
    log_file: hil_episode.jsonl
  perception:
    # Recording session of the live strokes: the replayed offset_sweep is session 240623, the
    # default model's anchor scale (""). On a rig of your own, name the session whose labelled
    # strokes the model was trained with (README, "Two perception models").
    session: ""
