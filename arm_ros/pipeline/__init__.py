"""From decoded steps to ARM's outputs: the inference engine (MIMO and causal windows), the on-disk
step and feature caches, `arm annotate`, `arm eval` and the offline replay of the intervention rules."""
__all__ = ["annotate", "cache", "engine", "evaluate", "replay"]
