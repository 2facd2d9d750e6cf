# Trossen ALOHA on ROS 2 (aloha + interbotix stacks): RealSense cameras and two follower arms
# whose JointState also carries the two finger joints, so state is selected by joint name.
name: trossen_aloha
cameras:
  high: /cam_high/camera/color/image_rect_raw
  left_wrist: /cam_left_wrist/camera/color/image_rect_raw
  right_wrist: /cam_right_wrist/camera/color/image_rect_raw
state:
  - topic: /follower_left/joint_states
    names: [waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate, gripper]
  - topic: /follower_right/joint_states
    names: [waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate, gripper]
leader:
  - /leader_left/joint_states
  - /leader_right/joint_states
