"""HyperX's meta-training exploration bonuses (thesis chapter 8), used in training only.

- Hyper-state novelty r_hyper(s+) = ||f(s+) - g(s+)||^2, random network distillation on the
  hyper-state: the chosen state elements and what the policy conditions on (the belief mean
  and log-variance; the exact belief for the belief oracle). g is a fixed random prior network
  with its initial weights scaled up, f a predictor trained on recently visited hyper-states.
  With ``novelty_input="state"`` it sees the state alone (variBAD + r(s)), with "belief" the
  belief alone (r(b)): the thesis's ablations.
- VAE error r_error = -log p(r_t | s_{t-1}, a_{t-1}, s_t, m) (and -log p(s_t | s_{t-1}, a_{t-1}, m)
  with a state decoder), m one sample of the belief after the transition: high where the belief
  model has not yet learned to explain what the agent sees.

Each bonus is divided by a running std of its own discounted return, apart from the extrinsic
reward's, and weighted by a weight annealed linearly to zero over the run, so that the final
policy maximises the environment's return alone. The deployed agent never sees either.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from fastadapt_ros.agent import Agent
from fastadapt_ros.spaces import SpaceSpec
from training.config import ExplorationConfig
from training.return_scaler import ReturnScaler
from training.training_state import load_optimiser_state

#: What ``ExplorationBonuses`` reports per iteration, in this order.
STATS = ("bonus/hyperstate", "bonus/vae_error", "bonus/hyperstate_weight", "bonus/vae_error_weight",
         "bonus/rnd_loss")


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for fan_in, fan_out in zip(sizes[:-2], sizes[1:-1]):
        layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
    return nn.Sequential(*layers, nn.Linear(sizes[-2], sizes[-1]))


class RandomNetworkDistillation(nn.Module):
    """A fixed random prior network and a predictor trained to match it; their gap is novelty."""

    def __init__(self, input_size: int, config: ExplorationConfig):
        super().__init__()
        self.prior = _mlp([input_size, *config.rnd_prior_layers, config.rnd_output_dim])
        self.predictor = _mlp([input_size, *config.rnd_predictor_layers, config.rnd_output_dim])
        with torch.no_grad():  # a larger scale spreads the prior's outputs (thesis D.3: "wsi")
            for p in self.prior.parameters():
                p.mul_(config.rnd_weight_scale)
        self.prior.requires_grad_(False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Squared prediction error per input, [N]."""
        return (self.predictor(x) - self.prior(x)).pow(2).sum(-1)


class HyperStateBuffer:
    """The most recent hyper-states (a ring of ``capacity`` rows).

    Storage grows by doubling as the buffer fills: a 1e7-row buffer (the Gridworld's) is not
    allocated up front, and adding a rollout costs its own rows, not a copy of all before it.
    """

    def __init__(self, capacity: int, width: int):
        self.capacity, self.width = capacity, width
        self._storage = torch.zeros(0, width)
        self._size = self._next = 0

    @property
    def data(self) -> torch.Tensor:
        """The rows held, [size, width]."""
        return self._storage[: self._size]

    def add(self, rows: torch.Tensor) -> None:
        rows = rows[-self.capacity:]
        if self._size < self.capacity:
            grow = min(self.capacity - self._size, len(rows))
            self._reserve(self._size + grow)
            self._storage[self._size: self._size + grow] = rows[:grow]
            self._size += grow
            rows = rows[grow:]
            self._next = self._size % self.capacity
        if len(rows):
            index = (self._next + torch.arange(len(rows))) % self.capacity
            self._storage[index] = rows
            self._next = int((self._next + len(rows)) % self.capacity)

    def _reserve(self, rows: int) -> None:
        if rows > len(self._storage):
            storage = torch.empty(min(self.capacity, max(rows, 2 * len(self._storage))), self.width)
            storage[: self._size] = self.data
            self._storage = storage

    def sample(self, n: int, generator: torch.Generator | None) -> torch.Tensor:
        return self._storage[torch.randint(self._size, (n,), generator=generator)]

    def state(self) -> dict:
        return {"data": self.data, "next": self._next}

    def load_state(self, state: dict) -> None:
        self._storage, self._next = state["data"].clone(), state["next"]
        self._size = len(self._storage)


def state_element_indices(spec: SpaceSpec, names: tuple[str, ...]) -> list[int]:
    """Indices of the named observation elements (all of them for an empty tuple)."""
    if not names:
        return list(range(spec.size))
    unknown = [n for n in names if n not in spec.names]
    if unknown:
        raise ValueError(f"exploration.novelty_state_elements {unknown} are not observation elements; "
                         f"the observation has {list(spec.names)}")
    return [spec.names.index(n) for n in names]


#: What the novelty network sees for each ``novelty_input``: (the chosen state elements, the condition).
NOVELTY_INPUTS = {"hyperstate": (True, True), "state": (True, False), "belief": (False, True)}


