# The built-in standardization entries: one per dataset of the paper's mixture, plus LIBERO, DROID's LeRobot
# port and the simulator. Same schema as `data.entries` in params.yaml (lap/data/entry.py; every key is
# documented there and in docs/your-data.md). Sources and flagged uncertainties per entry: docs/data.md.
#
# Names follow the reference (lihzha/lap `oxe_magic_soup`). Keys of RLDS entries are step features relative
# to `steps`; keys of LeRobot entries are feature names. Axis lists are the rows of a signed permutation:
# [-y, x, z] is x' = -y, y' = x, z' = z. The default alignment A is [x, -y, -z] (180 degrees about x).
# Gripper: g = clip(scale * raw + offset, 0, 1), 1 = open; scale -1, offset 1 inverts (raw 1 = closed).

fractal20220817_data:
  format: rlds
  embodiment: google_robot
  fps: 3
  primary_image: [observation/image]
  pose: {key: observation/base_pose_tool_reached, rotation: quat, rot: [3, 7]}
  gripper: {key: action/gripper_closedness_action, relative: true}
  gripper_state: {key: observation/gripper_closed, scale: -1, offset: 1}
  instruction_keys: [observation/natural_language_instruction]

bridge_v2_oxe:
  format: rlds
  embodiment: widowx
  fps: 5
  primary_image: [observation/image]
  pose: {key: observation/state}
  gripper: {key: action/open_gripper, threshold: 0.5}
  gripper_state: {key: observation/state, index: 6}
  instruction_keys: [observation/natural_language_instruction]
  drop_first_steps: 1           # the first step carries no motion (reference)

bc_z:
  format: rlds
  embodiment: google_robot
  fps: 30                       # reference: "really 10, but the robot is slow"
  primary_image: [observation/image]
  pose: {key: observation/present/xyz, rotation: axis_angle, rot_key: observation/present/axis_angle, rot: [0, 3]}
  base_axes: [-y, -x, -z]       # reference transforms.py
  gripper: {key: action/future/target_close, index: 0, scale: -1, offset: 1}
  gripper_state: {key: observation/present/sensed_close, scale: -1.25, offset: 1.25}
  instruction_keys: [observation/natural_language_instruction]

taco_play:
  format: rlds
  embodiment: franka
  fps: 15
  primary_image: [observation/rgb_static]
  wrist_image: observation/rgb_gripper
  pose: {key: observation/robot_obs}
  gripper: {key: action/rel_actions_world, index: 6, scale: 0.5, offset: 0.5}
  gripper_state: {key: observation/robot_obs, index: 6, scale: 12.3903}
  instruction_keys: [observation/natural_language_instruction]

jaco_play:
  format: rlds
  embodiment: jaco
  fps: 10
  primary_image: [observation/image]
  wrist_image: observation/image_wrist
  pose: {key: observation/end_effector_cartesian_pos}
  base_axes: [-y, x, z]         # reference transforms.py
  # The reference's translation override after the y/z flip writes (y, x, -z) of the flipped vector; A^T is that map.
  alignment: [y, -x, z]
  gripper: {key: action/gripper_closedness_action, relative: true}
  gripper_state: {key: observation/end_effector_cartesian_pos, index: 6, scale: 4.33}
  instruction_keys: [observation/natural_language_instruction]

furniture_bench_dataset_converted_externally_to_rlds:
  format: rlds
  embodiment: franka
  fps: 10
  primary_image: [observation/image]
  wrist_image: observation/wrist_image
  rotate_wrist_180: true
  pose: {key: observation/state, rotation: quat, rot: [3, 7]}
  gripper: {key: action, index: -1, scale: -1, offset: 1}
  gripper_state: {key: observation/state, index: -1, scale: 12.658227848101266}   # 1 / 0.079 m
  instruction_keys: [language_instruction]

# The austin_* / utaustin_mutex layout: a column-major 4x4 EE matrix inside a state vector.
utaustin_mutex:
  format: rlds
  embodiment: franka
  fps: 20
  primary_image: [observation/image]
  wrist_image: observation/wrist_image
  pose: {key: observation/state, pos: [20, 23], rotation: matrix_colmajor, rot: [8, 24]}
  gripper: {key: action, index: -1, scale: -1, offset: 1}
  gripper_state: {key: observation/state, index: 7, scale: 12.658227848101266}
  instruction_keys: [language_instruction]
  fallback_instruction: Do something useful.

