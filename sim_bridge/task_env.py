"""The interface every task distribution implements.

A task environment is a gymnasium environment whose dynamics or reward depend on a task
vector. The task is chosen by the caller (``sample_task`` with a seeded generator, then
``set_task``); ``reset`` never changes it, so a multi-episode wrapper can keep one task across
episodes.
"""
from __future__ import annotations

import abc

import gymnasium as gym
import numpy as np

from fastadapt_ros.spaces import SpaceSpec


class TaskEnv(gym.Env, abc.ABC):
    #: Registry name, stored in checkpoints and published by the sim node.
    env_id: str
    #: Steps per episode (the MDP horizon H).
    horizon: int
    #: Episodes per task in the thesis's BAMDP setting (k, so that H+ = k * H).
    default_episodes_per_task: int
    #: One name per element of the task vector.
    task_names: tuple[str, ...]
    #: Every step's info carries a ``success`` flag (Meta-World's benchmarks).
    reports_success: bool = False
    #: A sparse-reward distribution whose every step's info also carries the dense reward it was
    #: sparsified from, as ``dense_reward`` (what PEARL's critics learn from there).
    reports_dense_reward: bool = False
    #: Moves of the other agent the agent plays with, whose move every step's info carries as
    #: ``other_action``, and its reward as ``other_reward`` (the multi-agent settings of thesis
    #: chapter 7); 0: there is none. Such an env's ``step(action, other_action)`` takes the other
    #: agent's move from outside (a partner node) instead of its own hard-coded partner's.
    other_agent_actions: int = 0
    #: Episodes can end before H (``terminated``: a walker that fell). The sim node then starts
    #: the next episode at once; the trainer's lockstep rollout cannot train on such a
    #: distribution yet.
    terminates_early: bool = False

    @abc.abstractmethod
    def sample_task(self, rng: np.random.Generator) -> np.ndarray:
        """Draw a task from the distribution, using only ``rng``."""

    @abc.abstractmethod
    def set_task(self, task, check_support: bool = True) -> None:
        """Fix the task for the following episodes.

        Raises ValueError outside the distribution's support unless ``check_support`` is off
        (a task outside the training distribution, to test how an agent generalises).
        """

    @abc.abstractmethod
    def get_task(self) -> np.ndarray:
        """The current task vector."""

    @property
    @abc.abstractmethod
    def observation_spec(self) -> SpaceSpec:
        """Named description of the observation space."""

    @property
    @abc.abstractmethod
    def action_spec(self) -> SpaceSpec:
        """Named description of the action space."""

    def use_held_out_tasks(self) -> None:
        """Draw the following tasks from the held-out test set, where the distribution has one.

        Meta-World's benchmarks do; for the others held-out tasks are fresh draws of the same
        distribution (a separate seed), and this changes nothing.
        """

    def finite_task_set(self, held_out: bool) -> np.ndarray | None:
        """Every task of the held-out (or training) set, [tasks, task size] in a fixed order, where
        the distribution is a finite set of tasks whose episodes depend on nothing but the task and
        the actions; None otherwise.

        On such a set, a deterministic policy rolled out once on each task has its exact expected
        return (``training.evaluate``), where draws with replacement only estimate it.
        """
        return None

    def exact_belief(self) -> np.ndarray:
        """The exact posterior over the tasks given this task's history so far (for the belief oracle).

        Only task distributions simple enough to compute it have one.
        """
        raise NotImplementedError(f"{self.env_id} has no exact belief")

    def other_observation(self) -> np.ndarray:
        """What the other agent sees now, laid out as the agent's observation with the two swapped."""
        raise NotImplementedError(f"{self.env_id} has no other agent")

    def _check_other_action(self, other_action) -> int:
        if other_action not in range(self.other_agent_actions):
            raise ValueError(f"{self.env_id}'s other agent moves 0-{self.other_agent_actions - 1}, got {other_action}")
        return int(other_action)

    def joint_state(self):
        """(names, positions, velocities) of the robot's joints, or None for non-robots."""
        return None

    def _check_task(self, task, size: int) -> np.ndarray:
        task = np.asarray(task, dtype=np.float64).reshape(-1)
        if task.shape != (size,) or not np.all(np.isfinite(task)):
            raise ValueError(
                f"{self.env_id} task must be {size} finite numbers {self.task_names}, got {task}"
            )
        return task


class BatchedDynamics(abc.ABC):
    """A task distribution's dynamics for N environments at once, as arrays.

    For the distributions whose state is a few numbers per environment and whose episodes all
    start in one place: the trainer steps its environments in one call rather than a Python loop
    over them, and the single environment (``ArrayTaskEnv``, the sim node's) is a batch of one, so
    both run the same code.
    """

    @abc.abstractmethod
    def reset(self, tasks: np.ndarray) -> np.ndarray:
        """Start an episode in every environment, on its task [N, task size]: observations [N, D]."""

    @abc.abstractmethod
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Actions [N] (discrete) or [N, A]: observations [N, D] and rewards [N]."""

    def infos(self) -> dict[str, np.ndarray]:
        """Per-environment facts about the last step, one [N] array each (a step's ``info``)."""
        return {}


class ArrayTaskEnv(TaskEnv):
    """A task environment that runs its ``Dynamics`` for a batch of one."""

    Dynamics: type[BatchedDynamics]

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._dynamics = self.Dynamics()
        return self._dynamics.reset(self.get_task()[None])[0], {}

    def step(self, action):
        obs, rewards = self._dynamics.step(np.asarray(action)[None])
        return obs[0], float(rewards[0]), False, False, {k: v[0].item() for k, v in self._dynamics.infos().items()}


class DirectionTaskMixin:
    """Tasks "run forwards" (+1) and "run backwards" (-1), equally likely."""

    task_names = ("direction",)

    def __init__(self):
        super().__init__()
        self._direction = 1.0

    def sample_task(self, rng: np.random.Generator) -> np.ndarray:
        return np.array([rng.choice([-1.0, 1.0])])

    def set_task(self, task, check_support: bool = True) -> None:
        task = self._check_task(task, 1)
        if check_support and task[0] not in (-1.0, 1.0):
            raise ValueError(f"{self.env_id} direction must be -1 or +1, got {task[0]}")
        self._direction = float(task[0])

    def get_task(self) -> np.ndarray:
        return np.array([self._direction])
