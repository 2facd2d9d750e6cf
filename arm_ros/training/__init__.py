"""Training ARM: labelled episodes (steps + labels), the training loop, the SARM-style stage baseline,
and `arm eval`'s metrics on held-out episodes."""
__all__ = ["dataset", "evaluate", "stage_baseline", "train"]
