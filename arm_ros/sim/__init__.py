"""ALOHA transfer-cube sim (gym-aloha's physics and reward) with ALOHA's three cameras, scripted
episodes and ground truth, recorded to rosbag2 MCAP; and a small state-based policy trained on the
demos with per-frame weights and scored in closed loop by that truth (the AW-BC experiment)."""
import os

__all__ = ["ik", "policy", "record", "rollout", "scene", "script", "truth"]

# Headless rendering; must be set before dm_control / gym_aloha are imported.
os.environ.setdefault("MUJOCO_GL", "egl")
