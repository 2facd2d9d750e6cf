# One 14-D JointState (left arm 6 joints + gripper, then right arm), as the ALOHA sim and many
# converted datasets publish it. Cameras use the ALOHA names.
name: joint_states14
cameras:
  high: /cam_high/image_raw
  left_wrist: /cam_left_wrist/image_raw
  right_wrist: /cam_right_wrist/image_raw
state:
  - topic: /joint_states
    indices: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]
leader: []
