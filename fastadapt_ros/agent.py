"""A variBAD agent: belief encoder, policy, input normalisers and reward decoder, and its step function.

A MeLIBA agent is the same with a hierarchical belief over another agent and, for training, a
decoder of that agent's actions in place of the reward decoder.

``Agent.step`` defines how a transition turns into a new belief and an action, for a batch.
Training rollouts and ``policy_node`` run the same layers in NumPy for speed
(``fastadapt_ros.numpy_step``; ``training.rollout_step`` samples from them), and tests hold
both to this function, so the deployed agent computes what was trained.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fastadapt_ros.action_decoder import OtherAgentDecoder
from fastadapt_ros.actor_critic import ActorCritic, PolicyOutput
from fastadapt_ros.architecture import AgentArchitecture
from fastadapt_ros.belief_encoder import Belief, BeliefEncoder
from fastadapt_ros.reward_decoder import RewardDecoder, StateDecoder
from fastadapt_ros.running_normaliser import RunningNormaliser
from fastadapt_ros.spaces import SpaceSpec


class ActionMap(NamedTuple):
    """Policy output to applied action: clipped to [low, high], then ``* scale + offset``
    (NumPy arrays from ``for_space``; the agent keeps them as tensors, the NumPy step as arrays)."""

    low: np.ndarray
    high: np.ndarray
    scale: np.ndarray
    offset: np.ndarray

    @classmethod
    def for_space(cls, space: SpaceSpec, normalised: bool) -> "ActionMap":
        low, high = (np.asarray(b, dtype=np.float32) for b in (space.low, space.high))
        if not normalised:
            return cls(low, high, np.ones_like(low), np.zeros_like(low))
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError("normalised actions need an action box with finite bounds")
        return cls(-np.ones_like(low), np.ones_like(low), (high - low) / 2, (high + low) / 2)


class Agent(nn.Module):
    def __init__(self, arch: AgentArchitecture, observation_space: SpaceSpec, action_space: SpaceSpec):
        super().__init__()
        if observation_space.is_discrete:
            raise ValueError("observations must be a box of named real elements")
        if arch.vae_normalised_states and arch.reward_decoder is not None and arch.reward_decoder.cell_grid:
            raise ValueError("a decoder with one output per grid cell reads raw states: vae_normalised_states "
                             "must be off")
        self.arch = arch
        self.observation_space = observation_space
        self.action_space = action_space
        obs_size, action_size = observation_space.size, action_space.network_size
        condition_size = arch.policy_condition_size
        self.encoder = BeliefEncoder(arch.encoder, obs_size, action_size)
        self.obs_normaliser = RunningNormaliser(obs_size)
        # Normalises what the policy conditions on: the belief features (or the oracle's task).
        self.belief_normaliser = RunningNormaliser(condition_size)
        self.policy = ActorCritic(arch.policy, obs_size, condition_size, action_size, action_space.is_discrete)
        self.reward_decoder = None if arch.reward_decoder is None else RewardDecoder(
            arch.reward_decoder, arch.encoder.latent_dim, obs_size, action_size)
        self.state_decoder = None if arch.state_decoder is None else StateDecoder(
            arch.state_decoder, arch.encoder.latent_dim, obs_size, action_size)
        self.action_decoder = None if arch.action_decoder is None else OtherAgentDecoder(
            arch.action_decoder, arch.encoder.latent_dim, arch.encoder.temporal_latent_dim, obs_size)
        if not action_space.is_discrete:
            self.action_map = ActionMap(*(torch.from_numpy(a) for a in ActionMap.for_space(
                action_space, arch.policy.normalised_actions)))

    def prior(self, batch_size: int) -> Belief:
        return self.encoder.prior(batch_size)

    def null_action(self, batch_size: int) -> torch.Tensor:
        """A stand-in previous action where there is none (``step`` ignores it there)."""
        if self.action_space.is_discrete:
            return torch.zeros(batch_size, dtype=torch.long)
        return torch.zeros(batch_size, self.action_space.size)

    def applied_action(self, action: torch.Tensor) -> torch.Tensor:
        """The action as the environment applies it: clipped to the space's bounds (with
        ``normalised_actions``, clipped to [-1, 1] and mapped onto them).

        This, not the raw Gaussian sample, is what the encoder is given as the previous action,
        so that a recorded stream of applied actions reproduces the beliefs.
        """
        if self.action_space.is_discrete:
            return action
        low, high, scale, offset = self.action_map
        clipped = torch.maximum(torch.minimum(action, high), low)
        return clipped * scale + offset if self.arch.policy.normalised_actions else clipped

    def encoder_action(self, action: torch.Tensor) -> torch.Tensor:
        """Actions as the encoder takes them: one-hot for discrete, else as they are."""
        if self.action_space.is_discrete:
            return F.one_hot(action.long().reshape(-1), self.action_space.n).to(torch.float32)
        return action.to(torch.float32)

    def vae_states(self, obs: torch.Tensor) -> torch.Tensor:
        """Observations as the encoder and decoders take them (any leading shape)."""
        return self.obs_normaliser(obs) if self.arch.vae_normalised_states else obs

    def update_belief(self, belief: Belief, action: torch.Tensor, reward: torch.Tensor,
                      next_obs: torch.Tensor) -> Belief:
        return self.encoder.update(belief, self.encoder_action(action), reward.reshape(-1, 1),
                                   self.vae_states(next_obs))

    @property
    def is_oracle(self) -> bool:
        return self.arch.oracle_task_dim > 0

    def policy_condition(self, belief: Belief, task: torch.Tensor | None, sample: bool = False) -> torch.Tensor:
        """What the policy conditions on: the belief features (with ``belief_input`` "sample", a draw
        from the belief where ``sample`` is set, else its mean), or the true task for the oracle."""
        if self.is_oracle:
            if task is None:
                raise ValueError("a multi-task oracle acts on the true task, and none was given")
            return task.to(torch.float32)
        if self.arch.belief_input == "mean_logvar":
            return belief.features
        if self.arch.belief_input == "none":
            return belief.mean[..., :0]
        return belief.mean + torch.exp(0.5 * belief.logvar) * torch.randn_like(belief.mean) if sample else belief.mean

    def act(self, obs: torch.Tensor, belief: Belief, deterministic: bool,
            task: torch.Tensor | None = None) -> PolicyOutput:
        condition = self.policy_condition(belief, task, sample=not deterministic)
        dist, value = self.policy(self.obs_normaliser(obs), self.belief_normaliser(condition))
        action = dist.mode if deterministic else dist.sample()
        return PolicyOutput(action, dist.log_prob(action), value, condition)

    def step(self, belief: Belief, obs: torch.Tensor, prev_action: torch.Tensor, reward: torch.Tensor,
             is_transition: torch.Tensor, new_task: torch.Tensor, deterministic: bool,
             task: torch.Tensor | None = None) -> tuple[Belief, PolicyOutput]:
        """Advance a batch of B agents by one incoming message each.

        obs [B, D] is the latest observation. Where ``new_task`` [B] is set the belief restarts
        from the prior. Where ``is_transition`` [B] is set, obs was reached by ``prev_action``
        with ``reward`` [B] and the belief is updated with that transition; elsewhere (an
        episode start) the belief is kept. Returns the new belief and the policy's output for
        acting from obs. ``task`` [B, n] is only for the multi-task oracle.
        """
        belief = self.prior(obs.shape[0]).where(new_task, belief)
        updated = self.update_belief(belief, prev_action, reward, obs)
        belief = updated.where(is_transition, belief)
        return belief, self.act(obs, belief, deterministic, task)
