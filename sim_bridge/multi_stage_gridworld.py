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
from sim_bridge.task_env import ArrayTaskEnv, BatchedDynamics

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
_MOVE_ARRAY = np.array(MOVES, dtype=np.int64)
_ON_FLOOR = np.zeros((WIDTH + 2, 3 + 2), dtype=bool)  # [x + 1, y + 1]: a border of wall around the map
for _x, _y in FLOOR:
    _ON_FLOOR[_x + 1, _y + 1] = True


class MultiStageGridworldDynamics(BatchedDynamics):
    def reset(self, tasks: np.ndarray) -> np.ndarray:
        self._goals = np.asarray(tasks, dtype=np.int64).reshape(-1, 3, 2)
        self._positions = np.tile(np.array(START, dtype=np.int64), (len(self._goals), 1))
        self.reached = np.zeros(len(self._goals), dtype=np.int64)  # goal k is open once k goals were
        return self._positions.astype(np.float32)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        targets = self._positions + _MOVE_ARRAY[np.asarray(actions, dtype=np.int64)]
        allowed = _ON_FLOOR[targets[:, 0] + 1, targets[:, 1] + 1]
        self._positions = np.where(allowed[:, None], targets, self._positions)
        rewards = np.full(len(targets), STEP_REWARD)
        for k, goal_reward in enumerate(GOAL_REWARDS):
            on_goal = (k <= self.reached) & np.all(self._positions == self._goals[:, k], axis=1)
            rewards[on_goal] = goal_reward
            self.reached[on_goal] = np.maximum(self.reached[on_goal], k + 1)
        return self._positions.astype(np.float32), rewards

    def infos(self) -> dict[str, np.ndarray]:
        return {"goals_reached": self.reached}


class MultiStageGridworld(ArrayTaskEnv):
    env_id = "MultiStageGridworld"
    #: Simulated seconds per step (for /clock).
    dt = 1.0
    horizon = 50
    default_episodes_per_task = 1
    task_names = ("g1_x", "g1_y", "g2_x", "g2_y", "g3_x", "g3_y")
    Dynamics = MultiStageGridworldDynamics

    def __init__(self):
        self.observation_space = gym.spaces.Box(0.0, WIDTH - 1.0, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(len(ACTION_NAMES))
        self._goals = np.array(TASKS[0], dtype=np.int64).reshape(3, 2)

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
        """Goals reached so far in this episode, in order."""
        return int(self._dynamics.reached[0])
