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

import math

import gymnasium as gym
import numpy as np

from fastadapt_ros.spaces import SpaceSpec
from sim_bridge.task_env import TaskEnv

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


def treasure_mountain_reward(position: np.ndarray, treasure: np.ndarray) -> float:
    # math.hypot, not np.linalg.norm: this runs at every training step, on two numbers
    radius = math.hypot(position[0], position[1])
    if math.hypot(position[0] - treasure[0], position[1] - treasure[1]) <= TREASURE_RADIUS:
        return TREASURE_REWARD
    if radius <= MOUNTAIN_RADIUS:
        return MOUNTAIN_PENALTY + radius
    return TIME_PENALTY - max(0.0, radius - TREASURE_CIRCLE_RADIUS)


class TreasureMountain(TaskEnv):
    env_id = "TreasureMountain"
    #: Simulated seconds per step (for /clock).
    dt = 1.0
    horizon = 100
    default_episodes_per_task = 1
    task_names = ("treasure_x", "treasure_y")

    def __init__(self):
        self.observation_space = gym.spaces.Box(-WALL, WALL, shape=(4,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-MAX_STEP, MAX_STEP, shape=(2,), dtype=np.float32)
        self._treasure = np.array([1.0, 0.0])
        self._position = np.array(START)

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

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._position = np.array(START)
        return self._observation(), {}

    def step(self, action):
        step = np.minimum(np.maximum(np.asarray(action, dtype=np.float64), -MAX_STEP), MAX_STEP)
        self._position = np.minimum(np.maximum(self._position + step, -WALL), WALL)
        reward = treasure_mountain_reward(self._position, self._treasure)
        return self._observation(), reward, False, False, {}

    def _observation(self) -> np.ndarray:
        observation = np.zeros(4, dtype=np.float32)
        observation[:2] = self._position
        if math.hypot(self._position[0], self._position[1]) <= MOUNTAIN_TOP_RADIUS:
            observation[2:] = self._treasure
        return observation
