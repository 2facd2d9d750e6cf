# ALOHA's LeRobot datasets (LeRobot's aloha datasets and `arm export lerobot`), with Trossen ALOHA's ROS 2
# topics, so one preset reads the bags and the datasets made of them (a folder may mix both).
# lerobot: feature keys in place of topics; the state's joints are picked from observation.state by its
# feature names (meta/info.json), left arm then right arm as ARM's state is: a dataset without these names
# is refused, never read in another order.
name: lerobot_aloha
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
lerobot:
  cameras:
    high: observation.images.cam_high
    left_wrist: observation.images.cam_left_wrist
    right_wrist: observation.images.cam_right_wrist
  state:
    - topic: observation.state
      names: [left_waist, left_shoulder, left_elbow, left_forearm_roll, left_wrist_angle, left_wrist_rotate,
              left_gripper, right_waist, right_shoulder, right_elbow, right_forearm_roll, right_wrist_angle,
              right_wrist_rotate, right_gripper]
