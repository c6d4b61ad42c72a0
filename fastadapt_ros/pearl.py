"""PEARL's agent (Rakelly et al. 2019): a posterior over a task variable z from a set of
transitions, and a policy acting on (state, z). The thesis compares variBAD against it (figure 6.5).

The context encoder maps each transition (s, a, r[, s']) on its own to a Gaussian factor
N(μ_i, σ_i²) over z; the posterior over z given the context is their normalised product,

    σ² = 1 / Σ_i σ_i⁻²,    μ = σ² Σ_i μ_i σ_i⁻²,

which does not depend on the transitions' order (PEARL's permutation-invariant encoder; like its
code, the prior N(0, I) is not one of the factors, and an empty context is the prior). The agent
acts with one sample of z held for a whole episode (posterior sampling): the first episode of a
task with z from the prior, each later one with z drawn from the posterior of the episodes so far.
The policy is SAC's tanh-squashed Gaussian, scaled to the action bounds.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from fastadapt_ros.spaces import SpaceSpec

#: SAC's usual bounds on the policy's log standard deviation.
LOG_STD_RANGE = (-20.0, 2.0)
#: Smallest variance of a factor, so that a confident one cannot divide by zero.
MIN_VARIANCE = 1e-7


@dataclass(frozen=True)
class PearlArchitecture:
    latent_dim: int = 5
    #: Layers of the policy and of the critics (PEARL's net_size 300, three layers).
    layers: tuple[int, ...] = (300, 300, 300)
    encoder_layers: tuple[int, ...] = (200, 200, 200)
    #: The encoder also sees s' (PEARL's use_next_obs_in_context: where the dynamics vary).
    context_next_obs: bool = False

    def context_size(self, obs_size: int, action_size: int) -> int:
        return obs_size * (2 if self.context_next_obs else 1) + action_size + 1

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PearlArchitecture":
        values = dict(data)
        for key in ("layers", "encoder_layers"):
            if key in values:
                values[key] = tuple(values[key])
        return cls(**values)


def mlp(inputs: int, layers: tuple[int, ...], outputs: int) -> nn.Sequential:
    sizes = [inputs, *layers]
    modules: list[nn.Module] = []
    for a, b in zip(sizes, sizes[1:]):
        modules += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*modules, nn.Linear(sizes[-1], outputs))


def product_of_gaussians(means: torch.Tensor, variances: torch.Tensor,
                         mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The normalised product of the factors [B, N, L] (``mask`` [B, N]: those that count), per
    batch row: mean and variance [B, L]; a row without factors is the prior N(0, I)."""
    precision = 1.0 / variances.clamp(min=MIN_VARIANCE)
    if mask is not None:
        precision = precision * mask[..., None]
    total = precision.sum(1)
    empty = total == 0
    variance = torch.where(empty, torch.ones_like(total), 1.0 / total.clamp(min=MIN_VARIANCE))
    mean = torch.where(empty, torch.zeros_like(total), variance * (means * precision).sum(1))
    return mean, variance


def squashed_sample(mean: torch.Tensor, std: torch.Tensor, generator: torch.Generator | None = None):
    """A sample u ↦ tanh(u) in [-1, 1]^A of the Gaussian (mean, std) [B, A], reparameterised, and its
    log-probability [B]."""
    pre_tanh = mean + std * torch.randn(mean.shape, generator=generator)
    log_prob = torch.distributions.Normal(mean, std).log_prob(pre_tanh).sum(-1)
    # The change of variables through tanh, in a form that stays finite at saturation.
    log_prob = log_prob - (2 * (torch.log(torch.tensor(2.0)) - pre_tanh - F.softplus(-2 * pre_tanh))).sum(-1)
    return torch.tanh(pre_tanh), log_prob


class PearlAgent(nn.Module):
    """The deployable part of a PEARL agent: context encoder and policy (the critics train it)."""

    def __init__(self, arch: PearlArchitecture, observation_spec: SpaceSpec, action_spec: SpaceSpec):
        super().__init__()
        if action_spec.is_discrete:
            raise ValueError("PEARL's SAC policy acts in continuous actions")
        self.arch, self.observation_spec, self.action_spec = arch, observation_spec, action_spec
        obs, actions = observation_spec.size, action_spec.size
        self.encoder = mlp(arch.context_size(obs, actions), arch.encoder_layers, 2 * arch.latent_dim)
        self.policy = mlp(obs + arch.latent_dim, arch.layers, 2 * actions)
        self.register_buffer("action_low", torch.as_tensor(action_spec.low, dtype=torch.float32))
        self.register_buffer("action_high", torch.as_tensor(action_spec.high, dtype=torch.float32))

    def context(self, obs, actions, rewards, next_obs) -> torch.Tensor:
        """Transitions [..., D], [..., A], [...], [..., D] as the encoder takes them."""
        parts = [obs, actions, rewards[..., None]] + ([next_obs] if self.arch.context_next_obs else [])
        return torch.cat(parts, dim=-1)

    def factors(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Each transition's Gaussian factor over z: means and variances [..., L]."""
        out = self.encoder(context)
        mean, raw = out.split(self.arch.latent_dim, dim=-1)
        return mean, F.softplus(raw)

    def posterior(self, context: torch.Tensor, mask: torch.Tensor | None = None):
        """q(z | context) for contexts [B, N, C]: mean and variance [B, L]."""
        return product_of_gaussians(*self.factors(context), mask)

    def prior(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.zeros(batch, self.arch.latent_dim), torch.ones(batch, self.arch.latent_dim)

    @staticmethod
    def sample_z(mean: torch.Tensor, variance: torch.Tensor, generator: torch.Generator | None = None):
        return mean + variance.sqrt() * torch.randn(mean.shape, generator=generator)

    def policy_distribution(self, obs: torch.Tensor, z: torch.Tensor):
        """The policy's Gaussian before the squashing: mean and standard deviation [B, A]."""
        mean, log_std = self.policy(torch.cat([obs, z], dim=-1)).chunk(2, dim=-1)
        return mean, log_std.clamp(*LOG_STD_RANGE).exp()

    def sample_action(self, obs: torch.Tensor, z: torch.Tensor, generator: torch.Generator | None = None):
        """A squashed sample u ↦ tanh(u) in [-1, 1]^A (reparameterised) and its log-probability [B]."""
        return squashed_sample(*self.policy_distribution(obs, z), generator)

    def act(self, obs: torch.Tensor, z: torch.Tensor, deterministic: bool,
            generator: torch.Generator | None = None) -> torch.Tensor:
        """Actions [B, A] in [-1, 1] (``applied_action`` scales them to the bounds)."""
        if deterministic:
            return torch.tanh(self.policy_distribution(obs, z)[0])
        return self.sample_action(obs, z, generator)[0]

    def applied_action(self, squashed: torch.Tensor) -> torch.Tensor:
        """[-1, 1] actions as the environment takes them, within its bounds."""
        return self.action_low + (squashed + 1) * 0.5 * (self.action_high - self.action_low)
