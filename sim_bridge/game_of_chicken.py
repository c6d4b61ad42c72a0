"""The Game of Chicken of thesis section 7.4.1: 13 rounds against one tit-for-tat driver.

Every round both drivers choose at once whether to swerve or go straight. The agent's payoff
(figure 7.2a): both swerve 1; both straight -1 (they crash); the agent swerves alone 0 (it is
the chicken); it goes straight alone 8. The other driver is one of T4T-1/2/3 (the task, k): it
swerves once the agent has swerved k rounds in a row, and goes straight otherwise.

Where the thesis is silent, chosen here:
- "k rounds in a row" counts the rounds before this one, so T4T-k goes straight in round 1 and
  keeps swerving for as long as the agent does, and a straight move of the agent starts the count
  again from zero;
- the observation is the last round's two moves, one-hot, [agent swerved, agent straight, other
  swerved, other straight] (all zero before round 1), and the fraction of rounds played: the
  other driver's move is in it, which is what a model of the other agent (MeLIBA) predicts, and
  the round tells a policy on state and belief when the game ends. ``info["other_action"]`` has
  the other driver's move as well.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from fastadapt_ros.spaces import SpaceSpec
from sim_bridge.task_env import TaskEnv

ACTION_NAMES = ("swerve", "straight")
SWERVE, STRAIGHT = 0, 1
ROUNDS = 13
PARTNER_TYPES = (1, 2, 3)
#: PAYOFF[agent's move][other's move]: the agent's payoff.
PAYOFF = ((1.0, 0.0), (8.0, -1.0))


def tit_for_tat(k: int, agent_swerves_in_a_row: int) -> int:
    """T4T-k's move in a round, given how many rounds in a row before it the agent has swerved."""
    return SWERVE if agent_swerves_in_a_row >= k else STRAIGHT


class GameOfChicken(TaskEnv):
    env_id = "GameOfChicken"
    dt = 1.0
    horizon = ROUNDS
    default_episodes_per_task = 1
    task_names = ("other_swerves_after",)
    other_agent_actions = len(ACTION_NAMES)

    def __init__(self):
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(5,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(len(ACTION_NAMES))
        self._k = PARTNER_TYPES[0]
        self._swerves_in_a_row = 0
        self._history: list[tuple[int, int]] = []  # (agent's move, other's move) per round

    @property
    def observation_spec(self) -> SpaceSpec:
        names = ("agent_swerved", "agent_straight", "other_swerved", "other_straight", "rounds_played")
        return SpaceSpec.box(names, 0.0, 1.0)

    @property
    def action_spec(self) -> SpaceSpec:
        return SpaceSpec.discrete(ACTION_NAMES)

    def sample_task(self, rng: np.random.Generator) -> np.ndarray:
        return np.array([float(PARTNER_TYPES[rng.integers(len(PARTNER_TYPES))])])

    def finite_task_set(self, held_out: bool) -> np.ndarray:
        return np.array([[float(k)] for k in PARTNER_TYPES])

    def set_task(self, task, check_support: bool = True) -> None:
        task = self._check_task(task, 1)
        if check_support and task[0] not in PARTNER_TYPES:
            raise ValueError(f"GameOfChicken's other driver is T4T-1, -2 or -3 (task 1, 2 or 3), got {task[0]}")
        if task[0] != round(task[0]) or task[0] < 0:  # T4T-0 always swerves; T4T-4 and on are unseen types
            raise ValueError(f"GameOfChicken's task is T4T-k's k, a whole number from 0, got {task[0]}")
        self._k = int(task[0])

    def get_task(self) -> np.ndarray:
        return np.array([float(self._k)])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._swerves_in_a_row, self._history = 0, []
        return self._observation(), {}

    def step(self, action, other_action: int | None = None):
        action = int(action)
        if action not in (SWERVE, STRAIGHT):
            raise ValueError(f"GameOfChicken action must be 0 (swerve) or 1 (straight), got {action}")
        other = (tit_for_tat(self._k, self._swerves_in_a_row) if other_action is None
                 else self._check_other_action(other_action))
        self._swerves_in_a_row = self._swerves_in_a_row + 1 if action == SWERVE else 0
        self._history.append((action, other))
        info = {"other_action": other, "other_reward": PAYOFF[other][action]}
        return self._observation(), PAYOFF[action][other], False, False, info

    def other_observation(self) -> np.ndarray:
        obs = self._observation()
        return np.concatenate((obs[2:4], obs[:2], obs[4:]))

    def exact_belief(self) -> np.ndarray:
        """The posterior over T4T-1/2/3: uniform over the types that would have moved as the other did."""
        runs = _runs_before(self._history)
        consistent = np.array([all(other == tit_for_tat(k, run) for (_, other), run in zip(self._history, runs))
                               for k in PARTNER_TYPES], dtype=np.float64)
        if not consistent.any():
            raise ValueError(f"the other driver (T4T-{self._k}) has moved as none of T4T-1/2/3 would")
        return consistent / consistent.sum()

    def _observation(self) -> np.ndarray:
        obs = np.zeros(5, dtype=np.float32)
        if self._history:
            action, other = self._history[-1]
            obs[action] = 1.0
            obs[2 + other] = 1.0
        obs[4] = len(self._history) / ROUNDS
        return obs


def _runs_before(history: list[tuple[int, int]]) -> list[int]:
    """For each round of ``history``, how many rounds in a row the agent had swerved before it."""
    runs, run = [], 0
    for action, _ in history:
        runs.append(run)
        run = run + 1 if action == SWERVE else 0
    return runs
