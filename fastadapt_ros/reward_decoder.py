"""variBAD's decoders: a transition's reward (and, optionally, next state) from a latent task sample.

Trained with the encoder as the VAE (see ``training.vae``); it travels in the checkpoint so that
a deployed agent can say what its belief predicts (per-cell goal probabilities in Gridworld,
the surprise of an observed reward).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from fastadapt_ros.architecture import RewardDecoderArchitecture, StateDecoderArchitecture


def _decode(trunk: nn.Sequential, head: nn.Linear, latent: torch.Tensor,
            transition: list[torch.Tensor]) -> torch.Tensor:
    """head(trunk([latent, *transition])), the inputs broadcast against each other.

    The broadcast concatenation is never built: the first layer meets the latent and the
    transition with their own columns of its weight, at their own shapes, and the two products
    broadcast when added. The ELBO decodes every transition from every timestep's latent, T^2
    rows, so this saves most of the VAE update's work.
    """
    shape = torch.broadcast_shapes(*(p.shape[:-1] for p in transition))
    transition = torch.cat([p.expand(*shape, p.shape[-1]) for p in transition], dim=-1)
    first, *rest = [*trunk, head]
    width = latent.shape[-1]
    x = F.linear(transition, first.weight[:, width:], first.bias) + F.linear(latent, first.weight[:, :width])
    for layer in rest:
        x = layer(x)
    return x


def take_cells(per_cell: torch.Tensor, cell: torch.Tensor) -> torch.Tensor:
    """per_cell[..., cell]: per_cell [..., C] and the cell indices [...] broadcast against each other.

    Along the dimensions where only the cells vary (the ELBO looks up every step's cell in each
    latent's output) the cells are gathered from one row rather than the row broadcast to them:
    gathered from the broadcast, the gradient was a zero-filled tensor of the whole broadcast
    shape times C, most of a Gridworld VAE update.
    """
    shape = torch.broadcast_shapes(per_cell.shape[:-1], cell.shape)
    n = len(shape)
    per_cell = per_cell.reshape((1,) * (n + 1 - per_cell.dim()) + per_cell.shape)
    cell = cell.reshape((1,) * (n - cell.dim()) + cell.shape)
    only_cells = [d for d in range(n) if per_cell.shape[d] == 1 < shape[d]]
    rest = [d for d in range(n) if d not in only_cells]
    rest_shape = [shape[d] for d in rest]
    order = rest + only_cells
    rows = per_cell.squeeze(only_cells).expand(*rest_shape, per_cell.shape[-1])
    index = cell.expand(shape).permute(order).reshape(*rest_shape, -1)
    picked = rows.gather(-1, index).reshape(*rest_shape, *(shape[d] for d in only_cells))
    return picked.permute([order.index(d) for d in range(n)])


class RewardDecoder(nn.Module):
    """p(r | m, s, a, s'): reward from a latent task sample and the transition."""

    def __init__(self, arch: RewardDecoderArchitecture, latent_dim: int, obs_size: int, action_size: int):
        super().__init__()
        self.arch = arch
        if arch.cell_grid:
            if obs_size != len(arch.cell_grid):
                raise ValueError(f"a decoder with one output per cell of a {arch.cell_grid} grid needs states of "
                                 f"{len(arch.cell_grid)} coordinates, not {obs_size}")
            self.state_embedding = self.action_embedding = None
            width, outputs = latent_dim, math.prod(arch.cell_grid)
            # Row-major strides: the flat output index of each cell.
            self.register_buffer("cell_strides", torch.tensor(
                [math.prod(arch.cell_grid[i + 1:]) for i in range(len(arch.cell_grid))]), persistent=False)
            self.register_buffer("cell_limits", torch.tensor(arch.cell_grid) - 1, persistent=False)
        else:
            self.state_embedding = nn.Linear(obs_size, arch.state_embedding_size)
            self.action_embedding = nn.Linear(action_size, arch.action_embedding_size) if arch.input_action else None
            width = latent_dim + arch.state_embedding_size * (2 if arch.input_prev_state else 1)
            width += arch.action_embedding_size if arch.input_action else 0
            outputs = 1
        layers: list[nn.Module] = []
        for hidden in arch.layers:
            layers += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        self.trunk = nn.Sequential(*layers)
        self.head = nn.Linear(width, outputs)
        if arch.normalise_targets:
            if arch.likelihood != "gaussian":
                raise ValueError("normalise_targets applies to a Gaussian reward likelihood only")
            # The largest |reward| training has seen, at least 1 (so that an untrained decoder
            # predicts rewards as they are): a buffer, so it travels in the checkpoint.
            self.register_buffer("reward_scale", torch.ones(()))

    def observe_rewards(self, rewards: torch.Tensor) -> None:
        """Widen the target scale to cover ``rewards`` (training calls this with every rollout)."""
        if self.arch.normalise_targets:
            self.reward_scale.copy_(torch.maximum(self.reward_scale, rewards.abs().max()))

    def _target(self, reward: torch.Tensor) -> torch.Tensor:
        return reward / self.reward_scale if self.arch.normalise_targets else reward

    def forward(self, latent, prev_obs, action, next_obs) -> torch.Tensor:
        """Predicted reward (in units of ``reward_scale`` with normalise_targets;
        ``expected_reward_signal`` gives it in reward units), or for a Bernoulli likelihood the
        logit of its being the goal reward.

        Inputs broadcast against each other, so one latent can decode many transitions.
        """
        if self.arch.cell_grid:
            return take_cells(self.head(self.trunk(latent)), self.cell_of(next_obs))
        transition = [F.relu(self.state_embedding(next_obs))]
        if self.arch.input_prev_state:
            transition.append(F.relu(self.state_embedding(prev_obs)))
        if self.action_embedding is not None:
            transition.append(F.relu(self.action_embedding(action)))
        return _decode(self.trunk, self.head, latent, transition).squeeze(-1)

    def cell_of(self, obs: torch.Tensor) -> torch.Tensor:
        """The flat index of the grid cell each state is in (clamped onto the grid)."""
        coordinates = torch.minimum(obs.round().long().clamp(min=0), self.cell_limits)
        return (coordinates * self.cell_strides).sum(-1)

    def expected_reward_signal(self, prediction: torch.Tensor) -> torch.Tensor:
        """The prediction as a reward (Gaussian) or as a probability of the goal reward (Bernoulli)."""
        if self.arch.likelihood == "bernoulli":
            return torch.sigmoid(prediction)
        return prediction * self.reward_scale if self.arch.normalise_targets else prediction

    def reconstruction_loss(self, prediction: torch.Tensor, reward: torch.Tensor) -> torch.Tensor:
        """Negative log-likelihood (up to a constant) of each reward; ``reward`` broadcasts."""
        reward = reward.expand_as(prediction)
        if self.arch.likelihood == "bernoulli":
            return F.binary_cross_entropy_with_logits(prediction, (reward > 0).to(prediction.dtype), reduction="none")
        return (prediction - self._target(reward)) ** 2



class StateDecoder(nn.Module):
    """p(s' | m, s, a): the next state from a latent task sample, the state and the action."""

    def __init__(self, arch: StateDecoderArchitecture, latent_dim: int, obs_size: int, action_size: int):
        super().__init__()
        self.state_embedding = nn.Linear(obs_size, arch.state_embedding_size)
        self.action_embedding = nn.Linear(action_size, arch.action_embedding_size)
        width = latent_dim + arch.state_embedding_size + arch.action_embedding_size
        layers: list[nn.Module] = []
        for hidden in arch.layers:
            layers += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        self.trunk = nn.Sequential(*layers)
        self.head = nn.Linear(width, obs_size)

    def forward(self, latent, prev_obs, action) -> torch.Tensor:
        transition = [F.relu(self.state_embedding(prev_obs)), F.relu(self.action_embedding(action))]
        return _decode(self.trunk, self.head, latent, transition)

    @staticmethod
    def reconstruction_loss(prediction: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """Squared error summed over the state's elements."""
        return ((prediction - next_obs) ** 2).sum(-1)
