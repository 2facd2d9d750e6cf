"""Fixtures for tests and benchmarks: synthetic bags and small random-init CLIPs in the on-disk formats the
real loaders read. Never imported at run time by the package itself."""
__all__ = ["clip_random", "synthetic"]
