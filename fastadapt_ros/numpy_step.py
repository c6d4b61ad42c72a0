"""The agent's step, and its reward prediction, in NumPy: for one message, and for a batch.

For a batch of one, PyTorch's per-operation dispatch costs more than the arithmetic of these
small networks (a TorchScript trace of ``Agent.step`` still took ~0.15 ms, twice that inside
a busy node). The same weights run here as plain float32 NumPy in about a fifth of that; for the
trainer's batches of 16 it is still several times faster.

``NumpyStep`` mirrors ``Agent.step(..., deterministic=True)`` for one message and, through
``update``, ``condition`` and ``policy_outputs``, the same layers for a batch [N, ...] (which
``training.rollout_step`` samples from in PyTorch); ``NumpyRewardPrediction`` mirrors
``RewardDecoder.forward``. The tests hold them to the PyTorch modules for every architecture.
Sums are ordered differently, so results agree to float32 rounding, not bit for bit.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from fastadapt_ros.agent import Agent
from fastadapt_ros.fast_tanh import Tanh
from fastadapt_ros.running_normaliser import RunningNormaliser


def _f32(tensor: torch.Tensor) -> np.ndarray:
    return tensor.detach().to(torch.float32).numpy().copy()


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    # The tanh form: exp(-x) overflows (and warns) for the saturated gates large rewards give.
    return 0.5 * (1.0 + np.tanh(0.5 * x))


class _Linear:
    def __init__(self, linear: nn.Linear):
        self.weight_t, self.bias = np.ascontiguousarray(_f32(linear.weight).T), _f32(linear.bias)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """x [..., in] -> [..., out]."""
        return x @ self.weight_t + self.bias


class _Chain:
    """An ``nn.Sequential`` of Linear, ReLU, Tanh and Identity layers (all the agent uses)."""

    _ACTIVATIONS = {nn.ReLU: _relu, nn.Tanh: np.tanh, Tanh: np.tanh}

    def __init__(self, module: nn.Module):
        modules = list(module) if isinstance(module, nn.Sequential) else [module]
        self.layers = []
        for m in modules:
            if isinstance(m, nn.Linear):
                self.layers.append(_Linear(m))
            elif type(m) in self._ACTIVATIONS:
                self.layers.append(self._ACTIVATIONS[type(m)])
            elif not isinstance(m, nn.Identity):
                raise TypeError(f"no NumPy version of {type(m).__name__}")

    def __call__(self, x: np.ndarray) -> np.ndarray:
        for layer in self.layers:
            x = layer(x)
        return x


class _Normaliser:
    def __init__(self, normaliser: RunningNormaliser):
        # As RunningNormaliser.forward: statistics cast to float32 after the float64 square root.
        self.mean = _f32(normaliser.mean)
        self.std = _f32(torch.sqrt(normaliser.var + normaliser.epsilon))
        self.clip = np.float32(normaliser.clip)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        # minimum/maximum: half the call overhead of np.clip at this size
        return np.minimum(np.maximum((x - self.mean) / self.std, -self.clip), self.clip)


class _GRUCell:
    """One step of a one-layer ``nn.GRU`` (PyTorch's gate order and equations: r, z, n)."""

    def __init__(self, gru: nn.GRU):
        if gru.num_layers != 1 or gru.bidirectional:
            raise TypeError("only a one-layer, one-directional GRU has a NumPy version")
        self.w_ih, self.b_ih = np.ascontiguousarray(_f32(gru.weight_ih_l0).T), _f32(gru.bias_ih_l0)
        self.w_hh, self.b_hh = np.ascontiguousarray(_f32(gru.weight_hh_l0).T), _f32(gru.bias_hh_l0)
        self.size = gru.hidden_size

    def __call__(self, x: np.ndarray, h: np.ndarray) -> np.ndarray:
        gx, gh, n = x @ self.w_ih + self.b_ih, h @ self.w_hh + self.b_hh, self.size
        gates = _sigmoid(gx[..., :2 * n] + gh[..., :2 * n])  # reset and update together: fewer NumPy calls
        reset, update = gates[..., :n], gates[..., n:]
        candidate = np.tanh(gx[..., 2 * n:] + reset * gh[..., 2 * n:])
        return candidate + update * (h - candidate)  # (1 - update) * candidate + update * h


class NumpyStep:
    """``Agent.step`` for one message: (hidden, mean, logvar, applied action) as 1-D arrays.

    Raises ``ValueError`` for a multi-task oracle (it needs the true task) and ``TypeError`` for
    a layer without a NumPy version.
    """

    def __init__(self, agent: Agent):
        if agent.is_oracle:
            raise ValueError("a multi-task oracle acts on the true task: it has no deployable step")
        encoder, policy = agent.encoder, agent.policy
        self.discrete = agent.action_space.is_discrete
        self.action_n = agent.action_space.n if self.discrete else 0
        self.state_embedding = _Linear(encoder.state_embedding)
        self.action_embedding = None if encoder.action_embedding is None else _Linear(encoder.action_embedding)
        self.reward_embedding = _Linear(encoder.reward_embedding)
        self.before_gru, self.after_gru = _Chain(encoder.before_gru), _Chain(encoder.after_gru)
        self.grus = [_GRUCell(gru) for gru in (encoder.gru, *encoder.upper_grus)]
        self.mean_head, self.logvar_head = _Linear(encoder.mean_head), _Linear(encoder.logvar_head)
        self.temporal = None if not encoder.arch.temporal_latent_dim else (
            _Chain(encoder.temporal_layers), _Linear(encoder.temporal_mean_head), _Linear(encoder.temporal_logvar_head))
        self.obs_normaliser, self.belief_normaliser = _Normaliser(agent.obs_normaliser), \
            _Normaliser(agent.belief_normaliser)
        self.vae_normalised_states = agent.arch.vae_normalised_states
        self.belief_input = agent.arch.belief_input  # deterministic, a sampled one is its mean
        self.policy_state, self.policy_belief = _Chain(policy.state_embedding), _Chain(policy.belief_embedding)
        self.trunk, self.action_head = _Chain(policy.trunk), _Linear(policy.action_head)
        self.critic_trunk = None if policy.critic_trunk is None else _Chain(policy.critic_trunk)
        self.value_head = _Linear(policy.value_head)
        self.squash = not self.discrete and policy.arch.squash_action_mean
        if not self.discrete:
            self.action_map = tuple(a.numpy() for a in agent.action_map)
            # the affine map costs ~1 us a message; only normalised actions need it
            self.normalised_actions = policy.arch.normalised_actions
        with torch.no_grad():  # the encoder's own prior (N(0, I) or learned), computed once
            prior = encoder.prior(1)
        self.prior = tuple(part[0].numpy().astype(np.float32) for part in (prior.hidden, prior.mean, prior.logvar))

    def encoder_action(self, action: np.ndarray) -> np.ndarray:
        if not self.discrete:
            return action
        one_hot = np.zeros(self.action_n, dtype=np.float32)
        one_hot[int(action[0])] = 1.0
        return one_hot

    def update(self, hidden, encoder_action, reward, obs):
        """The encoder's step, for one message or a batch: hidden [..., H * layers], the previous
        action as the encoder takes it [..., A], reward [..., 1] and ``obs`` as the encoder takes it
        (normalised or raw) [..., D]; returns (hidden, mean, logvar)."""
        parts = [_relu(self.state_embedding(obs))]
        if self.action_embedding is not None:
            parts.append(_relu(self.action_embedding(encoder_action)))
        parts.append(_relu(self.reward_embedding(reward)))
        x = self.before_gru(np.concatenate(parts, axis=-1))
        if len(self.grus) == 1:  # the usual case, without the split and join (a few us a message)
            hidden = x = self.grus[0](x, hidden)
        else:
            hiddens = []
            for gru, h in zip(self.grus, np.split(hidden, len(self.grus), axis=-1)):
                x = gru(x, h)
                hiddens.append(x)
            hidden = np.concatenate(hiddens, axis=-1)
        features = self.after_gru(x)
        mean, logvar = self.mean_head(features), self.logvar_head(features)
        if self.temporal is None:
            return hidden, mean, logvar
        layers, mean_head, logvar_head = self.temporal
        deeper = layers(features)
        return (hidden, np.concatenate((mean, mean_head(deeper)), axis=-1),
                np.concatenate((logvar, logvar_head(deeper)), axis=-1))

    def condition(self, mean, logvar):
        """What the policy conditions on, unnormalised, acting deterministically (a sampled
        belief's mean)."""
        if self.belief_input == "mean_logvar":
            return np.concatenate((mean, logvar), axis=-1)
        return mean if self.belief_input == "sample" else mean[..., :0]

    def policy_outputs(self, normalised_obs, condition, with_value: bool = False):
        """The action head's output [..., A] (logits, or the Gaussian's mean before squashing) and
        with ``with_value`` the critic's value [...] too."""
        x = np.concatenate((self.policy_state(normalised_obs), self.policy_belief(self.belief_normaliser(condition))),
                           axis=-1)
        features = self.trunk(x)
        logits = self.action_head(features)
        if not with_value:
            return logits
        critic = self.value_head(features if self.critic_trunk is None else self.critic_trunk(x))
        return logits, critic[..., 0]

    def _act(self, normalised_obs, mean, logvar) -> np.ndarray:
        logits = self.policy_outputs(normalised_obs, self.condition(mean, logvar))
        if self.discrete:
            return np.array([np.argmax(logits)], dtype=np.int64)
        mean_action = np.tanh(logits) if self.squash else logits
        low, high, scale, offset = self.action_map
        action = np.minimum(np.maximum(mean_action, low), high)
        return action * scale + offset if self.normalised_actions else action

    def __call__(self, belief: tuple, obs: np.ndarray, prev_action: np.ndarray | None, reward: float,
                 is_transition: bool, new_task: bool) -> tuple[np.ndarray, ...]:
        """The step for one message from ``belief`` (hidden, mean, logvar); obs float32;
        prev_action as applied."""
        hidden, mean, logvar = self.prior if new_task else belief
        normalised = self.obs_normaliser(obs)  # once, for the policy and, where it takes them so, the encoder
        if is_transition:
            hidden, mean, logvar = self.update(hidden, self.encoder_action(prev_action),
                                               np.array([reward], dtype=np.float32),
                                               normalised if self.vae_normalised_states else obs)
        return hidden, mean, logvar, self._act(normalised, mean, logvar)


class NumpyRewardPrediction:
    """``RewardDecoder.forward`` for one transition: the decoder's raw output (a float)."""

    def __init__(self, agent: Agent, step: NumpyStep):
        decoder = agent.reward_decoder
        self.encoder_action = step.encoder_action
        self.obs_normaliser = step.obs_normaliser if step.vae_normalised_states else None
        self.trunk, self.head = _Chain(decoder.trunk), _Linear(decoder.head)
        self.cell_grid = decoder.arch.cell_grid
        if self.cell_grid:
            return
        self.state_embedding = _Linear(decoder.state_embedding)
        self.action_embedding = None if decoder.action_embedding is None else _Linear(decoder.action_embedding)
        self.prev_state = decoder.arch.input_prev_state

    def __call__(self, latent, prev_obs, action, next_obs) -> float:
        if self.obs_normaliser is not None:
            prev_obs, next_obs = self.obs_normaliser(prev_obs), self.obs_normaliser(next_obs)
        if self.cell_grid:
            cell = np.minimum(np.maximum(np.rint(next_obs), 0), np.array(self.cell_grid) - 1).astype(np.int64)
            return float(self.head(self.trunk(latent))[np.ravel_multi_index(tuple(cell), self.cell_grid)])
        parts = [latent, _relu(self.state_embedding(next_obs))]
        if self.prev_state:
            parts.append(_relu(self.state_embedding(prev_obs)))
        if self.action_embedding is not None:
            parts.append(_relu(self.action_embedding(self.encoder_action(action))))
        return float(self.head(self.trunk(np.concatenate(parts)))[0])
