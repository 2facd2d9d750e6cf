"""`arm sim record`: scripted ALOHA episodes (arm_ros.sim.tasks) to rosbag2 MCAP plus ground truth.

Each episode is a rosbag2 directory with real Trossen ALOHA topic names (`trossen_aloha` preset):
three cameras (raw rgb8 Image or JPEG CompressedImage at `camera_hz`) and the two follower arms'
JointState at 50 Hz, the task's instruction in metadata.yaml's custom_data; beside it
`<episode>.truth.json`, a labels file (`arm_ros.labels`) with the sim's dense progress added, and with `policy_data` `<episode>.policy.npz`: per control step the
observed joint state, grip-site poses and cube pose, and the scripted command (grip-site targets and
grippers) with the joint action it became, for training policies on the demos (the AW-BC
experiment, `arm_ros.sim.policy`).
"""
from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from arm_ros.core.atomic import atomic_path
from arm_ros.core.labels import LABELS_FORMAT, labels_from_progress
from arm_ros.core.time import NS

JOINT_NAMES = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper",
               "left_finger", "right_finger")
START_NS = 1_700_000_000 * NS  # sim episodes are stamped from this instant
EVAL_SEED_START = 1000  # seeds from here on are kept for external evaluation
POLICY_FIELDS = ("qpos", "ee", "cube", "command", "action")  # the policy sidecar's per-step arrays


@dataclass(frozen=True)
class EpisodeSpec:
    name: str
    seed: int
    variant: str
    slowdown: float = 1.5
    camera_hz: float = 10.0
    width: int = 640
    height: int = 480
    image_format: str = "jpeg"  # "jpeg" (CompressedImage) or "raw" (rgb8 Image)
    jpeg_quality: int = 85
    rig: str = "default"  # camera placement, a key of arm_ros.sim.scene.RIGS
    task: str = "transfer"  # a key of arm_ros.sim.tasks.TASKS
    warp: float = 1.0  # the timeline's rate redrawn every sim second in [1/warp, warp] (arm_ros.sim.warp)
    policy_data: bool = False  # also write <episode>.policy.npz (states, cube pose, actions per control step)


def _make_env(rig: str = "default", task: str = "transfer"):
    from dm_control import mujoco
    from dm_control.rl import control
    from gym_aloha.constants import DT
    from gym_aloha.tasks import sim

    from arm_ros.sim.scene import model_path
    from arm_ros.sim.tasks import get_task

    sim_task = get_task(task)

    class RecordingTask(getattr(sim, sim_task.env_task)):
        """gym-aloha's task (physics, reset and reward unchanged) minus its three renders per step."""

        def get_observation(self, physics):
            return {"qpos": self.get_qpos(physics)}

    physics = mujoco.Physics.from_xml_path(str(model_path(rig, sim_task.xml)))
    env = control.Environment(physics, RecordingTask(), float("inf"), control_timestep=DT,
                              n_sub_steps=None, flat_observation=False)
    return env, DT


def write_joints(writer, preset, env, qpos: np.ndarray, t_ns: int) -> None:
    """Both follower arms' JointState (6 joints, gripper, two finger joints) at t_ns."""
    from arm_ros.io.writer import joint_state_msg
    from arm_ros.sim.ik import ARM_QPOS

    obs_qpos = env.task.get_qpos(env.physics)
    for arm, src in enumerate(preset.state):
        a = slice(0, 7) if arm == 0 else slice(7, 14)
        fingers = qpos[ARM_QPOS[arm].stop:ARM_QPOS[arm].stop + 2]
        writer.write(src.topic, t_ns, joint_state_msg(t_ns, JOINT_NAMES, [*obs_qpos[a], *fingers]))


def write_frames(writer, preset, physics, spec: EpisodeSpec, t_ns: int) -> None:
    """One frame of each camera, rendered now, as JPEG CompressedImage or rgb8 Image."""
    from arm_ros.io.writer import compressed_msg, image_msg
    from arm_ros.sim.scene import CAMERAS

    for cam, cam_name in CAMERAS.items():
        rgb = physics.render(spec.height, spec.width, camera_id=cam_name)
        base = preset.cameras[cam]
        if spec.image_format == "jpeg":
            writer.write(f"{base}/compressed", t_ns, compressed_msg(t_ns, rgb, "jpeg", spec.jpeg_quality))
        else:
            writer.write(base, t_ns, image_msg(t_ns, rgb, "rgb8"))


def timeline_action(timelines: dict, commands: dict, ik, qpos: np.ndarray, state: dict, t: float) -> np.ndarray:
    """The joint-space action at time t: each arm's timeline target through the IK (updates `commands`)."""
    from arm_ros.sim.ik import ARM_QPOS

    action = np.zeros(14)
    for arm in (0, 1):
        pos, rot, g = timelines[arm].command(t, state, *commands[arm])
        commands[arm] = (pos, rot, g)
        q = ik.solve(qpos, arm, pos, rot.as_matrix())
        qpos[ARM_QPOS[arm]] = q
        action[7 * arm: 7 * arm + 6] = q
        action[7 * arm + 6] = g
    return action


