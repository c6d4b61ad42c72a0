"""HumanoidDir, the meta-RL benchmark of thesis section 6.3.3: run forwards or backwards.

The thesis has two tasks, direction +1 and -1 along x ("there are only two tasks"); the
benchmark code it ran (PEARL's ``humanoid_dir``, which variBAD's copies) draws a direction angle
uniformly in [0, 2π) instead. Here are the thesis's two, with that code's step on gymnasium's
Humanoid (v5 model, MuJoCo 3):

- reward: 0.25 * direction * (centre-of-mass x after - before) / the physics timestep (1.25 x the
  velocity, since a step is five timesteps), + 5 alive, - 0.1 |ctrl|², - min(5e-7 |cfrc_ext|², 10);
- actions in [-1, 1], scaled to the actuators' [-0.4, 0.4];
- observation (376): joint positions without the root x, y; joint velocities; every body's
  inertia (cinert, 10 each) and velocity (cvel, 6 each); actuator forces per joint; external
  contact forces per body (cfrc_ext, 6 each);
- the episode terminates when the torso's height leaves [1, 2] m (it fell, or flew), else runs
  H = 200 steps.
"""
from __future__ import annotations

import numpy as np
from gymnasium.envs.mujoco.humanoid_v5 import HumanoidEnv
from gymnasium.spaces import Box

from fastadapt_ros.spaces import SpaceSpec
from sim_bridge.mujoco_robot import MujocoRobotMixin, qpos_names, qvel_names
from sim_bridge.task_env import DirectionTaskMixin, TaskEnv

ALIVE_BONUS = 5.0
VELOCITY_WEIGHT = 0.25  # per physics timestep: see the module docstring
CTRL_COST_WEIGHT = 0.1
IMPACT_COST_WEIGHT = 0.5e-6
MAX_IMPACT_COST = 10.0
HEALTHY_HEIGHT = (1.0, 2.0)


class HumanoidDir(DirectionTaskMixin, MujocoRobotMixin, TaskEnv, HumanoidEnv):
    """Run forwards (direction +1) or backwards (-1) along x."""

    env_id = "HumanoidDir"
    horizon = 200
    default_episodes_per_task = 2
    terminates_early = True

    def __init__(self):
        super().__init__()
        self._action_scale = self.model.actuator_ctrlrange[:, 1].copy()
        self.observation_space = Box(-np.inf, np.inf, shape=(len(self._observation_names()),), dtype=np.float64)

    def _observation_names(self) -> list[str]:
        model = self.model
        bodies = [model.body(b).name or f"body{b}" for b in range(model.nbody)]
        per_body = lambda field, n: [f"{field}/{b}/{i}" for b in bodies for i in range(n)]  # noqa: E731
        dofs = [name.removeprefix("qvel/") for name in qvel_names(model)]
        return (qpos_names(model)[2:] + qvel_names(model) + per_body("cinert", 10) + per_body("cvel", 6)
                + [f"qfrc_actuator/{dof}" for dof in dofs] + per_body("cfrc_ext", 6))

    @property
    def action_spec(self) -> SpaceSpec:
        """The actuators, each in [-1, 1] (the step scales them to their control range)."""
        return SpaceSpec.box(super().action_spec.names, -np.ones(self.model.nu), np.ones(self.model.nu))

    def _get_obs(self):
        data = self.data
        return np.concatenate((data.qpos[2:], data.qvel, data.cinert.ravel(), data.cvel.ravel(),
                               data.qfrc_actuator, data.cfrc_ext.ravel()))

    def _centre_of_mass_x(self) -> float:
        mass = self.model.body_mass
        return float(mass @ self.data.xipos[:, 0] / mass.sum())

    def step(self, action):
        x_before = self._centre_of_mass_x()
        self.do_simulation(np.asarray(action, dtype=np.float64) * self._action_scale, self.frame_skip)
        x_after = self._centre_of_mass_x()
        data = self.data
        velocity_reward = VELOCITY_WEIGHT * self._direction * (x_after - x_before) / self.model.opt.timestep
        ctrl_cost = CTRL_COST_WEIGHT * float(np.square(data.ctrl).sum())
        impact_cost = min(IMPACT_COST_WEIGHT * float(np.square(data.cfrc_ext).sum()), MAX_IMPACT_COST)
        reward = velocity_reward - ctrl_cost - impact_cost + ALIVE_BONUS
        height = float(data.qpos[2])
        terminated = not HEALTHY_HEIGHT[0] <= height <= HEALTHY_HEIGHT[1]
        info = {"x_position": x_after, "reward_velocity": velocity_reward, "reward_ctrl": -ctrl_cost,
                "reward_impact": -impact_cost}
        return self._get_obs(), reward, terminated, False, info
