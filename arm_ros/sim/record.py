"""`arm sim record`: scripted ALOHA transfer-cube episodes to rosbag2 MCAP plus ground truth.

Each episode is a rosbag2 directory with real Trossen ALOHA topic names (`trossen_aloha` preset):
three cameras (raw rgb8 Image or JPEG CompressedImage at `camera_hz`) and the two follower arms'
JointState at 50 Hz; beside it `<episode>.truth.json`, a labels file (`arm_ros.labels`) with the
sim's dense progress added, and with `policy_data` `<episode>.policy.npz`: per control step the
observed joint state, grip-site poses and cube pose, and the scripted command (grip-site targets and
grippers) with the joint action it became, for training policies on the demos (the AW-BC
experiment, `arm_ros.sim.policy`).
"""
from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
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
    warp: float = 1.0  # the timeline's rate redrawn every sim second in [1/warp, warp] (arm_ros.sim.warp)
    policy_data: bool = False  # also write <episode>.policy.npz (states, cube pose, actions per control step)


def _make_env(rig: str = "default"):
    from dm_control import mujoco
    from dm_control.rl import control
    from gym_aloha.constants import DT
    from gym_aloha.tasks.sim import TransferCubeTask

    from arm_ros.sim.scene import model_path

    class RecordingTask(TransferCubeTask):
        """gym-aloha's task (physics, reset and reward unchanged) minus its three renders per step."""

        def get_observation(self, physics):
            return {"qpos": self.get_qpos(physics)}

    physics = mujoco.Physics.from_xml_path(str(model_path(rig)))
    env = control.Environment(physics, RecordingTask(), float("inf"), control_timestep=DT,
                              n_sub_steps=None, flat_observation=False)
    return env, DT


def _timelines(variant: str, slowdown: float, rng: np.random.RandomState, ik, qpos0: np.ndarray):
    """Both arms' scripted timelines and their starting commands (grip-site pose, gripper)."""
    from scipy.spatial.transform import Rotation

    from arm_ros.sim import script

    poses = [ik.site_pose(qpos0, arm) for arm in (0, 1)]
    side = {0: Rotation.from_matrix(poses[0][1]), 1: Rotation.from_matrix(poses[1][1])}
    pick = side[1] * Rotation.from_euler("y", 60, degrees=True)  # right gripper tilted down to pick
    right_segments, left_segments = script.build(variant, rng, slowdown)
    # the left gripper turns its fingers vertical so they pinch the cube's top and bottom faces,
    # clear of the right gripper's fingers on its sides
    handover = side[0] * Rotation.from_euler("x", 90, degrees=True)
    timelines = {
        1: script.ArmTimeline(right_segments, {
            "pick": lambda s: pick,
            "pick_aligned": lambda s: Rotation.from_euler("z", s["cube_yaw"]) * pick}),
        0: script.ArmTimeline(left_segments, {"side": lambda s: handover}),
    }
    return timelines, {arm: (poses[arm][0], side[arm], 0.5) for arm in (0, 1)}


def _write_joints(writer, preset, env, qpos: np.ndarray, t_ns: int) -> None:
    """Both follower arms' JointState (6 joints, gripper, two finger joints) at t_ns."""
    from arm_ros.io.writer import joint_state_msg
    from arm_ros.sim.ik import ARM_QPOS

    obs_qpos = env.task.get_qpos(env.physics)
    for arm, src in enumerate(preset.state):
        a = slice(0, 7) if arm == 0 else slice(7, 14)
        fingers = qpos[ARM_QPOS[arm].stop:ARM_QPOS[arm].stop + 2]
        writer.write(src.topic, t_ns, joint_state_msg(t_ns, JOINT_NAMES, [*obs_qpos[a], *fingers]))


def _write_frames(writer, preset, physics, spec: EpisodeSpec, t_ns: int) -> None:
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


def _action(timelines: dict, commands: dict, ik, qpos: np.ndarray, state: dict, t: float) -> np.ndarray:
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


