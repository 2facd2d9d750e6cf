"""Training ARM: labelled episodes (steps + labels), the training loop, and the SARM-style stage baseline."""
__all__ = ["dataset", "stage_baseline", "train"]
