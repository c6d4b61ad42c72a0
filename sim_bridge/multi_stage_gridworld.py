"""The multi-stage Gridworld (HyperX, thesis section 8.4.2 and appendix D.3).

Three 3x3 rooms in a row joined by corridors of length 3 along their middle rows (x grows to the
right, y upwards):

    y=2  ###   ###   ###
    y=1  ###...###...###      left room x 0-2, corridors x 3-5 and 9-11, right room x 12-14
    y=0  ###   ###   ###      middle room x 6-8; the agent starts in its centre, (7, 1)

Goals sit in room corners: G1 in the middle room, G2 in the outer room on G1's side, G3 in
another corner of the middle room (48 tasks). They pay 1, 10 and 100 per step stood on them,
but only in order: G2 once G1 has been reached, G3 once G2 has. Everywhere else -0.1. The agent
sees only its position (not which goals are unlocked): partially observable. H = 50, one episode.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from fastadapt_ros.spaces import SpaceSpec
from sim_bridge.task_env import TaskEnv

ROOM_X = {"left": 0, "middle": 6, "right": 12}  # each room's lowest x; rooms span y 0-2
CORRIDORS = tuple((x, 1) for x in (*range(3, 6), *range(9, 12)))
FLOOR = frozenset({(x0 + dx, y) for x0 in ROOM_X.values() for dx in range(3) for y in range(3)} | set(CORRIDORS))
WIDTH = 15
START = (7, 1)
ACTION_NAMES = ("stay", "up", "right", "down", "left")
MOVES = ((0, 0), (0, 1), (1, 0), (0, -1), (-1, 0))
GOAL_REWARDS = (1.0, 10.0, 100.0)
STEP_REWARD = -0.1


def corners(room: str) -> tuple[tuple[int, int], ...]:
    x0 = ROOM_X[room]
    return ((x0, 0), (x0, 2), (x0 + 2, 0), (x0 + 2, 2))


def side_of(cell) -> str:
    """The outer room on a middle-room corner's side."""
    return "left" if cell[0] == ROOM_X["middle"] else "right"


def all_tasks() -> tuple[tuple[int, ...], ...]:
    """Every (G1, G2, G3) as a flat (x1, y1, x2, y2, x3, y3)."""
    return tuple((*g1, *g2, *g3) for g1 in corners("middle") for g2 in corners(side_of(g1))
                 for g3 in corners("middle") if g3 != g1)


TASKS = all_tasks()


class MultiStageGridworld(TaskEnv):
    env_id = "MultiStageGridworld"
    #: Simulated seconds per step (for /clock).
    dt = 1.0
    horizon = 50
    default_episodes_per_task = 1
    task_names = ("g1_x", "g1_y", "g2_x", "g2_y", "g3_x", "g3_y")

    def __init__(self):
        self.observation_space = gym.spaces.Box(0.0, WIDTH - 1.0, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(len(ACTION_NAMES))
        self._goals = np.array(TASKS[0], dtype=np.int64).reshape(3, 2)
        self._position = START
        self._reached = 0  # goals reached so far, in order; goal k is open once k goals were

    @property
    def observation_spec(self) -> SpaceSpec:
        return SpaceSpec.box(("x", "y"), 0.0, WIDTH - 1.0)

    @property
    def action_spec(self) -> SpaceSpec:
        return SpaceSpec.discrete(ACTION_NAMES)

    def sample_task(self, rng: np.random.Generator) -> np.ndarray:
        return np.array(TASKS[rng.integers(len(TASKS))], dtype=np.float64)

    def finite_task_set(self, held_out: bool) -> np.ndarray:
        return np.array(TASKS, dtype=np.float64)

    def set_task(self, task, check_support: bool = True) -> None:
        task = self._check_task(task, 6)
        cells = tuple(int(v) for v in task)
        if check_support and (cells not in TASKS or not np.all(task == np.round(task))):
            raise ValueError(f"MultiStageGridworld goals {task} are not G1, G2 and G3 in room corners "
                             "(G1 and G3 in the middle room, G2 in the outer room on G1's side)")
        if not all((cells[i], cells[i + 1]) in FLOOR for i in (0, 2, 4)):
            raise ValueError(f"MultiStageGridworld goals {task} must lie on the floor")
        self._goals = np.array(cells, dtype=np.int64).reshape(3, 2)

    def get_task(self) -> np.ndarray:
        return self._goals.reshape(-1).astype(np.float64)

    @property
    def goals_reached(self) -> int:
        return self._reached

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._position, self._reached = START, 0
        return self._observation(), {}

    def step(self, action):
        dx, dy = MOVES[int(action)]
        target = (self._position[0] + dx, self._position[1] + dy)
        if target in FLOOR:
            self._position = target
        reward = STEP_REWARD
        for k, goal in enumerate(self._goals):
            if k <= self._reached and self._position == tuple(goal):
                reward = GOAL_REWARDS[k]
                self._reached = max(self._reached, k + 1)
        return self._observation(), reward, False, False, {"goals_reached": self._reached}

    def _observation(self) -> np.ndarray:
        return np.array(self._position, dtype=np.float32)
