"""ALOHA transfer-cube sim (gym-aloha's physics and reward) with ALOHA's three cameras, scripted
episodes and ground truth, recorded to rosbag2 MCAP."""
import os

__all__ = ["ik", "record", "scene", "script", "truth"]

# Headless rendering; must be set before dm_control / gym_aloha are imported.
os.environ.setdefault("MUJOCO_GL", "egl")
