"""Treasure Mountain (HyperX, thesis section 8.4.1 and appendix D.3).

A treasure lies somewhere on the circle of radius 1; a mountain of radius 0.5 fills the middle.
The agent starts at the bottom of the circle, (0, -1), moves by its action (each axis clipped to
[-0.1, 0.1]) inside the square [-1.5, 1.5]^2, and has one episode of 100 steps. Rewards for the
position reached:
- within 0.1 of the treasure: +10 (again while it stays);
- on the mountain (|p| <= 0.5): -5.5 + |p|, the climb's penalty, worst at the top;
- elsewhere: -5 - max(0, |p| - 1), the time penalty, growing outside the circle.
Observation: (x, y, hint_x, hint_y), the hint being the treasure's position while the agent is
on the mountain top (|p| <= 0.1) and zeros elsewhere. Walking the circle finds the treasure
(strategy s1); climbing to read the hint and walking straight there is faster (s2).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from fastadapt_ros.spaces import SpaceSpec
from sim_bridge.task_env import ArrayTaskEnv, BatchedDynamics

TREASURE_CIRCLE_RADIUS = 1.0
MOUNTAIN_RADIUS = 0.5
MOUNTAIN_TOP_RADIUS = 0.1
TREASURE_RADIUS = 0.1
TREASURE_REWARD = 10.0
MOUNTAIN_PENALTY = -5.5
TIME_PENALTY = -5.0
WALL = 1.5
MAX_STEP = 0.1
START = (0.0, -1.0)


def treasure_mountain_reward(positions: np.ndarray, treasures: np.ndarray) -> np.ndarray:
    """The reward at positions [..., 2] for treasures [..., 2]."""
    radius = np.hypot(positions[..., 0], positions[..., 1])
    offset = positions - treasures
    at_treasure = np.hypot(offset[..., 0], offset[..., 1]) <= TREASURE_RADIUS
    return np.where(at_treasure, TREASURE_REWARD,
                    np.where(radius <= MOUNTAIN_RADIUS, MOUNTAIN_PENALTY + radius,
                             TIME_PENALTY - np.maximum(0.0, radius - TREASURE_CIRCLE_RADIUS)))


class TreasureMountainDynamics(BatchedDynamics):
    def reset(self, tasks: np.ndarray) -> np.ndarray:
        self._treasures = np.asarray(tasks, dtype=np.float64)
        self._positions = np.tile(np.array(START), (len(self._treasures), 1))
        return self._observations()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        steps = np.clip(np.asarray(actions, dtype=np.float64), -MAX_STEP, MAX_STEP)
        self._positions = np.clip(self._positions + steps, -WALL, WALL)
        return self._observations(), treasure_mountain_reward(self._positions, self._treasures)

    def _observations(self) -> np.ndarray:
        on_top = np.hypot(self._positions[:, 0], self._positions[:, 1]) <= MOUNTAIN_TOP_RADIUS
        hints = np.where(on_top[:, None], self._treasures, 0.0)
        return np.concatenate((self._positions, hints), axis=1).astype(np.float32)


class TreasureMountain(ArrayTaskEnv):
    env_id = "TreasureMountain"
    #: Simulated seconds per step (for /clock).
    dt = 1.0
    horizon = 100
    default_episodes_per_task = 1
    task_names = ("treasure_x", "treasure_y")
    Dynamics = TreasureMountainDynamics

    def __init__(self):
        self.observation_space = gym.spaces.Box(-WALL, WALL, shape=(4,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-MAX_STEP, MAX_STEP, shape=(2,), dtype=np.float32)
        self._treasure = np.array([1.0, 0.0])

    @property
    def observation_spec(self) -> SpaceSpec:
        return SpaceSpec.box(("x", "y", "hint_x", "hint_y"), -WALL, WALL)

    @property
    def action_spec(self) -> SpaceSpec:
        return SpaceSpec.box(("dx", "dy"), -MAX_STEP, MAX_STEP)

    def sample_task(self, rng: np.random.Generator) -> np.ndarray:
        angle = rng.uniform(0.0, 2.0 * np.pi)
        return TREASURE_CIRCLE_RADIUS * np.array([np.cos(angle), np.sin(angle)])

    def set_task(self, task, check_support: bool = True) -> None:
        task = self._check_task(task, 2)
        if check_support and not np.isclose(np.linalg.norm(task), TREASURE_CIRCLE_RADIUS, atol=1e-6):
            raise ValueError(f"TreasureMountain treasure {task} is not on the circle of radius 1")
        self._treasure = task

    def get_task(self) -> np.ndarray:
        return self._treasure.copy()
