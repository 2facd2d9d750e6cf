"""Bag I/O: reading episodes, writing bags and MCAP files, and the one image decoder."""
from arm_ros.bagio.reader import EpisodeReader, find_bags
from arm_ros.bagio.writer import BagWriter, compressed_msg, image_msg, joint_state_msg

__all__ = ["BagWriter", "EpisodeReader", "compressed_msg", "find_bags", "image_msg", "joint_state_msg"]
