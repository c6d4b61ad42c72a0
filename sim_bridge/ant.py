"""AntDir and AntGoal, the meta-RL benchmarks of thesis section 6.3.3.

Both use gymnasium's Ant model with control cost 0.5 * |a|^2 and contact cost
5e-4 * |clip(cfrc_ext, -1, 1)|^2, without early termination; H = 200.
- AntDir: run forwards or backwards along x, reward = direction * x velocity + 1 - costs.
- AntGoal: reach a goal uniform in the disc of radius 3 (radius 3 * sqrt(u), so more goals lie
  far from the centre), reward = -|xy - goal|_1 - costs; the torso's x, y are observed.
- SparseAntGoal (HyperX, appendix D.3): the same goals, reward 1 - |xy - goal|_2 within
  distance 1 of the goal and -1 elsewhere, minus the costs.
"""
from __future__ import annotations

import abc

import numpy as np
from gymnasium.envs.mujoco.ant_v5 import AntEnv
from gymnasium.spaces import Box

from sim_bridge.mujoco_robot import MujocoRobotMixin, qpos_names, qvel_names
from sim_bridge.task_env import DirectionTaskMixin, TaskEnv

GOAL_DISC_RADIUS = 3.0
SURVIVE_REWARD = 1.0
#: Sparse AntGoal (HyperX, appendix D.3): goal-related reward only this close to the goal.
SPARSE_GOAL_RADIUS = 1.0


class _AntTaskEnv(MujocoRobotMixin, TaskEnv, AntEnv):
    horizon = 200
    default_episodes_per_task = 2
    #: Leading qpos elements left out of the observation (the torso's x, y for AntDir).
    hidden_qpos = 2

    def __init__(self):
        AntEnv.__init__(self, terminate_when_unhealthy=False, healthy_reward=0.0)
        size = len(self._observation_names())
        self.observation_space = Box(-np.inf, np.inf, shape=(size,), dtype=np.float64)

    def _observation_names(self) -> list[str]:
        bodies = [self.model.body(b).name or f"body{b}" for b in range(1, self.model.nbody)]
        forces = [f"cfrc_ext/{b}/{i}" for b in bodies for i in range(6)]
        return qpos_names(self.model)[self.hidden_qpos:] + qvel_names(self.model) + forces

    def _get_obs(self):
        forces = self.contact_forces[1:].ravel()
        return np.concatenate((self.data.qpos[self.hidden_qpos:], self.data.qvel, forces))

    @abc.abstractmethod
    def task_reward(self, xy_before: np.ndarray, xy_after: np.ndarray) -> float:
        """The task-dependent part of the reward."""

    def step(self, action):
        xy_before = self.data.body(self._main_body).xpos[:2].copy()
        self.do_simulation(action, self.frame_skip)
        xy_after = self.data.body(self._main_body).xpos[:2].copy()
        costs = self.control_cost(action) + self.contact_cost
        reward = self.task_reward(xy_before, xy_after) - costs
        info = {"x_position": float(xy_after[0]), "y_position": float(xy_after[1])}
        return self._get_obs(), reward, False, False, info


class AntDir(DirectionTaskMixin, _AntTaskEnv):
    env_id = "AntDir"
    def task_reward(self, xy_before, xy_after) -> float:
        return self._direction * (xy_after[0] - xy_before[0]) / self.dt + SURVIVE_REWARD


class AntGoal(_AntTaskEnv):
    env_id = "AntGoal"
    task_names = ("goal_x", "goal_y")
    hidden_qpos = 0

    def __init__(self):
        super().__init__()
        self._goal = np.array([GOAL_DISC_RADIUS, 0.0])

    def sample_task(self, rng: np.random.Generator) -> np.ndarray:
        angle = rng.uniform(0.0, 2.0 * np.pi)
        radius = GOAL_DISC_RADIUS * np.sqrt(rng.uniform())
        return np.array([radius * np.cos(angle), radius * np.sin(angle)])

    def set_task(self, task, check_support: bool = True) -> None:
        task = self._check_task(task, 2)
        if check_support and np.linalg.norm(task) > GOAL_DISC_RADIUS + 1e-9:
            raise ValueError(f"AntGoal goal {task} lies outside the disc of radius {GOAL_DISC_RADIUS}")
        self._goal = task

    def get_task(self) -> np.ndarray:
        return self._goal.copy()

    def task_reward(self, xy_before, xy_after) -> float:
        return -float(np.abs(xy_after - self._goal).sum())


class SparseAntGoal(AntGoal):
    env_id = "SparseAntGoal"

    def task_reward(self, xy_before, xy_after) -> float:
        distance = float(np.linalg.norm(xy_after - self._goal))
        return 1.0 - distance if distance <= SPARSE_GOAL_RADIUS else -SPARSE_GOAL_RADIUS
