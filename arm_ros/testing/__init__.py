"""Fixtures for tests and benchmarks: synthetic and wild bags and small random-init CLIPs in the on-disk
formats the real loaders read, a small ARM network (models), a CPU hog (load), private ROS domains (dds) and malformed messages
mixed into a bag for the live node (fuzz).
Never imported at run time by the package itself."""
__all__ = ["clip_random", "dds", "fuzz", "load", "models", "synthetic", "wild"]
