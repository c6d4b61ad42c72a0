"""The thesis's 5x5 Gridworld (section 6.3.1): find an unobserved goal cell.

Cells are (x, y) with (0, 0) the bottom-left start. The goal is uniform over every cell except
the start and the three cells around it in the corner, (1, 0), (0, 1) and (1, 1): 21 goals.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from fastadapt_ros.spaces import SpaceSpec
from sim_bridge.task_env import ArrayTaskEnv, BatchedDynamics

SIZE = 5
START = (0, 0)
EXCLUDED_GOALS = frozenset({(0, 0), (1, 0), (0, 1), (1, 1)})
GOAL_CELLS = tuple((x, y) for y in range(SIZE) for x in range(SIZE) if (x, y) not in EXCLUDED_GOALS)
ACTION_NAMES = ("stay", "up", "right", "down", "left")
MOVES = ((0, 0), (0, 1), (1, 0), (0, -1), (-1, 0))
STEP_REWARD = -0.1
GOAL_REWARD = 1.0
_MOVE_ARRAY = np.array(MOVES, dtype=np.float64)


class GridworldDynamics(BatchedDynamics):
    def reset(self, tasks: np.ndarray) -> np.ndarray:
        self._goals = np.asarray(tasks, dtype=np.float64)
        self._positions = np.tile(np.array(START, dtype=np.float64), (len(self._goals), 1))
        self._at_goal = np.zeros(len(self._goals), dtype=bool)
        return self._positions.astype(np.float32)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._positions = np.clip(self._positions + _MOVE_ARRAY[np.asarray(actions, dtype=np.int64)], 0, SIZE - 1)
        self._at_goal = np.all(self._positions == self._goals, axis=1)
        return self._positions.astype(np.float32), np.where(self._at_goal, GOAL_REWARD, STEP_REWARD)

    def infos(self) -> dict[str, np.ndarray]:
        return {"at_goal": self._at_goal}


class Gridworld(ArrayTaskEnv):
    env_id = "Gridworld"
    #: Simulated seconds per step (for /clock).
    dt = 1.0
    horizon = 15
    default_episodes_per_task = 4
    task_names = ("goal_x", "goal_y")
    Dynamics = GridworldDynamics

    def __init__(self):
        self.observation_space = gym.spaces.Box(0.0, SIZE - 1.0, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(len(ACTION_NAMES))
        self._goal = np.array(GOAL_CELLS[-1], dtype=np.float64)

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
