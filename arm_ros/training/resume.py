"""`arm train --resume`: the training state after each epoch, so a killed run continues where it
stopped and ends with the checkpoint an uninterrupted run writes.

The state lives in `<out>.resume/state.pt` beside the checkpoint directory (not in it: `--out`
holds only the checkpoint), written atomically (core.atomic) after every epoch and removed when the
run completes. It holds the trained weights, the optimizer's and scheduler's state, every random
generator the training draws from (the shuffling and augmentation generator, torch's global one
that dropout uses, CUDA's), the epochs done, the history, the best held-out score and the
counters, and a fingerprint of what decides the run (bags and their steps, labels, model and
training settings), so a resume with other inputs is refused instead of mixing two runs.
"""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import torch

from arm_ros.core.atomic import atomic_path, clean_stale_temps
from arm_ros.core.errors import ArmError
from arm_ros.model.config import ModelConfig
from arm_ros.training.config import TrainConfig
from arm_ros.training.dataset import Episode

STATE = "state.pt"
STATE_FORMAT = 1


def resume_dir(out: str | Path) -> Path:
    """Where the training state of a run writing the checkpoint `out` lives: `<out>.resume/`."""
    out = Path(out)
    return out.with_name(out.name + ".resume")


def check_start(out: str | Path, resume: bool) -> None:
    """Refuse to start afresh over an interrupted run's state (the user would lose it unasked), and
    remove what killed writers left beside the checkpoint and in the state's folder."""
    state = resume_dir(out)
    clean_stale_temps(Path(out).parent, state)
    if not resume and (state / STATE).is_file():
        raise ArmError(f"{state} holds the state of an interrupted run: pass --resume to continue it, "
                       "or delete it to start over")


def fingerprint(train_eps: list[Episode], val_eps: list[Episode], cfg: ModelConfig, tc: TrainConfig) -> str:
    """sha256 over everything that decides the run: each episode's bag, steps key, labels, weight and task,
    the model config and the training settings."""
    h = hashlib.sha256(json.dumps([cfg.to_dict(), dict(tc.__dict__)], sort_keys=True, default=str).encode())
    for e in [*train_eps, None, *val_eps]:  # None: where the held-out episodes begin
        if e is None:
            h.update(b"|val|")
            continue
        h.update(json.dumps([str(e.bag), e.steps.key, e.weight, e.labels.success, e.labels.source, e.task]).encode())
        for values in (e.labels.labels, e.labels.completion, e.labels.progress, e.labels.confidence):
            h.update(b"-" if values is None else np.ascontiguousarray(values).tobytes())
    return h.hexdigest()


def rng_state(gen: torch.Generator) -> dict:
    """Every generator the training draws from."""
    state = {"generator": gen.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict, gen: torch.Generator) -> None:
    gen.set_state(state["generator"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state:
        torch.cuda.set_rng_state_all(state["cuda"])


def save_state(out: str | Path, state: dict) -> None:
    """Write the state after an epoch, atomically: a kill leaves the previous epoch's state whole."""
    with atomic_path(resume_dir(out) / STATE) as tmp:
        torch.save({"format": STATE_FORMAT, **state}, tmp)


def load_state(out: str | Path, run: str) -> dict | None:
    """The saved state of the run with fingerprint `run`, None if there is none (start afresh)."""
    path = resume_dir(out) / STATE
    if not path.is_file():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same one line
        raise ArmError(f"{path}: unreadable training state ({type(exc).__name__}): delete it to start over") from None
    if state.get("format") != STATE_FORMAT:
        raise ArmError(f"{path}: training state format {state.get('format')!r}, this version writes "
                       f"{STATE_FORMAT}: delete it to start over")
    if state.get("fingerprint") != run:
        raise ArmError(f"{path}: saved by a run with other bags, labels or settings: give the same ones to "
                       "resume it, or delete it to start over")
    return state


def finish(out: str | Path) -> None:
    """The run is complete: its state has nothing left to resume."""
    shutil.rmtree(resume_dir(out), ignore_errors=True)
