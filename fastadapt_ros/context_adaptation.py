"""A deployed CAVIA or MAML agent's adaptation to one task, without ROS.

The agent acts with the starting parameters (CAVIA: context 0) for ``rollouts_per_step``
episodes, takes an inner gradient step on them (``ContextPolicy.adapted_parameters``, the step
training takes), acts with the adapted parameters for as many episodes again, and so on until
it has taken ``inner_steps`` steps; from then on it keeps its parameters until the next task.
A policy node feeds it one step at a time; a recording replays through it the same way.

The inner step learns from whole episodes of one length (the baseline's time features and the
batched loss need them): an episode must begin with ``begin_episode`` (one joined mid-way is
dropped), and the first whole episode after a step fixes the length of the batch, unless
``horizon`` fixes it for good; an episode of another length is dropped and counted.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from fastadapt_ros.context_policy import ContextPolicy, Episodes


@dataclass(frozen=True)
class Update:
    """One inner step: after it, the context (and for MAML how far the weights moved)."""

    step: int  # 1 for the first inner step of the task
    context: np.ndarray
    weight_change: float  # L2 norm of the change of every adapted weight since the task began (0 for CAVIA)
    returns_before: np.ndarray  # each episode's return, of the episodes the step learnt from
    wall_s: float  # the step's own compute time


class ContextAdaptation:
    def __init__(self, policy: ContextPolicy, horizon: int | None = None, deterministic_after_adapting: bool = False,
                 seed: int = 0, inner_steps: int | None = None):
        """Adaptation episodes sample their actions, as the policy gradient needs; once all inner
        steps are taken (``inner_steps``, else the policy's own), ``deterministic_after_adapting``
        acts with the mean instead."""
        self.policy, self.horizon = policy, horizon
        self.inner_steps = inner_steps or policy.arch.inner_steps
        self.deterministic_after_adapting = deterministic_after_adapting
        self.generator = torch.Generator().manual_seed(seed)
        self.dropped_episodes = 0
        self.new_task()

    def new_task(self, seed: int | None = None) -> None:
        """Forget the task: the starting parameters, no episodes collected, no steps taken. With
        ``seed`` the actions' noise restarts from it, so that a task replays alike on its own."""
        if seed is not None:
            self.generator.manual_seed(seed)
        parameters, context = self.policy.start(1)
        self.parameters = [p.detach() for p in parameters]
        self.context = context.detach()
        self.steps_taken = 0
        self._episodes: list[tuple[list, list, list]] = []
        self._current: tuple[list, list, list] = ([], [], [])
        self._whole = False  # whether the episode under way began at its start

    @property
    def done_adapting(self) -> bool:
        return self.steps_taken >= self.inner_steps

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The action for ``obs`` under the current parameters, as the policy outputs it (unclipped)."""
        with torch.no_grad():
            distribution = self.policy.distribution(self.parameters, self.context,
                                                    torch.as_tensor(obs, dtype=torch.float32)[None, None])
            if self.done_adapting and self.deterministic_after_adapting:
                action = distribution.mean
            else:
                action = distribution.mean + distribution.stddev * torch.randn(distribution.mean.shape,
                                                                               generator=self.generator)
        return action.reshape(-1).numpy()

    def begin_episode(self) -> None:
        """An episode starts (from its reset state): what was under way is dropped."""
        self._current, self._whole = ([], [], []), True

    def record(self, obs: np.ndarray, action: np.ndarray, reward: float) -> None:
        """One step of the episode under way: the state acted in, the action as output, the reward."""
        obs_list, actions, rewards = self._current
        obs_list.append(np.asarray(obs, dtype=np.float32))
        actions.append(np.asarray(action, dtype=np.float32))
        rewards.append(float(reward))

    def end_episode(self) -> Update | None:
        """Close the episode under way; after the last episode of a batch, take the inner step.

        Once all inner steps are taken nothing more is collected.
        """
        current, whole = self._current, self._whole
        self._current, self._whole = ([], [], []), False
        if self.done_adapting or not current[2]:
            return None
        length = self.horizon or (len(self._episodes[0][2]) if self._episodes else len(current[2]))
        if not whole or len(current[2]) != length:
            self.dropped_episodes += 1
            return None
        self._episodes.append(current)
        if len(self._episodes) < self.policy.arch.rollouts_per_step:
            return None
        return self._adapt()

    def _adapt(self) -> Update:
        began = time.perf_counter()
        episodes = Episodes(*(torch.as_tensor(np.array([[e[i] for e in self._episodes]], dtype=np.float32))
                              for i in range(3)))
        self._episodes = []
        maml = self.policy.adapts_weights
        parameters = [p.clone().requires_grad_() for p in self.parameters] if maml else self.parameters
        parameters, context = self.policy.adapted_parameters(episodes, parameters,
                                                             self.context.clone().requires_grad_(),
                                                             step=self.steps_taken)
        self.parameters, self.context = [p.detach() for p in parameters], context.detach()
        self.steps_taken += 1
        change = 0.0
        if maml:
            start = [p.detach() for p in self.policy.start(1)[0]]
            change = float(torch.sqrt(sum(((p - s) ** 2).sum() for p, s in zip(self.parameters, start))))
        return Update(self.steps_taken, self.context[0].numpy().copy(), change,
                      episodes.rewards.sum(-1)[0].numpy(), time.perf_counter() - began)
