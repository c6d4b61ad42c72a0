"""variBAD's encoder: a GRU over (action, reward, next state) giving the belief q(m | history).

The belief is a diagonal Gaussian (mean, log-variance) over a latent task m. Before the first
transition of a task it is the prior, with a zero hidden state: N(0, I), or with a learned prior
the heads' output for that hidden state. MeLIBA's encoder is the same with a hierarchical latent
(m, m_t): m from the layers after the GRU, m_t from further layers stacked on them.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from fastadapt_ros.architecture import EncoderArchitecture


@dataclass
class Belief:
    """A batch of beliefs: GRU hidden state [B, H * layers] (every layer's, the bottom one first),
    mean [B, L] and log-variance [B, L]."""

    hidden: torch.Tensor
    mean: torch.Tensor
    logvar: torch.Tensor

    def where(self, mask: torch.Tensor, other: "Belief") -> "Belief":
        """This belief where ``mask`` [B] is true, ``other`` elsewhere."""
        m = mask.reshape(-1, 1)
        return Belief(torch.where(m, self.hidden, other.hidden), torch.where(m, self.mean, other.mean),
                      torch.where(m, self.logvar, other.logvar))

    @property
    def features(self) -> torch.Tensor:
        """What the policy sees of the belief: [mean, logvar]."""
        return torch.cat((self.mean, self.logvar), dim=-1)


def relu_layers(sizes: list[int]) -> nn.Sequential:
    """Linear layers of these widths, each followed by a ReLU (none for a single width)."""
    layers: list[nn.Module] = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
    return nn.Sequential(*layers)


class BeliefEncoder(nn.Module):
    def __init__(self, arch: EncoderArchitecture, obs_size: int, action_size: int):
        super().__init__()
        self.arch = arch
        self.state_embedding = nn.Linear(obs_size, arch.state_embedding_size)
        self.action_embedding = (
            nn.Linear(action_size, arch.action_embedding_size) if arch.action_embedding_size else None
        )
        self.reward_embedding = nn.Linear(1, arch.reward_embedding_size)
        embedded = arch.state_embedding_size + arch.action_embedding_size + arch.reward_embedding_size
        self.before_gru = relu_layers([embedded, *arch.layers_before_gru])
        gru_input = arch.layers_before_gru[-1] if arch.layers_before_gru else embedded
        self.gru = nn.GRU(gru_input, arch.gru_hidden_size)
        # The layers above the first as GRUs of their own, so that every step's hidden state of each
        # is there to carry (nn.GRU's num_layers gives the lower layers' at the last step only).
        self.upper_grus = nn.ModuleList(nn.GRU(arch.gru_hidden_size, arch.gru_hidden_size)
                                        for _ in range(arch.gru_layers - 1))
        if arch.orthogonal_gru:
            for gru in (self.gru, *self.upper_grus):
                for name, parameter in gru.named_parameters():
                    if name.startswith("weight"):
                        nn.init.orthogonal_(parameter)
                    else:
                        nn.init.zeros_(parameter)
        self.after_gru = relu_layers([arch.gru_hidden_size, *arch.layers_after_gru])
        head_input = arch.layers_after_gru[-1] if arch.layers_after_gru else arch.gru_hidden_size
        self.mean_head = nn.Linear(head_input, arch.latent_dim)
        self.logvar_head = nn.Linear(head_input, arch.latent_dim)
        if arch.temporal_latent_dim:
            self.temporal_layers = relu_layers([head_input, *arch.temporal_layers])
            temporal_input = arch.temporal_layers[-1] if arch.temporal_layers else head_input
            self.temporal_mean_head = nn.Linear(temporal_input, arch.temporal_latent_dim)
            self.temporal_logvar_head = nn.Linear(temporal_input, arch.temporal_latent_dim)

    def prior(self, batch_size: int) -> Belief:
        p = next(self.parameters())
        zeros = lambda n: torch.zeros(batch_size, n, dtype=p.dtype, device=p.device)  # noqa: E731
        hidden = zeros(self.arch.gru_hidden_size * self.arch.gru_layers)
        if self.arch.learned_prior:
            return Belief(hidden, *self._heads(hidden))
        return Belief(hidden, zeros(self.arch.belief_size), zeros(self.arch.belief_size))

    def _embed(self, action: torch.Tensor, reward: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        parts = [F.relu(self.state_embedding(next_obs))]
        if self.action_embedding is not None:
            parts.append(F.relu(self.action_embedding(action)))
        parts.append(F.relu(self.reward_embedding(reward)))
        return self.before_gru(torch.cat(parts, dim=-1))

    def _heads(self, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.after_gru(hidden[..., -self.arch.gru_hidden_size:])  # the top layer's
        mean, logvar = self.mean_head(features), self.logvar_head(features)
        if not self.arch.temporal_latent_dim:
            return mean, logvar
        deeper = self.temporal_layers(features)
        return (torch.cat((mean, self.temporal_mean_head(deeper)), dim=-1),
                torch.cat((logvar, self.temporal_logvar_head(deeper)), dim=-1))

    def update(self, belief: Belief, action: torch.Tensor, reward: torch.Tensor,
               next_obs: torch.Tensor) -> Belief:
        """One filtering step: the belief after a transition. Inputs are [B, ...]."""
        return self.sequence(belief, action[None], reward[None], next_obs[None])[-1]

    def sequence(self, belief: Belief, actions: torch.Tensor, rewards: torch.Tensor,
                 next_obs: torch.Tensor) -> list[Belief]:
        """Beliefs after each transition of [T, B, ...] sequences, starting from ``belief``.

        The same GRU weights run once over the whole sequence, which is what training uses;
        ``update`` is this with T = 1, so deployment and training compute the same beliefs.
        """
        x = self._embed(actions, rewards, next_obs)
        layers = []
        for gru, hidden in zip((self.gru, *self.upper_grus), belief.hidden.split(self.arch.gru_hidden_size, dim=-1)):
            x, _ = gru(x, hidden[None].contiguous())
            layers.append(x)
        hiddens = torch.cat(layers, dim=-1) if len(layers) > 1 else x
        means, logvars = self._heads(hiddens)
        return [Belief(h, m, lv) for h, m, lv in zip(hiddens, means, logvars)]
