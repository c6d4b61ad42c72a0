"""The trainer's batched agent step in NumPy, sampling in PyTorch: ``Agent.step`` without its
per-operation dispatch.

A rollout steps 16 or so environments at a time; at that size PyTorch's dispatch of each small
layer costs more than its arithmetic, and the belief update and the policy took about a third of
a Gridworld iteration. ``NumpyRolloutStep`` runs the same layers in float32 NumPy
(``fastadapt_ros.numpy_step``, the deployed agent's step, on a batch) and draws the action, and
LIOM's belief sample, from the same PyTorch distributions with the same random numbers, so that
a rollout is the one ``Agent.step`` gives to float32 rounding (``test_training.py`` compares
them). It is rebuilt from the agent's weights and normalisers before every rollout.

NumPy's OpenBLAS should run one thread for it (``limit_blas_threads``): for matrices this small
its threads cost more than they save, and beside other runs on the cores they spin (a
HalfCheetahDir rollout took 6x the CPU time).
"""
from __future__ import annotations

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from fastadapt_ros.actor_critic import PolicyOutput
from fastadapt_ros.agent import Agent
from fastadapt_ros.belief_encoder import Belief
from fastadapt_ros.numpy_step import NumpyStep


def limit_blas_threads() -> None:
    """One OpenBLAS thread for NumPy, for the rest of the process (a few ms: once, not per rollout)."""
    threadpool_limits(limits=1, user_api="blas")


def has_numpy_rollout_step(agent: Agent) -> bool:
    """Whether ``NumpyRolloutStep`` can step this agent (an oracle acts on the true task)."""
    try:
        NumpyStep(agent)
    except (ValueError, TypeError):
        return False
    return True


class NumpyRolloutStep:
    """``Agent.step(..., deterministic=False)`` for a batch, with the agent's current weights."""

    def __init__(self, agent: Agent):
        self.agent, self.numpy = agent, NumpyStep(agent)
        self.prior = tuple(part[None] for part in self.numpy.prior)

    @torch.no_grad()
    def __call__(self, belief: Belief, obs: torch.Tensor, prev_action: torch.Tensor, reward: torch.Tensor,
                 is_transition: torch.Tensor, new_task: torch.Tensor) -> tuple[Belief, PolicyOutput]:
        step, agent = self.numpy, self.agent
        starts = new_task.numpy()[:, None]
        hidden, mean, logvar = (np.where(starts, prior, part.numpy())
                                for prior, part in zip(self.prior, (belief.hidden, belief.mean, belief.logvar)))
        obs = obs.numpy()
        normalised = step.obs_normaliser(obs)
        transitions = is_transition.numpy()
        if transitions.any():
            updated = step.update(hidden, agent.encoder_action(prev_action).numpy(), reward.numpy()[:, None],
                                  normalised if step.vae_normalised_states else obs)
            hidden, mean, logvar = (np.where(transitions[:, None], new, old)
                                    for new, old in zip(updated, (hidden, mean, logvar)))
        belief = Belief(*(torch.from_numpy(np.ascontiguousarray(part, dtype=np.float32))
                          for part in (hidden, mean, logvar)))
        condition = agent.policy_condition(belief, None, sample=True)  # LIOM's sample drawn as Agent.act draws it
        logits, value = step.policy_outputs(normalised, condition.numpy(), with_value=True)
        distribution = agent.policy.distribution(torch.from_numpy(logits))
        action = distribution.sample()
        return belief, PolicyOutput(action, distribution.log_prob(action), torch.from_numpy(value), condition)
