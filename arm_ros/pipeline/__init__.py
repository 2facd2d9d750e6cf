"""From decoded steps to ARM's outputs: the inference engine (MIMO windows) and the encoder interface it
takes (`encoding`; `backends` picks one: torch or OpenVINO, the precision, the equivalence gate), the
causal scorer of the live node and `--mode causal` (`scorer`), the on-disk step and feature caches, `arm
annotate` and its per-frame outputs for policy training (`weights`), the annotation result and its
ArmReward stream (`annotation`), `arm export lerobot` (`export`), annotation on a Ray cluster
(`distributed`), the offline replay of the intervention rules, and which episodes to label next
(`queue`)."""
__all__ = ["annotate", "annotation", "backends", "cache", "distributed", "encoding", "engine", "export", "queue",
           "replay", "scorer", "weights"]
