"""PPO with GAE on (state, belief) inputs, as variBAD trains its policy.

The belief features are stored with the rollout and detached: by default the RL loss does not
flow into the encoder (thesis section 6.2).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from fastadapt_ros.actor_critic import ActorCritic
from training.config import PPOConfig


#: What ``ppo_loss`` reports, in this order.
STATS = ("ppo/policy_loss", "ppo/value_loss", "ppo/entropy", "ppo/clip_fraction")


@dataclass
class Rollout:
    """[T, N, ...] tensors of one rollout of N environments, plus the value after it."""

    obs: torch.Tensor
    beliefs: torch.Tensor
    actions: torch.Tensor
    log_probs: torch.Tensor
    values: torch.Tensor
    rewards: torch.Tensor
    #: 0 where the step ended the BAMDP (no bootstrapping across it).
    masks: torch.Tensor
    #: 0 where it ended by the time limit, which proper time limits bootstrap through.
    bad_masks: torch.Tensor
    last_value: torch.Tensor
    #: What the encoder saw ([T, N, ...] actions, rewards, next_obs), to recompute beliefs.
    transitions: dict[str, torch.Tensor] | None = None
    #: [T, N] bool: False where the env waited out an episode that ended early (``VecBAMDP``):
    #: no step, left out of every loss. None: every step counts.
    valid: torch.Tensor | None = None


def compute_gae(rewards, values, last_value, masks, bad_masks, gamma: float, lam: float,
                use_proper_time_limits: bool, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Return targets (advantage + value) for each step, by generalised advantage estimation.

    ``masks[t]`` is 0 when step t ended the episode: no bootstrapping across it (the next state
    in the rollout belongs to a new task). With proper time limits a step that ended by the time
    limit (``bad_masks[t]`` = 0) is not taken as terminal either: its successor is unknown, so
    its advantage is set to 0 (its target is its own value) instead of learning a false end.
    Steps that are not ``valid`` are skipped, as if the next valid step followed at once (a
    BAMDP's end among them still cuts); their targets are their values.
    """
    returns = torch.zeros_like(rewards)
    gae = torch.zeros_like(last_value)
    next_value = last_value
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + gamma * next_value * masks[t] - values[t]
        step_gae = delta + gamma * lam * masks[t] * gae
        if use_proper_time_limits:
            step_gae = step_gae * bad_masks[t]
        if valid is None:
            gae, next_value = step_gae, values[t]
            returns[t] = gae + values[t]
            continue
        gae = torch.where(valid[t], step_gae, gae * masks[t])
        next_value = torch.where(valid[t], values[t], next_value * masks[t])
        returns[t] = torch.where(valid[t], step_gae + values[t], values[t])
    return returns


#: PPOConfig.value_loss: the loss of each value prediction against its target.
VALUE_LOSSES = {"mse": lambda values, returns: 0.5 * (values - returns).pow(2),
                "huber": lambda values, returns: F.smooth_l1_loss(values, returns, reduction="none")}


