"""The ARM network (paper Sec. 3.2): config, image/text encoders, the MIMO Transformer with its
interval and completion heads, losses, and checkpoints."""

__all__ = ["checkpoint", "config", "encoders", "losses", "network", "openclip"]
