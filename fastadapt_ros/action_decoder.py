"""MeLIBA's model of another agent: its next moves from a latent sample of the belief over it.

Trained with the encoder as MeLIBA's VAE (``training.meliba``); it travels in the checkpoint, as
the reward decoder does, so that a deployed agent's belief can be read as a prediction.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fastadapt_ros.architecture import ActionDecoderArchitecture
from fastadapt_ros.belief_encoder import relu_layers


class OtherAgentDecoder(nn.Module):
    """p(u_k | s_k, m, m_k) for the steps k = t, t+1, ... after a belief q_t: logits of the other
    agent's move at each of them, from one sample (m, m_t) of q_t and the states s_k in between.

    The sample's features join every future state's embedding; a GRU over them, from a zero
    hidden state, carries the mental state on from m_t to each m_k, as the other agent's own
    memory of the game would.
    """

    def __init__(self, arch: ActionDecoderArchitecture, permanent_dim: int, temporal_dim: int, obs_size: int):
        super().__init__()
        self.arch = arch
        self.permanent_dim = permanent_dim
        self.permanent = nn.Linear(permanent_dim, arch.permanent_layer)
        self.temporal = nn.Linear(arch.permanent_layer + temporal_dim, arch.temporal_layer) if temporal_dim else None
        width = arch.temporal_layer if temporal_dim else arch.permanent_layer
        self.state_embedding = nn.Linear(obs_size, arch.state_embedding_size)
        self.trunk = relu_layers([width + arch.state_embedding_size, *arch.layers])
        width = arch.layers[-1] if arch.layers else width + arch.state_embedding_size
        self.gru = nn.GRU(width, arch.gru_hidden_size) if arch.gru_hidden_size else None
        width = arch.gru_hidden_size or width
        self.head = nn.Sequential(relu_layers([width, *arch.output_layers]),
                                  nn.Linear(arch.output_layers[-1] if arch.output_layers else width,
                                            arch.other_actions))

    def forward(self, latent: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """Logits [K, N, other_actions] from latents [N, L] and the states [K, N, D] that follow."""
        x = F.relu(self.permanent(latent[..., :self.permanent_dim]))
        if self.temporal is not None:
            x = F.relu(self.temporal(torch.cat((x, latent[..., self.permanent_dim:]), dim=-1)))
        x = x.expand(states.shape[0], *x.shape)
        x = self.trunk(torch.cat((x, F.relu(self.state_embedding(states))), dim=-1))
        if self.gru is not None:
            x, _ = self.gru(x)
        return self.head(x)