def ppo_loss(policy: ActorCritic, obs, beliefs, actions, old_log_probs, old_values, returns, advantages,
             config: PPOConfig, valid: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """``valid``, where given: the steps to average over (the others are in the batch only
    because a recomputed belief needs its whole sequence)."""
    mean = torch.mean if valid is None else (lambda x: x[valid].mean())  # noqa: E731
    dist, values = policy(obs, beliefs)
    log_probs = dist.log_prob(actions)
    ratio = torch.exp(log_probs - old_log_probs)
    clipped = torch.clamp(ratio, 1.0 - config.clip, 1.0 + config.clip)
    policy_loss = -mean(torch.min(ratio * advantages, clipped * advantages))
    value_loss_of = VALUE_LOSSES[config.value_loss]
    value_losses = value_loss_of(values, returns)
    if config.clip_value_loss:
        kept_near = old_values + (values - old_values).clamp(-config.clip, config.clip)
        # As the thesis's code weighs it: half of the larger loss, for the Huber loss as well.
        value_losses = 0.5 * torch.max(value_losses, value_loss_of(kept_near, returns))
    value_loss = mean(value_losses)
    entropy = mean(dist.entropy())
    loss = policy_loss + config.value_loss_coef * value_loss - config.entropy_coef * entropy
    clip_fraction = mean(((ratio - 1).abs() > config.clip).float())
    return loss, dict(zip(STATS, (policy_loss.item(), value_loss.item(), entropy.item(), clip_fraction.item())))


class PPO:
    def __init__(self, policy: ActorCritic, config: PPOConfig, encoder: nn.Module | None = None):
        """``encoder``: also trained by the RL loss (RL², or variBAD's RL-through-encoder ablation)."""
        if config.value_loss not in VALUE_LOSSES:
            raise ValueError(f"ppo.value_loss must be one of {', '.join(VALUE_LOSSES)}, got {config.value_loss!r}")
        self.policy = policy
        self.config = config
        self.parameters = [*policy.parameters(), *(encoder.parameters() if encoder is not None else ())]
        self.optimiser = torch.optim.Adam(self.parameters, lr=config.lr, eps=config.eps)

    def update(self, rollout: Rollout, normalise_obs, normalise_belief, generator: torch.Generator | None = None,
               recompute_beliefs=None) -> dict[str, float]:
        """PPO epochs over minibatches of the rollout.

        Without ``recompute_beliefs`` the stored (detached) beliefs are used and minibatches are
        random steps. With it, minibatches are groups of environments and
        ``recompute_beliefs(envs)`` gives their [T, n, F] belief features with gradients, so the
        RL loss trains the encoder through time.
        """
        c = self.config
        valid = rollout.valid
        returns = compute_gae(rollout.rewards, rollout.values, rollout.last_value, rollout.masks,
                              rollout.bad_masks, c.gamma, c.gae_lambda, c.use_proper_time_limits, valid)
        advantages = returns - rollout.values
        counted = advantages if valid is None else advantages[valid]
        advantages = (advantages - counted.mean()) / (counted.std() + 1e-5)
        steps, num_envs = returns.shape
        # Minibatches of steps draw from the valid ones; those of whole environments keep every step.
        valid_steps = None if valid is None else valid.reshape(-1).nonzero().squeeze(1)
        stats: dict[str, float] = {}
        for _ in range(c.epochs):
            if recompute_beliefs is None and valid_steps is None:
                order, units = torch.randperm(steps * num_envs, generator=generator), steps * num_envs
            elif recompute_beliefs is None:
                order, units = valid_steps[torch.randperm(len(valid_steps), generator=generator)], len(valid_steps)
            else:
                order, units = torch.randperm(num_envs, generator=generator), num_envs
            # Fewer units (environments) than minibatches: one unit each.
            batches = min(c.num_minibatch, units)
            size = units // batches
            for start in range(0, size * batches, size):
                idx = order[start:start + size]
                by_env = recompute_beliefs is not None
                obs, actions, old_log_probs, old_values, targets, advantage = (
                    _select(x, idx, by_env) for x in (rollout.obs, rollout.actions, rollout.log_probs, rollout.values,
                                                      returns, advantages))
                beliefs = _flat(recompute_beliefs(idx)) if by_env else _select(rollout.beliefs, idx, False)
                weights = _select(valid, idx, True) if by_env and valid is not None else None
                loss, stats = ppo_loss(self.policy, normalise_obs(obs), normalise_belief(beliefs), actions,
                                       old_log_probs, old_values, targets, advantage, c, weights)
                self.optimiser.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(self.parameters, c.max_grad_norm)
                self.optimiser.step()
        return stats


def _flat(x: torch.Tensor) -> torch.Tensor:
    """[T, N, ...] -> [T * N, ...] (also where ... is empty: the average policy's belief)."""
    return x.reshape(x.shape[0] * x.shape[1], *x.shape[2:])


def _select(x: torch.Tensor, idx: torch.Tensor, by_env: bool) -> torch.Tensor:
    """Steps ``idx`` of the flattened rollout, or every step of environments ``idx``."""
    return _flat(x[:, idx]) if by_env else _flat(x)[idx]
