"""variBAD's VAE objective: decode the whole trajectory from the belief at every timestep.

For a trajectory of T transitions the encoder gives posteriors q_0 (the prior), q_1,
..., q_T. ELBO_t decodes the rewards (and next states, with a state decoder) of *all* T
transitions, past and future, from a sample of q_t, and regularises q_t towards the previous
posterior q_{t-1} (a filtering KL, gradients through both sides). The loss is the sum over t of
-ELBO_t, optionally on subsampled t and decoded transitions for long horizons.

Where episodes end early (a walker that fell) the trajectories have ``lengths``: their
transitions come first (``valid_first``), and only ELBO terms and decodes within each
trajectory's own length count, each trajectory's sampled among its own.
"""
from __future__ import annotations

import torch

from fastadapt_ros.agent import Agent
from training.config import VAEConfig


#: What ``elbo_loss`` reports, in this order.
STATS = ("vae/reward_reconstruction", "vae/state_reconstruction", "vae/kl", "vae/loss")


def gaussian_kl(mean_q, logvar_q, mean_p, logvar_p) -> torch.Tensor:
    """KL(N(mean_q, exp(logvar_q)) || N(mean_p, exp(logvar_p))), summed over the last dim."""
    return 0.5 * torch.sum(
        logvar_p - logvar_q + (torch.exp(logvar_q) + (mean_q - mean_p) ** 2) / torch.exp(logvar_p) - 1.0, dim=-1
    )


def filtering_kl(agent: Agent, means: torch.Tensor, logvars: torch.Tensor) -> torch.Tensor:
    """[T+1, B]: KL(q_t || q_{t-1}) for t >= 1 of the posteriors [T+1, B, L] (the prior first);
    for t = 0 a learned prior's KL to N(0, I), else 0 (it is N(0, I))."""
    first = (gaussian_kl(means[:1], logvars[:1], torch.zeros_like(means[:1]), torch.zeros_like(logvars[:1]))
             if agent.encoder.arch.learned_prior else torch.zeros(1, means.shape[1]))
    return torch.cat([first, gaussian_kl(means[1:], logvars[1:], means[:-1], logvars[:-1])])


