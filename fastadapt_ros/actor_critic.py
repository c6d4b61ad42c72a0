"""The policy: an actor-critic on (normalised state, normalised belief features).

Layout as in variBAD: tanh embeddings of the state and of the belief, a tanh trunk, then a
Gaussian (continuous) or categorical (discrete) action head; the value head sits on the same
trunk or, with ``separate_critic``, on tanh layers of its own. Linear layers start "normc"
(columns of unit norm, zero bias), or as the thesis's code starts them (``initialisation``).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.distributions import Categorical, Distribution, Normal

from fastadapt_ros.architecture import PolicyArchitecture
from fastadapt_ros.fast_tanh import Tanh, tanh


def normc_(linear: nn.Linear, gain: float = 1.0) -> nn.Linear:
    with torch.no_grad():
        weight = torch.randn_like(linear.weight)
        linear.weight.copy_(gain * weight / weight.norm(dim=1, keepdim=True))
        linear.bias.zero_()
    return linear


class DiagonalGaussian(Normal):
    """Independent Gaussian per action element: log-probabilities summed over the last dim."""

    def log_prob(self, value):
        return super().log_prob(value).sum(-1)

    def entropy(self):
        return super().entropy().sum(-1)

    @property
    def mode(self):
        return self.mean


#: PolicyArchitecture.initialisation: the normc gain of the tanh layers, and how the embeddings
#: and the value head start (PyTorch's default leaves a new nn.Linear as it is).
INITIALISATIONS = {"normc": (1.0, normc_), "varibad_code": (5.0 / 3.0, lambda linear: linear)}


@dataclass
class PolicyOutput:
    action: torch.Tensor
    log_prob: torch.Tensor
    value: torch.Tensor
    #: What the policy conditioned on besides the state (the belief features, a sample of the
    #: belief, or the oracle's task), before normalisation: what PPO must see again.
    condition: torch.Tensor | None = None


class ActorCritic(nn.Module):
    def __init__(self, arch: PolicyArchitecture, obs_size: int, belief_size: int,
                 action_size: int, discrete: bool):
        super().__init__()
        if arch.initialisation not in INITIALISATIONS:
            raise ValueError(f"policy initialisation must be one of {', '.join(INITIALISATIONS)}, "
                             f"got {arch.initialisation!r}")
        self.arch = arch
        self.discrete = discrete
        hidden_gain, other = INITIALISATIONS[arch.initialisation]
        self.state_embedding = self._embedding(obs_size, arch.state_embedding_dim, other)
        self.belief_embedding = self._embedding(belief_size, arch.belief_embedding_dim, other)
        inputs = (arch.state_embedding_dim or obs_size) + (arch.belief_embedding_dim or belief_size)
        self.trunk, width = self._tanh_layers(inputs, arch.layers, hidden_gain)
        self.critic_trunk = self._tanh_layers(inputs, arch.layers, hidden_gain)[0] if arch.separate_critic else None
        self.value_head = other(nn.Linear(width, 1))
        self.action_head = normc_(nn.Linear(width, action_size), gain=0.01)
        self.log_std = None if discrete else nn.Parameter(torch.full((action_size,), arch.initial_log_std))

    @staticmethod
    def _tanh_layers(width: int, sizes: tuple[int, ...], gain: float) -> tuple[nn.Sequential, int]:
        layers: list[nn.Module] = []
        for hidden in sizes:
            layers += [normc_(nn.Linear(width, hidden), gain), Tanh()]
            width = hidden
        return nn.Sequential(*layers), width

    @staticmethod
    def _embedding(size: int, dim: int, initialise) -> nn.Module:
        return nn.Sequential(initialise(nn.Linear(size, dim)), Tanh()) if dim else nn.Identity()

    def forward(self, obs: torch.Tensor, belief_features: torch.Tensor) -> tuple[Distribution, torch.Tensor]:
        x = torch.cat((self.state_embedding(obs), self.belief_embedding(belief_features)), dim=-1)
        features = self.trunk(x)
        value = self.value_head(features if self.critic_trunk is None else self.critic_trunk(x)).squeeze(-1)
        return self.distribution(self.action_head(features)), value

    def distribution(self, logits: torch.Tensor) -> Distribution:
        """The action distribution given the action head's output."""
        # The network's outputs are valid parameters by construction: checking them every call
        # costs a fifth of a deployed agent's step.
        if self.discrete:
            return Categorical(logits=logits, validate_args=False)
        mean = tanh(logits) if self.arch.squash_action_mean else logits
        return DiagonalGaussian(mean, self.log_std.exp().expand_as(mean), validate_args=False)
