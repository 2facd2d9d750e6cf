# Parameters of reward_node and reward_lifecycle_node (`reward_node --help` describes each, with its range):
#   ros2 run arm_ros reward_node --ros-args --params-file config/reward_node.yaml
reward_node:
  ros__parameters:
    model_path: ""            # checkpoint directory; empty = the bundled model
    preset: agilex            # topic preset name or YAML path (config/presets/)
    transport: ""             # raw | compressed for every camera; empty = whatever is published (raw if both)
    rate_hz: 0.0              # tick rate; 0 = the checkpoint's (1 Hz for the paper's model)
    max_age: 0.5              # s; a tick is skipped when a stream's latest message is older
    latency: 0.05             # s; tick t is evaluated at t + latency with what has arrived
    stamp_source: header      # header | receive
    device: cpu               # cpu | cuda
    precision: fp32           # fp32 | bf16 | fp16 (cuda) | int8 (openvino) | auto
    encoder_backend: torch    # torch | openvino (clip checkpoints; int8 needs `arm calibrate` first)
    threads: 0                # encoder + aggregator CPU threads; 0 = all cores but one (camera drivers)
    task: ""                  # task instruction; empty = the checkpoint's only task (required with several)
    episode_start_topic: ""   # std_msgs/Empty topic that resets progress; empty = none
    compile: false            # torch.compile the encoder at start-up (faster ticks with clip + bf16)
    camera_queue_depth: 10    # subscription queue per camera topic (messages)
    state_queue_depth: 50     # subscription queue per joint-state topic (messages)
    early_encode: true        # encode a tick's frames halfway through `latency`; reused when none arrives later
    progress_mode: expected   # expected | argmax (as `arm annotate --progress-mode`)
    completion_threshold: 0.5 # completion probability that counts as complete (snaps progress to 1 once held)
