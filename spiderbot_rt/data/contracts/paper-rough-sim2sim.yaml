# The authors' rough/flat actor as their sim2sim script feeds it: 3 frames of every term but the command, 129 inputs.
# 3x3 + 3x3 + 12x3 + 12x3 + 12x3 + 3 = 129 (sim2sim/test.py DEFAULT_HISTORY_LENGTH = 3). The observation clips
# are the training config's (sim2sim leaves them out); the action clip is sim2sim's.
#
# A contract: what a policy's ONNX input means and what its output drives, for a file whose mjlab metadata
# is missing (or lacks these facts: rate, clips, command ranges and frame). Keys (control/contract.py):
#   joint_names        the policy's own joint names; observed by the joint terms and driven, in this order
#   default_joint_pos  rad, one per joint or one for all (target = default + scale * raw)
#   action_scale, action_raw_clip (|raw| clip), action_clip (per-joint regex: [min, max] of the target)
#   actions_observed   raw (mjlab's last_action) | processed (scale * raw after the clips, as fed back by
#                      the authors' hardware deploy script)
#   observation        terms in order: name, history (frames, oldest first; 1 = the current value only),
#                      scale, clip ([min, max], applied before the scale, as mjlab does)
#   control_rate_hz, command_ranges (lin_vel_x, lin_vel_y, ang_vel_z: [min, max]),
#   command_map        the operator's forward/left/turn -> the policy's command axes
# Sources: ERC-BPGC/SpiderBot 2beb57e src/mjlab/tasks/velocity/config/spiderbot/env_cfgs.py, src/mjlab/asset_zoo/robots/spiderbot/spiderbot_constants.py, sim2sim/test.py and history_obs.py; mujocolab/mjlab 008c69c tasks/velocity/velocity_env_cfg.py (term defaults: no history, scale or clip), 5c8e09f managers/observation_manager.py and utils/buffers/circular_buffer.py (stacking), b42f7ff utils/buffers/delay_buffer.py (DelayBuffer)
# The mjlab that trained them has observation delays (env_cfgs.py sets joint_pos delay_min_lag 1 / delay_max_lag 6; 5c8e09f has no
# delay support, so it is not that version): per term compute -> noise -> clip -> scale -> delay -> history, so the
# stacking order above holds; the runtime adds no delay of its own (the robot has its own)
name: paper-rough-sim2sim
control_rate_hz: 40   # 0.005 s physics step x decimation 5 (env_cfgs.py; sim2sim/test.py CONTROL_FREQ = 40)
joint_names:
  - calf_motor_link_joint_leg_1
  - parallel_link_top_joint_leg_1
  - calf_motor_link_joint_leg_2
  - parallel_link_top_joint_leg_2
  - calf_motor_link_joint_leg_3
  - parallel_link_top_joint_leg_3
  - calf_motor_link_joint_leg_4
  - parallel_link_top_joint_leg_4
  - calf_motor_link_joint_leg_5
  - parallel_link_top_joint_leg_5
  - calf_motor_link_joint_leg_6
  - parallel_link_top_joint_leg_6
default_joint_pos: 0.0   # spiderbot_constants.py INIT_STATE: every joint 0
action_scale: 0.25       # SPIDERBOT_ACTION_SCALE
action_raw_clip: 3.0     # sim2sim/test.py RAW_ACTION_CLIP (this contract is that script's; training clipped at 2)
actions_observed: raw    # history_obs.py: the raw action after the clip, before the scale
action_clip:             # sim2sim/test.py PROCESSED_ACTION_CLIP (training at 2beb57e: +-0.75 / -0.4..0.625)
  "calf_motor_link_joint_leg_\\d+": [-0.65, 0.65]
  "parallel_link_top_joint_leg_\\d+": [-0.35, 0.55]
observation:
  - name: base_ang_vel        # gyro at the IMU site, rad/s, body frame
    history: 3
  - name: projected_gravity   # gravity in the body frame, (0, 0, -1) level
    history: 3
  - name: joint_pos           # rad, relative to the default pose
    history: 3
    clip: [-5.0, 5.0]
  - name: joint_vel           # rad/s, clipped then x 0.05
    history: 3
    scale: 0.05
    clip: [-5.0, 5.0]
  - name: actions             # the previous (clipped) raw action
    history: 3
  - name: command             # lin_vel_x, lin_vel_y, ang_vel_z: never stacked
command_ranges:           # env_cfgs.py twist ranges (the trained ranges)
  lin_vel_x: [-0.5, 0.5]
  lin_vel_y: [-0.5, 0.5]
  ang_vel_z: [-0.7, 0.7]
command_ranges_source: env_cfgs.py twist ranges
command_map: {forward: +lin_vel_x, left: +lin_vel_y, turn: +ang_vel_z}   # sim2sim/test.py: W -> lin_vel_x, A -> lin_vel_y, O (left) -> +ang_vel_z