berkeley_fanuc_manipulation:
  format: rlds
  embodiment: fanuc_mate
  fps: 10
  primary_image: [observation/image]
  wrist_image: observation/wrist_image
  rotate_wrist_180: true
  pose: {key: observation/end_effector_state, rotation: quat, rot: [3, 7]}
  gripper: {key: observation/state, index: 6, scale: -1, offset: 1}   # no gripper action
  gripper_state: {key: observation/state, index: 6, scale: -1, offset: 1}
  instruction_keys: [language_instruction]

fmb:
  format: rlds
  embodiment: franka
  fps: 10
  primary_image: [observation/image_side_1]
  wrist_image: observation/image_wrist_2
  rotate_wrist_180: true
  pose: {key: observation/eef_pose, rotation: quat, rot: [3, 7]}
  gripper: {key: action, index: -1, scale: -1, offset: 1}
  instruction_keys: [language_instruction]

berkeley_autolab_ur5:
  format: rlds
  embodiment: ur5
  fps: 5
  primary_image: [observation/image]
  wrist_image: observation/hand_image
  rotate_wrist_180: true
  pose: {key: observation/robot_state, pos: [6, 9], rotation: quat, rot: [9, 13]}
  alignment: [y, x, -z]         # the reference's translation override (-y, x, z) after the y/z flip
  gripper: {key: action/gripper_closedness_action, relative: true}
  gripper_state: {key: observation/robot_state, index: 13, scale: -1, offset: 1}
  instruction_keys: [observation/natural_language_instruction]

austin_buds_dataset_converted_externally_to_rlds:
  format: rlds
  embodiment: franka
  fps: 20
  primary_image: [observation/image]
  wrist_image: observation/wrist_image
  pose: {key: observation/state, pos: [20, 23], rotation: matrix_colmajor, rot: [8, 24]}
  gripper: {key: action, index: -1, scale: -1, offset: 1}
  gripper_state: {key: observation/state, index: 7, scale: 12.658227848101266}
  instruction_keys: [language_instruction]
  fallback_instruction: Do something useful.

austin_sailor_dataset_converted_externally_to_rlds:
  format: rlds
  embodiment: franka
  fps: 20
  primary_image: [observation/image]
  wrist_image: observation/wrist_image
  pose: {key: observation/state_ee, pos: [12, 15], rotation: matrix_colmajor, rot: [0, 16]}
  gripper: {key: action, index: -1, scale: -1, offset: 1}
  gripper_state: {key: observation/state, index: 7, scale: 12.658227848101266}
  instruction_keys: [language_instruction]
  fallback_instruction: Do something useful.

austin_sirius_dataset_converted_externally_to_rlds:
  format: rlds
  embodiment: franka
  fps: 20
  primary_image: [observation/image]
  wrist_image: observation/wrist_image
  pose: {key: observation/state_ee, pos: [12, 15], rotation: matrix_colmajor, rot: [0, 16]}
  gripper: {key: action, index: -1, scale: -1, offset: 1}
  gripper_state: {key: observation/state, index: 7, scale: 12.658227848101266}
  instruction_keys: [language_instruction]
  fallback_instruction: Do something useful.

viola:
  format: rlds
  embodiment: franka
  fps: 20
  primary_image: [observation/agentview_rgb]
  wrist_image: observation/eye_in_hand_rgb
  pose: {key: observation/ee_states, pos: [12, 15], rotation: matrix_colmajor, rot: [0, 16]}
  gripper: {key: action/gripper_closedness_action, scale: -1, offset: 1}
  gripper_state: {key: observation/gripper_states, scale: 12.658227848101266}
  instruction_keys: [observation/natural_language_instruction]
  fallback_instruction: Do something useful.

