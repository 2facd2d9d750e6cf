"""A small state-based policy for the transfer-cube sim, trained on weighted demos: the learner of the
AW-BC experiment (docs/awbc_experiment.md), which tests whether ARM's weights make a better policy.

The policy sees the 14-D joint state, both grip-site poses and the cube pose (privileged state: the
reward model is what is tested, not perception) and predicts an action chunk, the next H commands at
50 Hz, with H the same as the AW-BC gain horizon. A command is what the scripted operator gives: per
arm a grip-site target (position, rotation) and the gripper, turned into joint targets by the
project's IK (`arm_ros.sim.ik`) when it is executed. (Joint targets themselves do not work as
outputs: near the wrist's roll/rotate singularity the IK's solutions differ from one demo to the
next by radians for the same grip-site pose, which a regression averages into nonsense.) Loss: the L1 distance of the normalised chunk (ACT's loss, a
Laplace likelihood with a fixed scale, so it is -log pi up to constants) per sample, weighted by the
project's own `awbc.weighted_bc_loss` (eq. 6): the weighting is the only thing that differs between
the policies the experiment compares.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from arm_ros.core import awbc
from arm_ros.core.errors import ArmError

OBS_DIM = 40  # 14 joint positions, 2 x 9 grip-site pose (record.pose_vector), cube position and quaternion (7), time
ACT_DIM = 20  # 2 x (grip-site target pose_vector (9) + gripper), record.command_vector


@dataclass(frozen=True)
class PolicyConfig:
    """Everything that shapes a policy and its training (saved in its checkpoint)."""

    horizon: int = 25  # H: chunk length in 50 Hz control steps, also the AW-BC gain horizon
    hidden: int = 256
    layers: int = 3
    steps: int = 3000  # optimizer steps
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0


@dataclass
class Demo:
    """One recorded episode's policy sidecar (`<episode>.policy.npz`, arm_ros.sim.record)."""

    name: str
    variant: str
    seed: int
    obs: np.ndarray  # (n, OBS_DIM)
    action: np.ndarray  # (n, ACT_DIM): the command at each step
    progress: np.ndarray  # (n,) the sim's dense ground truth (for the oracle and for reports only)

    def __len__(self) -> int:
        return len(self.obs)


def observation(qpos: np.ndarray, ee: np.ndarray, cube: np.ndarray, t_s: np.ndarray | float) -> np.ndarray:
    """The policy's input: gym-aloha's 14-D qpos, the grip sites' 18-D pose, the cube's 7-D pose and the
    time since the start (s). A state-only MLP stalls wherever the demos hold still (a grasp closing,
    the hand-over wait); the clock tells it how far into the task it is."""
    t = np.asarray(t_s, np.float32)[..., None]
    return np.concatenate([np.asarray(a, np.float32) for a in (qpos, ee, cube)] + [t], axis=-1)


def load_demos(folder: str | Path) -> list[Demo]:
    """Every `<episode>.policy.npz` in `folder`, sorted by name (the order `arm annotate` numbers bags in)."""
    demos = []
    for path in sorted(Path(folder).glob("*.policy.npz")):
        with np.load(path) as d:
            demos.append(Demo(path.name.removesuffix(".policy.npz"), str(d["variant"]), int(d["seed"]),
                              observation(d["qpos"], d["ee"], d["cube"], d["t_s"]), d["command"].astype(np.float32),
                              d["progress"].astype(np.float32)))
    if not demos:
        raise ArmError(f"{folder}: no .policy.npz sidecars (record with `arm sim record --policy-data`)")
    return demos


def annotation_weights(annotation: str | Path, demos: Sequence[Demo]) -> list[np.ndarray]:
    """Each demo's per-step weights from `arm annotate`'s awbc_weights.parquet (run with --fps 50, so
    frame_index is the control step); refuses an annotation whose frames do not match the demos."""
    import pyarrow.parquet as pq

    table = pq.read_table(Path(annotation) / "awbc_weights.parquet",
                          columns=["episode", "frame_index", "weight"]).to_pydict()
    by_episode: dict[str, list[tuple[int, float]]] = {}
    for ep, i, w in zip(table["episode"], table["frame_index"], table["weight"]):
        by_episode.setdefault(ep, []).append((i, w))
    out = []
    for demo in demos:
        rows = by_episode.get(demo.name)
        if rows is None or len(rows) != len(demo):
            raise ArmError(f"{annotation}: episode {demo.name} has {0 if rows is None else len(rows)} frames, "
                           f"its policy sidecar {len(demo)} steps (annotate with --fps 50)")
        w = np.zeros(len(demo), np.float32)
        idx, vals = zip(*rows)
        w[list(idx)] = vals
        out.append(w)
    return out


def oracle_weights(demos: Sequence[Demo]) -> list[np.ndarray]:
    """The upper reference: weight 1 on every step of the clean successes (scripted `success` whose
    ground truth ends complete), 0 elsewhere."""
    return [np.full(len(d), float(d.variant == "success" and d.progress[-1] >= 1.0), np.float32) for d in demos]


