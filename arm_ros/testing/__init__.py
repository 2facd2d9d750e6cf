"""Fixtures for tests and benchmarks: synthetic and wild bags and small random-init CLIPs in the on-disk
formats the real loaders read, a small ARM network (models), a CPU hog (load) and private ROS domains (dds).
Never imported at run time by the package itself."""
__all__ = ["clip_random", "dds", "load", "models", "synthetic", "wild"]