def _summary(spec: EpisodeSpec, sim: Simulated) -> dict:
    """The truth sidecar: a labels file (tick_ns, labels, progress, success, task) plus the sim's details,
    among them `warp_rates` (the timeline's rate in each sim second, all 1 without a warp) and the task's
    extra truth (the long task's `stage_starts`)."""
    from arm_ros.sim.tasks import get_task

    n_steps, dt, progress = sim.n_steps, sim.dt, sim.progress
    tick_steps = np.arange(0, n_steps + 1, int(round(1 / dt)))
    ticks = progress[tick_steps]
    rates = sim.warp.rates if sim.warp is not None else (1.0,) * max(1, int(np.ceil(n_steps * dt - 1e-9)))
    return {
        "format": LABELS_FORMAT,
        "episode": spec.name,
        "source": "sim",
        "task": get_task(spec.task).instruction,
        "tick_ns": [START_NS + round(s * dt * NS) for s in tick_steps],
        "labels": labels_from_progress(ticks).tolist(),
        "progress": ticks.round(4).tolist(),
        "success": bool(progress[-1] >= 1.0),
        "sim": {**asdict(spec), "control_hz": 1 / dt, "duration_s": n_steps * dt, **sim.extra,
                "warp_rates": [round(r, 4) for r in rates], "dense_progress": progress.round(4).tolist()},
    }


def pose_vector(pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """A grip-site pose as 9 numbers: position and the rotation matrix's first two columns (continuous,
    unlike Euler angles or a quaternion's sign, so a network can regress it)."""
    return np.concatenate([pos, rot[:, 0], rot[:, 1]])


def command_vector(commands: dict) -> np.ndarray:
    """Both arms' commands (grip-site target, gripper) as 20 numbers: per arm pose_vector and gripper."""
    return np.concatenate([np.r_[pose_vector(pos, rot.as_matrix()), g]
                           for pos, rot, g in (commands[0], commands[1])])


def write_policy_data(path: Path, spec: EpisodeSpec, dt: float, rows: dict[str, list],
                       progress: np.ndarray) -> None:
    """`<episode>.policy.npz`, one row per control step (the joint stream's stamps, START_NS + step * dt):
    `qpos` (14, gym-aloha's observation), `ee` (18, both grip sites' pose_vector), `cube` (7, position
    + wxyz quaternion: privileged state), `command` (20, command_vector) and `action` (14, the joint
    action the IK made of it; the last step, which sends none, repeats the one before), `progress`
    (the sim's dense ground truth), with the episode's `variant` and `seed`."""
    arrays = {k: np.array(v + (v[-1:] if k in ("command", "action") else []), np.float32) for k, v in rows.items()}
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, t_s=np.arange(len(rows["qpos"])) * dt, progress=progress,
                            variant=np.array(spec.variant), seed=np.array(spec.seed), **arrays)


def reset_env(rig: str, seed: int, task: str = "transfer"):  # noqa: ANN201 - dm_control and IK objects
    """gym-aloha's env of `task` on `rig`, reset to seed's object poses, and the IK on its model: (env, dt, ik)."""
    from gym_aloha.tasks.sim import BOX_POSE
    from gym_aloha.utils import sample_box_pose, sample_insertion_pose

    from arm_ros.sim.ik import ArmIK
    from arm_ros.sim.tasks import get_task

    env, dt = _make_env(rig, task)
    BOX_POSE[0] = (np.concatenate(sample_insertion_pose(seed)) if get_task(task).env_task == "InsertionTask"
                   else sample_box_pose(seed))
    env.reset()
    return env, dt, ArmIK(env.physics.model.ptr)


def start_episode(spec: EpisodeSpec):  # noqa: ANN201 - dm_control and IK objects
    """The episode's env reset to its seed's object poses, the IK, both arms' timelines with their starting
    commands, and the number of control steps: (env, dt, ik, timelines, commands, n_steps)."""
    from arm_ros.sim.tasks import get_task
    from arm_ros.sim.warp import draw_warp

    env, dt, ik = reset_env(spec.rig, spec.seed, spec.task)
    timelines, commands = get_task(spec.task).driver.timelines(
        spec.variant, spec.slowdown, np.random.RandomState(spec.seed), ik, env.physics.data.qpos.copy())
    duration = max(t.end_t for t in timelines.values())
    warp = draw_warp(spec.seed, spec.warp, duration)
    for timeline in timelines.values():
        timeline.clock = warp
    return env, dt, ik, timelines, commands, int(round(duration / dt))


