"""arm_ros: ARM (Advantage Reward Modeling) for bimanual ALOHA robots on ROS 2 Jazzy.

The data path, room by room (docs/architecture.md draws it):
    core/      time, the causal 1 Hz sampling rule, presets, labels, progress, AW-BC, intervention rules
    io/        bags in and out, image decode, tables, plots, takeover fragments
    model/     the ARM network and its checkpoints
    pipeline/  engine (MIMO and causal windows), caches, annotate and its result, replay
    training/  labelled episodes, training loop, stage baseline, evaluate
    nodes/     the rclpy adapters (the only place, with cli/, that imports ROS)
    cli/       the `arm` command
    sim/       the ALOHA MuJoCo sim recorder
    testing/   fixtures for tests and benchmarks
"""

__version__ = "0.1.0"
