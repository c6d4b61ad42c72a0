"""The deployed agent's deterministic step for one environment, traced with TorchScript.

For a batch of one, PyTorch's per-operation overhead dominates a small network's step. The
traced graph runs ``Agent.step`` of the same modules and weights about three times faster, with
the same results (tested). Only deterministic acting is traced; sampling stays eager.

``torch.jit`` is deprecated as of PyTorch 2.13, but nothing else runs this step as fast on a CPU
(``torch.export``'s module is slower than eager here, ``torch.compile`` needs a C++ toolchain at
run time); should a later PyTorch drop it, the step runs eagerly, as fast as before tracing.
"""
from __future__ import annotations

import warnings

import torch
from torch import nn

from fastadapt_ros.agent import Agent
from fastadapt_ros.belief_encoder import Belief


class _DeterministicStep(nn.Module):
    def __init__(self, agent: Agent):
        super().__init__()
        self.agent = agent

    def forward(self, hidden, mean, logvar, obs, prev_action, reward, is_transition, new_task):
        belief, out = self.agent.step(Belief(hidden, mean, logvar), obs, prev_action, reward, is_transition,
                                      new_task, deterministic=True)
        return belief.hidden, belief.mean, belief.logvar, self.agent.applied_action(out.action)


def traced(module: nn.Module, example: tuple):
    """``module`` traced on ``example`` inputs, or ``module`` itself where tracing is unavailable."""
    with torch.no_grad(), warnings.catch_warnings():
        # Python loops over the one-step sequence and fixed shapes are what the trace records.
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        try:
            return torch.jit.trace(module, example, check_trace=False)
        except (AttributeError, RuntimeError):  # a PyTorch without tracing
            return module


class TracedStep:
    """``Agent.step(..., deterministic=True)`` for one environment: (new belief, applied action)."""

    def __init__(self, agent: Agent):
        prior = agent.prior(1)
        example = (prior.hidden, prior.mean, prior.logvar, torch.zeros(1, agent.observation_space.size),
                   agent.null_action(1), torch.zeros(1), torch.tensor([True]), torch.tensor([False]))
        self._graph = traced(_DeterministicStep(agent), example)

    def __call__(self, belief: Belief, obs, prev_action, reward, is_transition,
                 new_task) -> tuple[Belief, torch.Tensor]:
        with torch.no_grad():
            hidden, mean, logvar, action = self._graph(belief.hidden, belief.mean, belief.logvar, obs, prev_action,
                                                       reward, is_transition, new_task)
        return Belief(hidden, mean, logvar), action
