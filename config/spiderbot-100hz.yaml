# Spiderbot at 100 Hz: config/spiderbot.yaml with the keys marked '100 Hz' changed (tests/test_config_100hz.py
# keeps the rest equal). Paths are relative to this file.
# Joint angles are radians in the policy's convention (0 = the MJCF zero); zero = raw counts at 0 rad.
# Zeros found by `spiderbot-rt calibrate zero` go to calibration_file and override the zeros below.
robot: spiderbot
calibration_file: calibration.yaml

buses:
  # One Waveshare board per side. On the robot use the udev names (spiderbot_rt/data/systemd/99-spiderbot.rules),
  # e.g. /dev/spiderbot/servo_left; sim://NAME selects the simulated bus of the same name. With every port
  # sim:// this file describes the simulated robot, IMU included (whatever imu.transport says); the real
  # robot's description is spiderbot_rt/data/spiderbot-hardware.yaml (what `service install` installs).
  left:  {port: "sim://left",  baud: 1000000}
  right: {port: "sim://right", baud: 1000000}

joints:
  # Default wiring: each side's three SC15 coxas and three ST3215 femurs share that side's board, so each
  # bus mixes both protocols. A one-model-per-board wiring only changes the bus: fields.
  FL_coxa:  {bus: left, id:  1, model: sc15,   direction:  1, zero: 512,  limits: [-0.60, 0.60]}
  FL_femur: {bus: left, id:  2, model: st3215, direction:  1, zero: 2048, limits: [-0.60, 0.90]}
  ML_coxa:  {bus: left, id:  3, model: sc15,   direction:  1, zero: 512,  limits: [-0.60, 0.60]}
  ML_femur: {bus: left, id:  4, model: st3215, direction:  1, zero: 2048, limits: [-0.60, 0.90]}
  RL_coxa:  {bus: left, id:  5, model: sc15,   direction:  1, zero: 512,  limits: [-0.60, 0.60]}
  RL_femur: {bus: left, id:  6, model: st3215, direction:  1, zero: 2048, limits: [-0.60, 0.90]}
  FR_coxa:  {bus: right, id:  7, model: sc15,   direction: -1, zero: 512,  limits: [-0.60, 0.60]}
  FR_femur: {bus: right, id:  8, model: st3215, direction: -1, zero: 2048, limits: [-0.60, 0.90]}
  MR_coxa:  {bus: right, id:  9, model: sc15,   direction: -1, zero: 512,  limits: [-0.60, 0.60]}
  MR_femur: {bus: right, id: 10, model: st3215, direction: -1, zero: 2048, limits: [-0.60, 0.90]}
  RR_coxa:  {bus: right, id: 11, model: sc15,   direction: -1, zero: 512,  limits: [-0.60, 0.60]}
  RR_femur: {bus: right, id: 12, model: st3215, direction: -1, zero: 2048, limits: [-0.60, 0.90]}

imu:
  transport: smbus        # smbus (/dev/i2c-N) | bridge (UNO Q MCU over arduino-router) | sim
  i2c_bus: 1
  address: 0x68
  sample_rate_hz: 100     # 100 Hz: one FIFO frame per tick and per bridge batch (the link's budget)
  dlpf: 3                 # 100 Hz: ~44 Hz accel / 42 Hz gyro, below Nyquist at 100 Hz
  bridge_period_ms: 10    # 100 Hz: the UNO Q sketch's PERIOD_MS (firmware_notes/uno-q-imu-bridge.md)
  gyro_range_dps: 500
  accel_range_g: 4
  fifo: true
  mounting:               # rows: body x, y, z expressed in sensor axes (R_body_sensor)
    - [1, 0, 0]
    - [0, 1, 0]
    - [0, 0, 1]
  calibration_file: imu_calibration.yaml
  bias_seconds: 1.0

policy:
  file: builtin:demo_tripod_100hz   # 100 Hz: the DEMO gait with its phase step per 10 ms (make_demo_policy.py --rate 100)
  # passive_joints:       # only if the policy's joint_names include the 4-bar tibias, e.g.:
  #   FL_tibia: {coupling: {FL_femur: -1.0}, offset: 0.0}

safety:
  standup_s: 3.0
  standup_torque_limit: 0.35
  max_tilt_deg: 45
  tilt_ticks: 10          # 100 Hz: the same 50 ms
  max_step_rad: 0.06      # 100 Hz: the same 6 rad/s
  unresponsive_ticks: 10  # 100 Hz: the same 50 ms
  battery_cutoff_v: 6.6   # 2S LiPo, 3.3 V per cell under load
  battery_ticks: 100      # 100 Hz: the same 1 s
  overrun_limit: 20       # 100 Hz: a stall is the same 200 ms
  imu_stale_ticks: 10     # 100 Hz: the same 50 ms
  tracking_ticks: 50      # 100 Hz: the same 0.5 s
  stuck_ticks: 100        # 100 Hz: the same 1 s
  command_timeout_s: 0.5  # PX4's manual-control loss default
  stop_ramp_s: 0.5        # on a stale command the velocity ramps to zero over this, then the robot stands
  on_shutdown: sit        # sit | torque_off
  shutdown_s: 2.0         # first half stand, second half lower to sit_pose, then torque off
  sit_pose:               # femurs up: the body settles onto its belly (unlisted joints: default pose)
    FL_femur: 0.7
    ML_femur: 0.7
    RL_femur: 0.7
    FR_femur: 0.7
    MR_femur: 0.7
    RR_femur: 0.7

control:
  rate_hz: 100            # 100 Hz
  realtime_priority: 0    # the systemd unit sets SCHED_FIFO; set > 0 to request it from the daemon
  cpu_affinity: []
  lock_memory: true
  cpu_wakeup_latency_us: 0   # PM QoS while running: idle CPUs stay out of deep idle (null: no request)

teleop:
  enabled: true
  bind: ""                # "": loopback, or all interfaces once key_file is set; any other
                          # address without a key needs allow_unauthenticated: true
  port: 8830
  key_file: ""

logging:
  dir: ../logs
  enabled: true
  flush_s: 1.0
  rotate_mb: 512
  rotate_s: 3600

sim:
  turnaround_us: 100
  usb_latency_us: 500
  world: kinematic        # kinematic | physics (MuJoCo, extra `physics`; `run --sim --physics`)
  # physics_model: my_robot.xml      # a user MJCF instead of the packaged model (relative to this file)
  # physics_joint_map: {FL_coxa: fl_hip_joint}   # config joint -> MJCF joint (default: the same name)
  # physics_imu_site: imu