droid:
  format: rlds
  embodiment: franka_robotiq
  fps: 15
  primary_image: [observation/exterior_image_1_left, observation/exterior_image_2_left]
  wrist_image: observation/wrist_image_left
  rotate_wrist_180: true
  pose: {key: observation/cartesian_position}
  gripper: {key: action_dict/gripper_position, scale: -1, offset: 1, threshold: 0.5}
  gripper_state: {key: observation/gripper_position, scale: -1, offset: 1, threshold: 0.5}
  instruction_keys: [language_instruction, language_instruction_2, language_instruction_3]
  joints_key: observation/joint_position
  success_key: episode_metadata/file_path
  success_match: success
  keep_ranges_keys: [episode_metadata/recording_folderpath, episode_metadata/file_path]

droid_lerobot:
  format: lerobot
  embodiment: franka_robotiq
  fps: 15
  primary_image: [observation.images.exterior_1_left, observation.images.exterior_2_left]
  wrist_image: observation.images.wrist_left
  rotate_wrist_180: true
  pose: {key: observation.state.cartesian_position}
  gripper: {key: action.gripper_position, scale: -1, offset: 1, threshold: 0.5}
  gripper_state: {key: observation.state.gripper_position, scale: -1, offset: 1, threshold: 0.5}
  instruction_keys: [task]
  joints_key: observation.state.joint_position
  success_key: is_episode_successful

molmoact_dataset:
  format: lerobot
  embodiment: franka
  fps: 15
  primary_image: [first_view_image]
  wrist_image: wrist_image
  pose: {key: state}
  gripper: {key: action, index: 6, scale: -1, offset: 1}
  gripper_state: {key: state, index: 6, scale: -1, offset: 1}
  instruction_keys: [task]

libero:
  format: rlds
  embodiment: franka_libero
  fps: 15                       # reference value (LIBERO's controller runs at 20 Hz)
  primary_image: [observation/image]
  wrist_image: observation/wrist_image
  pose: {key: observation/state, rotation: axis_angle}
  gripper: {key: action, index: 6, scale: -1, offset: 1}
  gripper_state: {key: observation/state, index: 6, scale: 25.0}   # 1 / 0.04 m
  instruction_keys: [language_instruction]
  joints_key: observation/joint_state

sim:
  format: lerobot
  embodiment: meta/lap.json
  fps: null                     # info.json's
  primary_image: [observation.images.primary]
  wrist_image: observation.images.wrist
  pose: {key: observation.state.ee_pos, rotation: quat, rot_key: observation.state.ee_quat, rot: [0, 4]}
  # The recorded command is the OSC target, absolute in the base frame: the chunks describe it, so a chunk
  # executed as targets from the measured pose replays the demonstration (docs/sim.md).
  target_pose: {key: action, pos: [0, 3], rotation: axis_angle, rot: [3, 6]}
  alignment: meta/lap.json
  gripper: {key: action, index: 6, scale: -0.5, offset: 0.5}    # robosuite's command: -1 opens, +1 closes
  gripper_state: {key: observation.state.gripper, index: 0}
  instruction_keys: [task]
  joints_key: observation.state.joint_position
  # The action column's convention per episode (meta/episodes/ lap/action_convention; sim.recording, docs/sim.md):
  # each declares the columns the absolute base-frame target and the gripper are recovered from.
  action_convention_key: lap/action_convention
  action_conventions:
    ee_absolute_base:
      target_pose: {key: action, pos: [0, 3], rotation: axis_angle, rot: [3, 6]}
      gripper: {key: action, index: 6, scale: -0.5, offset: 0.5}
    ee_delta_base:
      target_pose: {key: action, pos: [0, 3], rotation: axis_angle, rot: [3, 6], delta: base}
      gripper: {key: action, index: 6, scale: -0.5, offset: 0.5}
    ee_delta_ee:
      target_pose: {key: action, pos: [0, 3], rotation: axis_angle, rot: [3, 6], delta: ee}
      gripper: {key: action, index: 6, scale: -0.5, offset: 0.5}
    ee_absolute_base_grip01:
      target_pose: {key: action, pos: [0, 3], rotation: axis_angle, rot: [3, 6]}
      gripper: {key: action, index: 6, scale: -1, offset: 1}      # 0 opens, 1 closes