class ExplorationBonuses:
    """The weighted, normalised bonus rewards of one training run, and the networks behind them."""

    def __init__(self, config: ExplorationConfig, agent: Agent, num_envs: int, gamma: float, total_frames: int):
        if config.novelty_input not in NOVELTY_INPUTS:
            raise ValueError(f"exploration.novelty_input must be one of {', '.join(NOVELTY_INPUTS)}, "
                             f"got {config.novelty_input!r}")
        if config.vae_error_weight and agent.reward_decoder is None:
            raise ValueError("the VAE error bonus needs a reward decoder; this agent has none")
        self.config, self.agent = config, agent
        self.anneal_frames = config.anneal_frames or total_frames
        self.state_index = state_element_indices(agent.observation_space, config.novelty_state_elements)
        self.sees_state, self.sees_condition = NOVELTY_INPUTS[config.novelty_input]
        self.rnd = None
        if config.hyperstate_weight:
            width = self.sees_state * len(self.state_index) + self.sees_condition * agent.arch.policy_condition_size
            self.rnd = RandomNetworkDistillation(width, config)
            self.optimiser = torch.optim.Adam(self.rnd.predictor.parameters(), lr=config.rnd_lr)
            self.buffer = HyperStateBuffer(config.rnd_buffer_size, width)
        clip = config.clip if config.clip > 0 else math.inf
        self.scalers = {name: ReturnScaler(num_envs, gamma, clip) for name in ("hyperstate", "vae_error")}
        self._new_hyperstates: list[torch.Tensor] = []
        self._raw: dict[str, list[float]] = {"hyperstate": [], "vae_error": []}
        self._updates = 0

    @property
    def enabled(self) -> bool:
        return bool(self.config.hyperstate_weight or self.config.vae_error_weight)

    def weights(self, frames: int) -> dict[str, float]:
        left = max(0.0, 1.0 - frames / self.anneal_frames) if self.config.anneal else 1.0
        return {"hyperstate": self.config.hyperstate_weight * left, "vae_error": self.config.vae_error_weight * left}

    def hyperstate(self, obs: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        """The novelty network's input: the chosen state elements and/or the condition."""
        parts = [obs[..., self.state_index]] * self.sees_state + [condition] * self.sees_condition
        return torch.cat(parts, -1)

    @torch.no_grad()
    def vae_error(self, mean: torch.Tensor, logvar: torch.Tensor, transition: dict[str, torch.Tensor]) -> torch.Tensor:
        """-log-likelihood of the transitions' rewards (and states) under one sample of the belief
        N(mean, exp(logvar)); any leading shape, [N] or [T, N]."""
        agent = self.agent
        latent = mean + torch.exp(0.5 * logvar) * torch.randn_like(mean)
        prev_obs, next_obs = agent.vae_states(transition["prev_obs"]), agent.vae_states(transition["next_obs"])
        actions = transition["actions"]
        error = agent.reward_decoder.reconstruction_loss(
            agent.reward_decoder(latent, prev_obs, actions, next_obs), transition["rewards"])
        if agent.state_decoder is not None:
            error = error + agent.state_decoder.reconstruction_loss(agent.state_decoder(latent, prev_obs, actions),
                                                                    next_obs)
        return error

    @torch.no_grad()
    def __call__(self, frames: int, next_obs: torch.Tensor, condition: torch.Tensor, belief_mean: torch.Tensor,
                 belief_logvar: torch.Tensor, transitions: dict[str, torch.Tensor],
                 bamdp_over: Sequence[bool]) -> torch.Tensor:
        """The bonus rewards [T, N] of one rollout, for arriving at ``next_obs`` [T, N, ...] with the
        belief after each transition (``condition``: the policy's input); ``bamdp_over[t]``: the
        BAMDPs ended at step t. Computed once the rollout is over (neither network changes during
        one), so the networks see all T x N hyper-states in one batch.
        """
        weights, bonus = self.weights(frames), torch.zeros(next_obs.shape[:2])
        raw = {}
        if self.rnd is not None:
            x = self.hyperstate(next_obs, condition)
            self._new_hyperstates.append(x.reshape(-1, x.shape[-1]))
            raw["hyperstate"] = self.rnd(x)
        if self.config.vae_error_weight:
            raw["vae_error"] = self.vae_error(belief_mean, belief_logvar, transitions)
        for name, value in raw.items():
            self._raw[name].append(float(value.mean()))
            if self.config.normalise:  # step by step: a step's bonus is scaled by the return std so far
                scaler = self.scalers[name]
                value = torch.stack([scaler(v, over) for v, over in zip(value, bamdp_over)])
            bonus += weights[name] * value
        return bonus

    def update(self, frames: int, generator: torch.Generator | None = None) -> dict[str, float]:
        """Train the predictor on batches from the buffer: ``rnd_steps_per_update`` gradient steps
        every ``rnd_update_frequency`` iterations (the thesis's algorithm 8.1: one)."""
        weights = self.weights(frames)
        stats = {f"bonus/{k}": sum(v) / len(v) for k, v in self._raw.items() if v}
        stats.update({f"bonus/{k}_weight": w for k, w in weights.items()})
        self._raw = {k: [] for k in self._raw}
        if self.rnd is None or not self._new_hyperstates:
            return stats
        new = torch.cat(self._new_hyperstates)
        self._new_hyperstates = []
        self.buffer.add(new)
        self._updates += 1
        if self._updates % self.config.rnd_update_frequency:
            return stats
        c = self.config
        for _ in range(c.rnd_steps_per_update):
            loss = self.rnd(self.buffer.sample(c.rnd_batch_size, generator)).mean()
            self.optimiser.zero_grad()
            loss.backward()
            self.optimiser.step()
        stats["bonus/rnd_loss"] = loss.item()
        return stats

    def state(self) -> dict:
        state = {"scalers": {k: s.state() for k, s in self.scalers.items()}, "updates": self._updates}
        if self.rnd is not None:
            state.update(rnd=self.rnd.state_dict(), optimiser=self.optimiser.state_dict(), buffer=self.buffer.state())
        return state

    def load_state(self, state: dict) -> None:
        for name, scaler in self.scalers.items():
            scaler.load_state(state["scalers"][name])
        self._updates = state["updates"]
        if self.rnd is not None:
            self.rnd.load_state_dict(state["rnd"])
            load_optimiser_state(self.optimiser, state["optimiser"])
            self.buffer.load_state(state["buffer"])
