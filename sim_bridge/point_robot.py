"""2D navigation: a point robot starts at the origin and moves by its action, clipped to
[-0.1, 0.1] per axis, towards a goal it does not observe.

- ``SparsePointRobot`` (thesis section 6.3.2): the goal is uniform on the upper half of the unit
  circle; the reward is sparse, 1 - distance within ``GOAL_RADIUS`` of the goal (so it grows
  towards the goal), 0 elsewhere; each step's info has the dense reward, minus the distance.
- ``Navigation2D`` (thesis section 5.3, from Finn et al. 2017): the goal is uniform in
  [-0.5, 0.5]^2 and the reward is minus the distance to it. Finn et al.'s version ends an
  episode within 0.01 of the goal on both axes; here every episode has its 100 steps, as all
  task distributions here do (rollouts share their boundaries), which costs an agent that stays
  at the goal under 0.014 per remaining step.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from fastadapt_ros.spaces import SpaceSpec
from sim_bridge.task_env import ArrayTaskEnv, BatchedDynamics

GOAL_RADIUS = 0.2
MAX_STEP = 0.1


def sparse_goal_reward(positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
    distance = np.hypot(positions[..., 0] - goals[..., 0], positions[..., 1] - goals[..., 1])
    return np.where(distance <= GOAL_RADIUS, 1.0 - distance, 0.0)


def dense_goal_reward(positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
    return -np.hypot(positions[..., 0] - goals[..., 0], positions[..., 1] - goals[..., 1])


class _PointRobotDynamics(BatchedDynamics):
    #: The reward at positions [N, 2] for goals [N, 2].
    reward: staticmethod

    def reset(self, tasks: np.ndarray) -> np.ndarray:
        self._goals = np.asarray(tasks, dtype=np.float64)
        self._positions = np.zeros_like(self._goals)
        return self._positions.astype(np.float32)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._positions = self._positions + np.clip(np.asarray(actions, dtype=np.float64), -MAX_STEP, MAX_STEP)
        return self._positions.astype(np.float32), self.reward(self._positions, self._goals)


class SparsePointRobotDynamics(_PointRobotDynamics):
    reward = staticmethod(sparse_goal_reward)

    def infos(self) -> dict[str, np.ndarray]:
        return {"dense_reward": dense_goal_reward(self._positions, self._goals)}


class Navigation2DDynamics(_PointRobotDynamics):
    reward = staticmethod(dense_goal_reward)


class _PointRobot(ArrayTaskEnv):
    #: Simulated seconds per step (for /clock).
    dt = 1.0
    horizon = 100
    task_names = ("goal_x", "goal_y")

    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-MAX_STEP, MAX_STEP, shape=(2,), dtype=np.float32)
        self._goal = np.array([1.0, 0.0])

    @property
    def observation_spec(self) -> SpaceSpec:
        return SpaceSpec.box(("x", "y"), -np.inf, np.inf)

    @property
    def action_spec(self) -> SpaceSpec:
        return SpaceSpec.box(("dx", "dy"), -MAX_STEP, MAX_STEP)

    def get_task(self) -> np.ndarray:
        return self._goal.copy()


class SparsePointRobot(_PointRobot):
    env_id = "SparsePointRobot"
    Dynamics = SparsePointRobotDynamics
    default_episodes_per_task = 3
    reports_dense_reward = True

    def sample_task(self, rng: np.random.Generator) -> np.ndarray:
        angle = rng.uniform(0.0, np.pi)
        return np.array([np.cos(angle), np.sin(angle)])

    def set_task(self, task, check_support: bool = True) -> None:
        task = self._check_task(task, 2)
        if check_support and (not np.isclose(np.linalg.norm(task), 1.0, atol=1e-6) or task[1] < -1e-9):
            raise ValueError(f"SparsePointRobot goal {task} is not on the upper unit semicircle")
        self._goal = task


class Navigation2D(_PointRobot):
    env_id = "Navigation2D"
    Dynamics = Navigation2DDynamics
    #: As the thesis evaluates CAVIA and MAML: 20 episodes before the inner step, 20 after it.
    default_episodes_per_task = 40
    GOAL_RANGE = 0.5

    def sample_task(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-self.GOAL_RANGE, self.GOAL_RANGE, size=2)

    def set_task(self, task, check_support: bool = True) -> None:
        task = self._check_task(task, 2)
        if check_support and np.any(np.abs(task) > self.GOAL_RANGE):
            raise ValueError(f"Navigation2D goal {task} is outside [-0.5, 0.5]^2")
        self._goal = task

