"""The thesis's 5x5 Gridworld (section 6.3.1): find an unobserved goal cell.

Cells are (x, y) with (0, 0) the bottom-left start. The goal is uniform over every cell except
the start and the three cells around it in the corner, (1, 0), (0, 1) and (1, 1): 21 goals.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from fastadapt_ros.spaces import SpaceSpec
from sim_bridge.task_env import TaskEnv

SIZE = 5
START = (0, 0)
EXCLUDED_GOALS = frozenset({(0, 0), (1, 0), (0, 1), (1, 1)})
GOAL_CELLS = tuple((x, y) for y in range(SIZE) for x in range(SIZE) if (x, y) not in EXCLUDED_GOALS)
ACTION_NAMES = ("stay", "up", "right", "down", "left")
MOVES = ((0, 0), (0, 1), (1, 0), (0, -1), (-1, 0))
STEP_REWARD = -0.1
GOAL_REWARD = 1.0


class Gridworld(TaskEnv):
    env_id = "Gridworld"
    #: Simulated seconds per step (for /clock).
    dt = 1.0
    horizon = 15
    default_episodes_per_task = 4
    task_names = ("goal_x", "goal_y")

    def __init__(self):
        self.observation_space = gym.spaces.Box(0.0, SIZE - 1.0, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(len(ACTION_NAMES))
        self._goal = np.array(GOAL_CELLS[-1], dtype=np.float64)
        self._position = START  # (x, y) as Python ints: NumPy's clip costs more than the step

    @property
    def observation_spec(self) -> SpaceSpec:
        return SpaceSpec.box(("x", "y"), 0.0, SIZE - 1.0)

    @property
    def action_spec(self) -> SpaceSpec:
        return SpaceSpec.discrete(ACTION_NAMES)

    def sample_task(self, rng: np.random.Generator) -> np.ndarray:
        return np.array(GOAL_CELLS[rng.integers(len(GOAL_CELLS))], dtype=np.float64)

    def finite_task_set(self, held_out: bool) -> np.ndarray:
        return np.array(GOAL_CELLS, dtype=np.float64)  # one set: held-out tasks are fresh draws of it

    def set_task(self, task, check_support: bool = True) -> None:
        task = self._check_task(task, 2)
        if check_support and (tuple(int(v) for v in task) not in GOAL_CELLS or not np.all(task == np.round(task))):
            raise ValueError(f"Gridworld goal {task} is not one of the goal cells {GOAL_CELLS}")
        self._goal = task

    def get_task(self) -> np.ndarray:
        return self._goal.copy()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._position = START
        return self._observation(), {}

    def step(self, action):
        (dx, dy), (x, y) = MOVES[int(action)], self._position
        self._position = x, y = min(max(x + dx, 0), SIZE - 1), min(max(y + dy, 0), SIZE - 1)
        at_goal = bool(x == self._goal[0] and y == self._goal[1])
        reward = GOAL_REWARD if at_goal else STEP_REWARD
        return self._observation(), reward, False, False, {"at_goal": at_goal}

    def _observation(self) -> np.ndarray:
        return np.array(self._position, dtype=np.float32)
