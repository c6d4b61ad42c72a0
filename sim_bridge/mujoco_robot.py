"""What the MuJoCo task environments share: element names and joint states from the model."""
from __future__ import annotations

import mujoco
import numpy as np

from fastadapt_ros.spaces import SpaceSpec

_FREE = int(mujoco.mjtJoint.mjJNT_FREE)
_BALL = int(mujoco.mjtJoint.mjJNT_BALL)
# Multi-element joints get one name per element; slide and hinge joints have one element.
_QPOS_PARTS = {_FREE: ("x", "y", "z", "qw", "qx", "qy", "qz"), _BALL: ("qw", "qx", "qy", "qz")}
_QVEL_PARTS = {_FREE: ("vx", "vy", "vz", "wx", "wy", "wz"), _BALL: ("wx", "wy", "wz")}


def _joint_element_names(model: mujoco.MjModel, prefix: str, parts: dict) -> list[str]:
    names = []
    for j in range(model.njnt):
        joint = model.joint(j).name
        sub = parts.get(int(model.jnt_type[j]))
        names += [f"{prefix}/{joint}/{p}" for p in sub] if sub else [f"{prefix}/{joint}"]
    return names


def qpos_names(model: mujoco.MjModel) -> list[str]:
    return _joint_element_names(model, "qpos", _QPOS_PARTS)


def qvel_names(model: mujoco.MjModel) -> list[str]:
    return _joint_element_names(model, "qvel", _QVEL_PARTS)


def actuator_spec(model: mujoco.MjModel) -> SpaceSpec:
    # An unnamed actuator (gymnasium's Ant) is named after the joint it drives.
    names = [model.actuator(i).name or model.joint(model.actuator_trnid[i, 0]).name for i in range(model.nu)]
    low, high = model.actuator_ctrlrange.T
    return SpaceSpec.box(names, low, high)


class MujocoRobotMixin:
    """Joint states of the non-free joints, as ``sensor_msgs/JointState`` reports them."""

    def joint_state(self):
        model, data = self.model, self.data
        names, positions, velocities = [], [], []
        for j in range(model.njnt):
            if int(model.jnt_type[j]) in _QPOS_PARTS:
                continue
            names.append(model.joint(j).name)
            positions.append(float(data.qpos[model.jnt_qposadr[j]]))
            velocities.append(float(data.qvel[model.jnt_dofadr[j]]))
        return names, positions, velocities

    @property
    def action_spec(self) -> SpaceSpec:
        return actuator_spec(self.model)

    @property
    def observation_spec(self) -> SpaceSpec:
        return SpaceSpec.box(self._observation_names(), -np.inf, np.inf)