def _summary(spec: EpisodeSpec, progress: np.ndarray, n_steps: int, dt: float, warp) -> dict:
    """The truth sidecar: a labels file (tick_ns, labels, progress, success) plus the sim's details, among
    them `warp_rates`: the timeline's rate in each sim second (all 1 without a warp)."""
    tick_steps = np.arange(0, n_steps + 1, int(round(1 / dt)))
    rates = warp.rates if warp is not None else (1.0,) * max(1, int(np.ceil(n_steps * dt - 1e-9)))
    ticks = progress[tick_steps]
    return {
        "format": LABELS_FORMAT,
        "episode": spec.name,
        "source": "sim",
        "tick_ns": [START_NS + round(s * dt * NS) for s in tick_steps],
        "labels": labels_from_progress(ticks).tolist(),
        "progress": ticks.round(4).tolist(),
        "success": bool(progress[-1] >= 1.0),
        "sim": {**asdict(spec), "control_hz": 1 / dt, "duration_s": n_steps * dt,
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


def _write_policy_data(path: Path, spec: EpisodeSpec, dt: float, rows: dict[str, list],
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


def reset_env(rig: str, seed: int):  # noqa: ANN201 - dm_control and IK objects
    """gym-aloha's env on `rig`, reset to seed's cube pose, and the IK on its model: (env, dt, ik)."""
    from gym_aloha.tasks.sim import BOX_POSE
    from gym_aloha.utils import sample_box_pose

    from arm_ros.sim.ik import ArmIK

    env, dt = _make_env(rig)
    BOX_POSE[0] = sample_box_pose(seed)
    env.reset()
    return env, dt, ArmIK(env.physics.model.ptr)


def start_episode(spec: EpisodeSpec):  # noqa: ANN201 - dm_control and IK objects
    """The episode's env reset to its seed's cube pose, the IK, both arms' timelines with their starting
    commands, and the number of control steps: (env, dt, ik, timelines, commands, n_steps)."""
    env, dt, ik = reset_env(spec.rig, spec.seed)
    from arm_ros.sim.warp import draw_warp

    timelines, commands = _timelines(spec.variant, spec.slowdown, np.random.RandomState(spec.seed), ik,
                                     env.physics.data.qpos.copy())
    duration = max(t.end_t for t in timelines.values())
    warp = draw_warp(spec.seed, spec.warp, duration)
    for timeline in timelines.values():
        timeline.clock = warp
    return env, dt, ik, timelines, commands, int(round(duration / dt))


@dataclass
class Simulated:
    """What one episode's physics gave: the dense progress, the per-step truth arrays it came from,
    the policy sidecar's rows, the number of control steps, the control period and the warp."""

    progress: np.ndarray
    truth: dict[str, np.ndarray]
    rows: dict[str, list]
    n_steps: int
    dt: float
    warp: object


def simulate(spec: EpisodeSpec, on_step: Callable | None = None) -> Simulated:
    """Step one episode's physics; `on_step(step, t_ns, env, qpos)` runs at each control step before its
    action (the recorder writes the bag there; without it nothing is rendered)."""
    from arm_ros.sim import script
    from arm_ros.sim.truth import contact_flags, dense_progress

    env, dt, ik, timelines, commands, n_steps = start_episode(spec)
    physics = env.physics
    truth: dict[str, list] = {"flags": [], "cube": [], "grip": []}
    rows: dict[str, list] = {k: [] for k in POLICY_FIELDS}  # the policy sidecar: what was seen, what was done
    for step in range(n_steps + 1):
        qpos = physics.data.qpos.copy()
        box = physics.named.data.qpos["red_box_joint"]
        state = {"cube": box[:3].copy(), "cube_yaw": script.cube_yaw(box[3:7])}
        # ground truth and the robot's own streams, at the instant before this control step
        truth["flags"].append(contact_flags(physics))
        truth["cube"].append(state["cube"])
        ee = [ik.site_pose(qpos, arm) for arm in (0, 1)]
        truth["grip"].append(ee[1][0])
        for key, v in (("qpos", env.task.get_qpos(physics)), ("cube", box.copy()),
                       ("ee", np.concatenate([pose_vector(*e) for e in ee]))):
            rows[key].append(v)
        if on_step is not None:
            on_step(step, START_NS + round(step * dt * NS), env, qpos)
        if step == n_steps:
            break
        rows["action"].append(_action(timelines, commands, ik, qpos, state, step * dt))
        rows["command"].append(command_vector(commands))
        env.step(rows["action"][-1])
    arrays = {k: np.array(v) for k, v in truth.items()}
    progress = dense_progress(arrays["flags"], arrays["cube"], arrays["grip"])
    return Simulated(progress, arrays, rows, n_steps, dt, timelines[0].clock)


def record_episode(spec: EpisodeSpec, out_dir: str | Path) -> dict:
    """Simulate and record one episode; return its summary (also written in the truth sidecar)."""
    from gym_aloha.constants import DT

    from arm_ros.core.presets import load_preset
    from arm_ros.io.writer import BagWriter

    out_dir = Path(out_dir)
    preset = load_preset("trossen_aloha")
    next_frame = [0.0]  # cameras render at the first control step at or after each frame time
    with BagWriter(out_dir / spec.name, "mcap") as writer:
        def write(step: int, t_ns: int, env, qpos: np.ndarray) -> None:
            _write_joints(writer, preset, env, qpos, t_ns)
            if step * DT >= next_frame[0] - 1e-9:
                next_frame[0] += 1 / spec.camera_hz
                _write_frames(writer, preset, env.physics, spec, t_ns)

        sim = simulate(spec, write)
    summary = _summary(spec, sim.progress, sim.n_steps, sim.dt, sim.warp)
    if spec.policy_data:
        _write_policy_data(out_dir / f"{spec.name}.policy.npz", spec, sim.dt, sim.rows, sim.progress)
    with atomic_path(out_dir / f"{spec.name}.truth.json") as tmp:
        tmp.write_text(json.dumps(summary))
    return summary


def plan(n_episodes: int, seed_start: int, variants: list[str], slowdown: tuple[float, float],
         **kwargs) -> list[EpisodeSpec]:
    """Episode specs: variants cycle in order, slowdown drawn per seed from the given range."""
    specs = []
    for i in range(n_episodes):
        seed = seed_start + i
        rng = np.random.RandomState(seed + 7919)
        specs.append(EpisodeSpec(name=f"episode_{seed:04d}_{variants[i % len(variants)]}", seed=seed,
                                 variant=variants[i % len(variants)],
                                 slowdown=round(float(rng.uniform(*slowdown)), 3), **kwargs))
    return specs


def record_all(specs: list[EpisodeSpec], out_dir: str | Path, workers: int = 2) -> Iterator[dict]:
    """Record episodes in `workers` processes, yielding summaries as they finish."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if workers <= 1:
        for spec in specs:
            yield record_episode(spec, out_dir)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(record_episode, spec, out_dir) for spec in specs]
        for fut in futures:
            yield fut.result()
