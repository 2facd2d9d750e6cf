# AgileX Cobot Magic (the ARM paper's hardware). Each arm publishes a 7-value JointState
# (6 joints + gripper) in a fixed order, so state is selected by index.
name: agilex
cameras:            # base topics; the reader takes TOPIC (Image) or TOPIC/compressed
  high: /camera_f/color/image_raw
  left_wrist: /camera_l/color/image_raw
  right_wrist: /camera_r/color/image_raw
state:              # left arm first, then right arm: 6 joints + gripper each
  - topic: /puppet/joint_left
    indices: [0, 1, 2, 3, 4, 5, 6]
  - topic: /puppet/joint_right
    indices: [0, 1, 2, 3, 4, 5, 6]
leader:             # leader (master) arms, for takeover detection
  - /master/joint_left
  - /master/joint_right