def posteriors(agent: Agent, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Means and log-variances [T+1, B, L] of the beliefs over [T, B] trajectories, the prior first."""
    prior = agent.prior(batch["rewards"].shape[1])
    beliefs = agent.encoder.sequence(prior, batch["actions"], batch["rewards"][..., None],
                                     agent.vae_states(batch["next_obs"]))
    return (torch.stack([prior.mean] + [b.mean for b in beliefs]),
            torch.stack([prior.logvar] + [b.logvar for b in beliefs]))


def subsample(n: int, k: int, generator: torch.Generator | None) -> torch.Tensor:
    if k <= 0 or k >= n:
        return torch.arange(n)
    return torch.randperm(n, generator=generator)[:k].sort().values


def subsample_each(n: int, lengths: torch.Tensor, k: int,
                   generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Per column b, k of its first ``lengths[b]`` positions of n (all where k <= 0 or there are
    fewer): indices [k or n, B], sorted, and whether each is one of them (the rest fill the rows)."""
    positions = torch.arange(n)[:, None]
    inside = positions < lengths[None]
    if 0 < k < n:
        scores = torch.where(inside, torch.rand(n, len(lengths), generator=generator), 2.0)
        index = scores.topk(k, dim=0, largest=False).indices.sort(dim=0).values
    else:
        index = positions.expand(n, len(lengths))
    return index, index < lengths[None]


def valid_first(valid: torch.Tensor) -> torch.Tensor:
    """[T, B] indices that put each column's valid steps first, in their order; identity where all are."""
    return torch.argsort((~valid).to(torch.int8), dim=0, stable=True)


def _reduce(x: torch.Tensor, dim: int, mask: torch.Tensor | None, average: bool) -> torch.Tensor:
    """Mean or sum over ``dim``, of the entries ``mask`` keeps where it is given."""
    if mask is None:
        return x.mean(dim) if average else x.sum(dim)
    total = (x * mask).sum(dim)
    return total / mask.sum(dim).clamp(min=1) if average else total


def elbo_loss(agent: Agent, config: VAEConfig, batch: dict[str, torch.Tensor],
              generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """The negative ELBO summed over timesteps, averaged over the trajectories of ``batch``.

    ``batch`` holds [T, B, ...] tensors: prev_obs, actions (as the encoder takes them),
    rewards [T, B], next_obs (raw; a state decoder predicts them as the encoder takes them);
    and ``lengths`` [B] where the trajectories are shorter than T.
    """
    decoder = agent.reward_decoder
    actions, rewards = batch["actions"], batch["rewards"]
    prev_obs, next_obs = agent.vae_states(batch["prev_obs"]), agent.vae_states(batch["next_obs"])
    steps = rewards.shape[0]
    means, logvars = posteriors(agent, batch)

    lengths = batch.get("lengths")
    if lengths is None:
        elbo_t = subsample(steps + 1, config.subsample_elbos, generator)
        decode_t = subsample(steps, config.subsample_decodes, generator)
        elbo_mask = decode_mask = None
        at_elbos, at_decodes = (lambda x: x[elbo_t]), (lambda x: x[decode_t])  # noqa: E731
    else:
        columns = torch.arange(len(lengths))
        elbo_t, elbo_mask = subsample_each(steps + 1, lengths + 1, config.subsample_elbos, generator)
        decode_t, decode_mask = subsample_each(steps, lengths, config.subsample_decodes, generator)
        at_elbos, at_decodes = (lambda x: x[elbo_t, columns]), (lambda x: x[decode_t, columns])  # noqa: E731
        decode_mask = decode_mask[None]
    std = torch.exp(0.5 * at_elbos(logvars))
    latent = at_elbos(means) + std * torch.randn(std.shape, generator=generator)  # [E, B, L]
    prev_d, actions_d, next_d = at_decodes(prev_obs)[None], at_decodes(actions)[None], at_decodes(next_obs)[None]
    prediction = decoder(latent[:, None], prev_d, actions_d, next_d)  # [E, D, B]
    rec = decoder.reconstruction_loss(prediction, at_decodes(rewards)[None])
    rec = _reduce(rec, 1, decode_mask, config.avg_reconstruction_terms)  # [E, B]
    state_rec = torch.zeros_like(rec)
    if agent.state_decoder is not None:
        predicted = agent.state_decoder(latent[:, None], prev_d, actions_d)
        state_rec = agent.state_decoder.reconstruction_loss(predicted, next_d)
        state_rec = _reduce(state_rec, 1, decode_mask, config.avg_reconstruction_terms)

    kl = at_elbos(filtering_kl(agent, means, logvars))
    reduce = lambda x: _reduce(x, 0, elbo_mask, config.avg_elbo_terms)  # noqa: E731
    rec_loss, state_loss, kl_loss = reduce(rec).mean(), reduce(state_rec).mean(), reduce(kl).mean()
    loss = config.rew_loss_coef * rec_loss + config.state_loss_coef * state_loss + config.kl_weight * kl_loss
    return loss, dict(zip(STATS, (rec_loss.item(), state_loss.item(), kl_loss.item(), loss.item())))


class TrajectoryBuffer:
    """The most recent complete BAMDP trajectories, for VAE training (a ring of ``capacity``);
    with ``other_actions``, also the other agent's move at every step (MeLIBA's targets); with
    ``variable_lengths``, trajectories of up to ``steps`` transitions and their ``lengths``."""

    def __init__(self, capacity: int, steps: int, obs_size: int, action_size: int, other_actions: bool = False,
                 variable_lengths: bool = False):
        self.capacity = capacity
        shape = (steps, capacity)
        self.data = {
            "prev_obs": torch.zeros(*shape, obs_size), "actions": torch.zeros(*shape, action_size),
            "rewards": torch.zeros(*shape), "next_obs": torch.zeros(*shape, obs_size),
        }
        if other_actions:
            self.data["other_actions"] = torch.zeros(*shape, dtype=torch.long)
        self.lengths = torch.zeros(capacity, dtype=torch.long) if variable_lengths else None
        self.size = 0
        self._next = 0
        #: Frames of every trajectory added, the overwritten ones too (what precollect_len counts).
        self.frames_added = 0

    def add(self, trajectories: dict[str, torch.Tensor], valid: torch.Tensor | None = None) -> None:
        """Add [T, N, ...] trajectories, overwriting the oldest when full; ``valid`` [T, N]: their
        steps that were transitions (a variable-length buffer's), the others dropped."""
        n = trajectories["rewards"].shape[1]
        if (valid is None) != (self.lengths is None):
            raise ValueError("a variable-length buffer takes trajectories with their valid steps, and only it")
        index = (self._next + torch.arange(n)) % self.capacity
        if valid is not None:
            order = valid_first(valid)
            trajectories = {key: value.gather(0, order.reshape(*order.shape, *[1] * (value.dim() - 2))
                                              .expand_as(value)) for key, value in trajectories.items()}
            self.lengths[index] = valid.sum(0)
        for key, value in trajectories.items():
            self.data[key][:, index] = value
        self._next = int((self._next + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)
        self.frames_added += n * trajectories["rewards"].shape[0] if valid is None else int(valid.sum())

    def sample(self, n: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        index = torch.randint(self.size, (n,), generator=generator)
        batch = {key: value[:, index] for key, value in self.data.items()}
        if self.lengths is not None:
            batch["lengths"] = self.lengths[index]
        return batch

    def state(self) -> dict:
        state = {"data": {k: v[:, : self.size] for k, v in self.data.items()}, "size": self.size, "next": self._next,
                 "frames_added": self.frames_added}
        if self.lengths is not None:
            state["lengths"] = self.lengths[: self.size]
        return state

    def load_state(self, state: dict) -> None:
        self.size, self._next = state["size"], state["next"]
        # A save from before the count: what it held.
        self.frames_added = state.get("frames_added", self.size * self.data["rewards"].shape[0])
        for key, value in state["data"].items():
            self.data[key][:, : self.size] = value
        if self.lengths is not None:
            self.lengths[: self.size] = state["lengths"]
