"""Damped-least-squares IK for the two ViperX arms: grip-site pose -> the arm's 6 joint targets.

gym-aloha's end-effector (mocap) variant raises NotImplementedError, so the scripted episodes
command the joint-space task through this IK instead.
"""
from __future__ import annotations

import mujoco
import numpy as np

from arm_ros.sim.scene import GRIP_SITES

ARM_QPOS = (slice(0, 6), slice(8, 14))  # left, right arm joints in qpos (and qvel: no free joints before)


class ArmIK:
    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.sites = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, s) for s in GRIP_SITES]
        self.jnt_range = [model.jnt_range[:6].copy(), model.jnt_range[8:14].copy()]
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def site_pose(self, qpos: np.ndarray, arm: int) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation matrix of the arm's grip site at `qpos`."""
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        site = self.sites[arm]
        return self.data.site_xpos[site].copy(), self.data.site_xmat[site].reshape(3, 3).copy()

    def solve(self, qpos: np.ndarray, arm: int, pos: np.ndarray, rot: np.ndarray,
              iters: int = 40, damping: float = 0.05, rot_weight: float = 0.3) -> np.ndarray:
        """Joint angles of `arm` that put its grip site at (pos, rot), warm-started from qpos."""
        m, d, site, cols = self.model, self.data, self.sites[arm], ARM_QPOS[arm]
        d.qpos[:] = qpos
        target_quat = np.zeros(4)
        mujoco.mju_mat2Quat(target_quat, rot.ravel())
        quat, err_rot = np.zeros(4), np.zeros(3)
        for _ in range(iters):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            err_pos = pos - d.site_xpos[site]
            mujoco.mju_mat2Quat(quat, d.site_xmat[site])
            mujoco.mju_subQuat(err_rot, target_quat, quat)  # in the site frame
            err_rot_world = d.site_xmat[site].reshape(3, 3) @ err_rot
            err = np.concatenate([err_pos, rot_weight * err_rot_world])
            if np.linalg.norm(err_pos) < 1e-4 and np.linalg.norm(err_rot) < 1e-3:
                break
            mujoco.mj_jacSite(m, d, self._jacp, self._jacr, site)
            jac = np.vstack([self._jacp[:, cols], rot_weight * self._jacr[:, cols]])
            step = jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(6), err)
            d.qpos[cols] = np.clip(d.qpos[cols] + np.clip(step, -0.2, 0.2), *self.jnt_range[arm].T)
        return d.qpos[cols].copy()