@dataclass
class Simulated:
    """What one episode's physics gave: the dense progress, the per-step truth arrays it came from and
    the task's extra truth (the long task's stage starts), the policy sidecar's rows, the number of
    control steps, the control period and the warp."""

    progress: np.ndarray
    truth: dict[str, np.ndarray]
    extra: dict
    rows: dict[str, list]
    n_steps: int
    dt: float
    warp: object


def simulate(spec: EpisodeSpec, on_step: Callable | None = None) -> Simulated:
    """Step one episode's physics; `on_step(step, t_ns, env, qpos)` runs at each control step before its
    action (the recorder writes the bag there; without it nothing is rendered)."""
    from arm_ros.sim.tasks import get_task

    task = get_task(spec.task).driver
    env, dt, ik, timelines, commands, n_steps = start_episode(spec)
    physics = env.physics
    truth: dict[str, list] = {}
    rows: dict[str, list] = {k: [] for k in POLICY_FIELDS}  # the policy sidecar: what was seen, what was done
    for step in range(n_steps + 1):
        qpos = physics.data.qpos.copy()
        state = task.state(physics)
        # ground truth and the robot's own streams, at the instant before this control step
        ee = [ik.site_pose(qpos, arm) for arm in (0, 1)]
        for key, v in task.observe(physics, state, ee).items():
            truth.setdefault(key, []).append(v)
        obj = physics.named.data.qpos[task.OBJECT_JOINT].copy()
        for key, v in (("qpos", env.task.get_qpos(physics)), ("cube", obj),
                       ("ee", np.concatenate([pose_vector(*e) for e in ee]))):
            rows[key].append(v)
        if on_step is not None:
            on_step(step, START_NS + round(step * dt * NS), env, qpos)
        if step == n_steps:
            break
        rows["action"].append(timeline_action(timelines, commands, ik, qpos, state, step * dt))
        rows["command"].append(command_vector(commands))
        env.step(rows["action"][-1])
    arrays = {k: np.array(v) for k, v in truth.items()}
    progress, extra = task.progress(arrays)
    return Simulated(progress, arrays, extra, rows, n_steps, dt, timelines[0].clock)


def record_episode(spec: EpisodeSpec, out_dir: str | Path) -> dict:
    """Simulate and record one episode; return its summary (also written in the truth sidecar)."""
    from gym_aloha.constants import DT

    from arm_ros.core.presets import load_preset
    from arm_ros.io.writer import BagWriter
    from arm_ros.sim.tasks import get_task

    out_dir = Path(out_dir)
    preset = load_preset("trossen_aloha")
    next_frame = [0.0]  # cameras render at the first control step at or after each frame time
    custom = {"task": get_task(spec.task).instruction}
    with BagWriter(out_dir / spec.name, "mcap", custom_data=custom) as writer:
        def write(step: int, t_ns: int, env, qpos: np.ndarray) -> None:
            write_joints(writer, preset, env, qpos, t_ns)
            if step * DT >= next_frame[0] - 1e-9:
                next_frame[0] += 1 / spec.camera_hz
                write_frames(writer, preset, env.physics, spec, t_ns)

        sim = simulate(spec, write)
    summary = _summary(spec, sim)
    if spec.policy_data:
        write_policy_data(out_dir / f"{spec.name}.policy.npz", spec, sim.dt, sim.rows, sim.progress)
    with atomic_path(out_dir / f"{spec.name}.truth.json") as tmp:
        tmp.write_text(json.dumps(summary))
    return summary


def plan(n_episodes: int, seed_start: int, variants: list[str], slowdown: tuple[float, float],
         task: str = "transfer", **kwargs) -> list[EpisodeSpec]:
    """Episode specs: variants cycle in order, slowdown drawn per seed from the given range."""
    from arm_ros.sim.tasks import get_task

    specs = []
    for i in range(n_episodes):
        seed = seed_start + i
        rng = np.random.RandomState(seed + 7919)
        variant = variants[i % len(variants)]
        specs.append(EpisodeSpec(name=get_task(task).bag_name(seed, variant), seed=seed, variant=variant,
                                 slowdown=round(float(rng.uniform(*slowdown)), 3), task=task, **kwargs))
    return specs


def record_all(specs: list[EpisodeSpec], out_dir: str | Path, workers: int = 2) -> Iterator[dict]:
    """Record episodes in `workers` processes, yielding summaries as they finish. The workers are spawned,
    not forked: a fork of a caller with threads running (torch's pool, a test runner's) can deadlock."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if workers <= 1:
        for spec in specs:
            yield record_episode(spec, out_dir)
        return
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(record_episode, spec, out_dir) for spec in specs]
        for fut in futures:
            yield fut.result()
