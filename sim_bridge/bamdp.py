"""The multi-episode (BAMDP) setting: k episodes per task, H+ = k * H.

The task stays fixed across the k episodes and the environment is reset between them. Every
step result carries the episode boundaries (``episode_start``, ``new_task``, ``terminated``,
``truncated``) so the agent sees them: a belief is reset at a new task and kept otherwise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_bridge.task_env import TaskEnv


@dataclass(frozen=True)
class StepResult:
    obs: np.ndarray
    #: Reward of the step that led to ``obs`` (0 at an episode start, where there was no step).
    reward: float
    terminated: bool
    truncated: bool
    #: ``obs`` is the first observation of an episode (no action led to it).
    episode_start: bool
    #: This episode start is also the first episode of a new task.
    new_task: bool
    #: Index of the task (counting from 0 since the wrapper was made).
    task_index: int
    #: Episode index within the current task, 0 .. k-1.
    episode: int
    #: Steps taken so far in this episode.
    t: int
    info: dict

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


class MultiEpisodeEnv:
    """Runs a task environment as a BAMDP of ``episodes_per_task`` episodes per task.

    With ``fixed_task`` every task is that task (outside the distribution's support only with
    ``outside_support``); otherwise each task is drawn from the environment's distribution with
    a generator seeded by ``seed``.
    """

    def __init__(self, env: TaskEnv, episodes_per_task: int, seed: int = 0, fixed_task=None,
                 outside_support: bool = False):
        if episodes_per_task < 1:
            raise ValueError(f"episodes_per_task must be at least 1, got {episodes_per_task}")
        self.env = env
        self.episodes_per_task = episodes_per_task
        self.fixed_task = None if fixed_task is None else np.asarray(fixed_task, dtype=np.float64)
        self._check_support = not outside_support
        if self.fixed_task is not None:
            env.set_task(self.fixed_task, self._check_support)  # fail now if it is invalid
        self._task_rng = np.random.default_rng(seed)
        self._reset_seed = int(np.random.default_rng(seed + 1).integers(2**31))
        self._task_index = -1
        self._episode = 0
        self._t = 0

    def rng_state(self) -> dict:
        """The random state of task sampling and resets, to continue a run exactly."""
        return {"task_rng": self._task_rng.bit_generator.state,
                "reset_rng": None if self._reset_seed is not None else self.env.np_random.bit_generator.state,
                "reset_seed": self._reset_seed, "task_index": self._task_index}

    def set_rng_state(self, state: dict) -> None:
        self._task_rng.bit_generator.state = state["task_rng"]
        self._reset_seed = state["reset_seed"]
        if state["reset_rng"] is not None:
            rng = np.random.default_rng()
            rng.bit_generator.state = state["reset_rng"]
            self.env.np_random = rng
        self._task_index = state["task_index"]

    @property
    def task(self) -> np.ndarray:
        return self.env.get_task()

    def start_task(self, task=None) -> StepResult:
        """Begin a new task at its first episode: ``task``, else the fixed one, else one drawn."""
        if task is None:
            task = self.fixed_task if self.fixed_task is not None else self.env.sample_task(self._task_rng)
        self.env.set_task(task, self._check_support)
        self._task_index += 1
        self._episode = 0
        return self._reset(new_task=True)

    def restart_episode(self) -> StepResult:
        """Reset the robot within the current task, without moving to the next episode."""
        return self._reset(new_task=False)

    def next_episode(self) -> StepResult:
        """After an episode ended: the next episode of this task, or a new task after k."""
        if self._episode + 1 >= self.episodes_per_task:
            return self.start_task()
        self._episode += 1
        return self._reset(new_task=False)

    def step(self, action, other_action: int | None = None) -> StepResult:
        """One step; ``other_action``, where given, is the other agent's move (a multi-agent env's)."""
        obs, reward, terminated, truncated, info = (self.env.step(action) if other_action is None
                                                    else self.env.step(action, other_action))
        self._t += 1
        truncated = bool(truncated or self._t >= self.env.horizon)
        return StepResult(np.asarray(obs, dtype=np.float64), float(reward), bool(terminated),
                          truncated, False, False, self._task_index, self._episode, self._t, info)

    def _reset(self, new_task: bool) -> StepResult:
        if self._reset_seed is not None:
            obs, info = self.env.reset(seed=self._reset_seed)
            self._reset_seed = None  # seed once; later resets continue the same generator
        else:
            obs, info = self.env.reset()
        self._t = 0
        return StepResult(np.asarray(obs, dtype=np.float64), 0.0, False, False, True, new_task,
                          self._task_index, self._episode, 0, info)
