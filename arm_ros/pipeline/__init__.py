"""From decoded steps to ARM's outputs: the inference engine (MIMO and causal windows), the on-disk
step and feature caches, `arm annotate` and its per-frame outputs for policy training (`weights`),
`arm eval` and the offline replay of the intervention rules."""
__all__ = ["annotate", "cache", "engine", "evaluate", "replay", "weights"]
