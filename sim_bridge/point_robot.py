"""2D navigation: a point robot starts at the origin and moves by its action, clipped to
[-0.1, 0.1] per axis, towards a goal it does not observe.

- ``SparsePointRobot`` (thesis section 6.3.2): the goal is uniform on the upper half of the unit
  circle; the reward is sparse, 1 - distance within ``GOAL_RADIUS`` of the goal (so it grows
  towards the goal), 0 elsewhere.
- ``Navigation2D`` (thesis section 5.3, from Finn et al. 2017): the goal is uniform in
  [-0.5, 0.5]^2 and the reward is minus the distance to it. Finn et al.'s version ends an
  episode within 0.01 of the goal on both axes; here every episode has its 100 steps, as all
  task distributions here do (rollouts share their boundaries), which costs an agent that stays
  at the goal under 0.014 per remaining step.
"""
from __future__ import annotations

import abc

import gymnasium as gym
import numpy as np

from fastadapt_ros.spaces import SpaceSpec
from sim_bridge.task_env import TaskEnv

GOAL_RADIUS = 0.2
MAX_STEP = 0.1


def sparse_goal_reward(position: np.ndarray, goal: np.ndarray) -> float:
    distance = float(np.linalg.norm(position - goal))
    return 1.0 - distance if distance <= GOAL_RADIUS else 0.0


class _PointRobot(TaskEnv):
    #: Simulated seconds per step (for /clock).
    dt = 1.0
    horizon = 100
    task_names = ("goal_x", "goal_y")

    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-MAX_STEP, MAX_STEP, shape=(2,), dtype=np.float32)
        self._goal = np.array([1.0, 0.0])
        self._position = np.zeros(2)

    @property
    def observation_spec(self) -> SpaceSpec:
        return SpaceSpec.box(("x", "y"), -np.inf, np.inf)

    @property
    def action_spec(self) -> SpaceSpec:
        return SpaceSpec.box(("dx", "dy"), -MAX_STEP, MAX_STEP)

    def get_task(self) -> np.ndarray:
        return self._goal.copy()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._position = np.zeros(2)
        return self._position.astype(np.float32), {}

    def step(self, action):
        self._position = self._position + np.clip(np.asarray(action, dtype=np.float64), -MAX_STEP, MAX_STEP)
        return self._position.astype(np.float32), self.reward(), False, False, {}

    @abc.abstractmethod
    def reward(self) -> float:
        """The reward at the current position."""


class SparsePointRobot(_PointRobot):
    env_id = "SparsePointRobot"
    default_episodes_per_task = 3

    def sample_task(self, rng: np.random.Generator) -> np.ndarray:
        angle = rng.uniform(0.0, np.pi)
        return np.array([np.cos(angle), np.sin(angle)])

    def set_task(self, task, check_support: bool = True) -> None:
        task = self._check_task(task, 2)
        if check_support and (not np.isclose(np.linalg.norm(task), 1.0, atol=1e-6) or task[1] < -1e-9):
            raise ValueError(f"SparsePointRobot goal {task} is not on the upper unit semicircle")
        self._goal = task

    def reward(self) -> float:
        return sparse_goal_reward(self._position, self._goal)


class Navigation2D(_PointRobot):
    env_id = "Navigation2D"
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

    def reward(self) -> float:
        return -float(np.linalg.norm(self._position - self._goal))
