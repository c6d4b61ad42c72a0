"""variBAD's VAE objective: decode the whole trajectory from the belief at every timestep.

For a trajectory of T transitions the encoder gives posteriors q_0 (the prior), q_1,
..., q_T. ELBO_t decodes the rewards (and next states, with a state decoder) of *all* T
transitions, past and future, from a sample of q_t, and regularises q_t towards the previous
posterior q_{t-1} (a filtering KL, gradients through both sides). The loss is the sum over t of
-ELBO_t, optionally on subsampled t and decoded transitions for long horizons.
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


def elbo_loss(agent: Agent, config: VAEConfig, batch: dict[str, torch.Tensor],
              generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """The negative ELBO summed over timesteps, averaged over the trajectories of ``batch``.

    ``batch`` holds [T, B, ...] tensors: prev_obs, actions (as the encoder takes them),
    rewards [T, B], next_obs (raw; a state decoder predicts them as the encoder takes them).
    """
    decoder = agent.reward_decoder
    actions, rewards = batch["actions"], batch["rewards"]
    prev_obs, next_obs = agent.vae_states(batch["prev_obs"]), agent.vae_states(batch["next_obs"])
    steps = rewards.shape[0]
    means, logvars = posteriors(agent, batch)

    elbo_t = subsample(steps + 1, config.subsample_elbos, generator)
    decode_t = subsample(steps, config.subsample_decodes, generator)
    std = torch.exp(0.5 * logvars[elbo_t])
    latent = means[elbo_t] + std * torch.randn(std.shape, generator=generator)  # [E, B, L]
    prediction = decoder(latent[:, None], prev_obs[decode_t][None], actions[decode_t][None],
                         next_obs[decode_t][None])  # [E, D, B]
    rec = decoder.reconstruction_loss(prediction, rewards[decode_t][None])
    rec = rec.mean(1) if config.avg_reconstruction_terms else rec.sum(1)  # [E, B]
    state_rec = torch.zeros_like(rec)
    if agent.state_decoder is not None:
        predicted = agent.state_decoder(latent[:, None], prev_obs[decode_t][None], actions[decode_t][None])
        state_rec = agent.state_decoder.reconstruction_loss(predicted, next_obs[decode_t][None])
        state_rec = state_rec.mean(1) if config.avg_reconstruction_terms else state_rec.sum(1)

    kl = filtering_kl(agent, means, logvars)[elbo_t]
    reduce = (lambda x: x.mean(0)) if config.avg_elbo_terms else (lambda x: x.sum(0))  # noqa: E731
    rec_loss, state_loss, kl_loss = reduce(rec).mean(), reduce(state_rec).mean(), reduce(kl).mean()
    loss = config.rew_loss_coef * rec_loss + config.state_loss_coef * state_loss + config.kl_weight * kl_loss
    return loss, dict(zip(STATS, (rec_loss.item(), state_loss.item(), kl_loss.item(), loss.item())))


class TrajectoryBuffer:
    """The most recent complete BAMDP trajectories, for VAE training (a ring of ``capacity``);
    with ``other_actions``, also the other agent's move at every step (MeLIBA's targets)."""

    def __init__(self, capacity: int, steps: int, obs_size: int, action_size: int, other_actions: bool = False):
        self.capacity = capacity
        shape = (steps, capacity)
        self.data = {
            "prev_obs": torch.zeros(*shape, obs_size), "actions": torch.zeros(*shape, action_size),
            "rewards": torch.zeros(*shape), "next_obs": torch.zeros(*shape, obs_size),
        }
        if other_actions:
            self.data["other_actions"] = torch.zeros(*shape, dtype=torch.long)
        self.size = 0
        self._next = 0
        #: Frames of every trajectory added, the overwritten ones too (what precollect_len counts).
        self.frames_added = 0

    def add(self, trajectories: dict[str, torch.Tensor]) -> None:
        """Add [T, N, ...] trajectories, overwriting the oldest when full."""
        n = trajectories["rewards"].shape[1]
        index = (self._next + torch.arange(n)) % self.capacity
        for key, value in trajectories.items():
            self.data[key][:, index] = value
        self._next = int((self._next + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)
        self.frames_added += n * trajectories["rewards"].shape[0]

    def sample(self, n: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        index = torch.randint(self.size, (n,), generator=generator)
        return {key: value[:, index] for key, value in self.data.items()}

    def state(self) -> dict:
        return {"data": {k: v[:, : self.size] for k, v in self.data.items()}, "size": self.size, "next": self._next,
                "frames_added": self.frames_added}

    def load_state(self, state: dict) -> None:
        self.size, self._next = state["size"], state["next"]
        # A save from before the count: what it held.
        self.frames_added = state.get("frames_added", self.size * self.data["rewards"].shape[0])
        for key, value in state["data"].items():
            self.data[key][:, : self.size] = value