@dataclass
class ChunkDataset:
    """Every control step of every demo as one sample: observation, the next H actions, a weight."""

    obs: np.ndarray  # (N, OBS_DIM)
    target: np.ndarray  # (N, H, ACT_DIM); past an episode's end, its last command (the arm holds)
    weight: np.ndarray  # (N,)
    episode: np.ndarray  # (N,) index into the demo list


def chunk_dataset(demos: Sequence[Demo], weights: Sequence[np.ndarray], horizon: int) -> ChunkDataset:
    """Samples of every step with its action chunk a[t .. t+H-1] and the step's weight."""
    if len(weights) != len(demos) or any(len(w) != len(d) for w, d in zip(weights, demos)):
        raise ValueError("one weight per control step of every demo is needed")
    obs, target = [], []
    for d in demos:
        idx = np.minimum(np.arange(len(d))[:, None] + np.arange(horizon)[None, :], len(d) - 1)
        obs.append(d.obs)
        target.append(d.action[idx])
    episode = np.concatenate([np.full(len(d), i) for i, d in enumerate(demos)])
    return ChunkDataset(np.concatenate(obs), np.concatenate(target),
                        np.concatenate(weights).astype(np.float32), episode)


class ChunkPolicy(nn.Module):
    """An MLP from the normalised observation to the normalised action chunk; normalisation is part of
    the module (buffers), so a checkpoint is the whole policy."""

    def __init__(self, config: PolicyConfig, obs_mean: np.ndarray, obs_std: np.ndarray,
                 act_mean: np.ndarray, act_std: np.ndarray) -> None:
        super().__init__()
        self.config = config
        dims = [OBS_DIM] + [config.hidden] * config.layers
        body: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            body += [nn.Linear(a, b), nn.GELU()]
        self.net = nn.Sequential(*body, nn.Linear(dims[-1], config.horizon * ACT_DIM))
        for name, v in (("obs_mean", obs_mean), ("obs_std", obs_std), ("act_mean", act_mean), ("act_std", act_std)):
            self.register_buffer(name, torch.as_tensor(np.asarray(v, np.float32)))

    def normalised(self, obs: torch.Tensor) -> torch.Tensor:
        """The chunk in normalised action units, (B, H, ACT_DIM)."""
        z = self.net((obs - self.obs_mean) / self.obs_std)
        return z.view(len(obs), self.config.horizon, ACT_DIM)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The chunk of commands (record.command_vector's units)."""
        return self.normalised(obs) * self.act_std + self.act_mean

    def per_sample_nll(self, obs: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """-log pi(chunk | obs) up to constants: the mean L1 error of the normalised chunk, per sample."""
        return (self.normalised(obs) - (target - self.act_mean) / self.act_std).abs().mean(dim=(1, 2))


def make_policy(data: ChunkDataset, config: PolicyConfig) -> ChunkPolicy:
    """A fresh policy (seeded) whose normalisation comes from every sample, whatever its weight, so
    that all weightings of one demo set share the same input and output scales."""
    torch.manual_seed(config.seed)
    act = data.target.reshape(-1, ACT_DIM)
    return ChunkPolicy(config, data.obs.mean(0), data.obs.std(0) + 1e-3, act.mean(0), act.std(0) + 1e-3)


def weighted_loss(policy: ChunkPolicy, obs: torch.Tensor, target: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """The batch loss: per-sample NLL through the project's AW-BC loss, sum(w l) / sum(w) (eq. 6)."""
    return awbc.weighted_bc_loss(policy.per_sample_nll(obs, target), w)


def train_policy(data: ChunkDataset, config: PolicyConfig,
                 log: Callable[[int, float], None] | None = None) -> ChunkPolicy:
    """AdamW with cosine decay over `config.steps` batches drawn uniformly from every sample (so each
    weighting sees the same batches and differs only in the weights its loss applies)."""
    policy = make_policy(data, config)
    gen = torch.Generator().manual_seed(config.seed)
    obs, target, w = (torch.as_tensor(a) for a in (data.obs, data.target, data.weight))
    opt = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(config.steps, 1))
    for step in range(config.steps):
        idx = torch.randint(len(obs), (config.batch_size,), generator=gen)
        loss = weighted_loss(policy, obs[idx], target[idx], w[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if log is not None and (step % 500 == 0 or step == config.steps - 1):
            log(step, float(loss.detach()))
    return policy.eval()


def save_policy(policy: ChunkPolicy, path: str | Path) -> Path:
    """The checkpoint carries its config, as the model checkpoints do."""
    from arm_ros.core.atomic import atomic_path

    with atomic_path(path) as tmp:
        torch.save({"config": asdict(policy.config), "state": policy.state_dict()}, tmp)
    return Path(path)


def load_policy(path: str | Path) -> ChunkPolicy:
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    config = PolicyConfig(**ckpt["config"])
    s = ckpt["state"]
    policy = ChunkPolicy(config, s["obs_mean"], s["obs_std"], s["act_mean"], s["act_std"])
    policy.load_state_dict(s)
    return policy.eval()
