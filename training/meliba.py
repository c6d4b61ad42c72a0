"""MeLIBA's VAE objective (thesis section 7.2.2): predict the other agent's future moves.

For a trajectory of T steps the encoder gives beliefs q_0 (the prior), ..., q_T over the other
agent's character and mental state (m, m_t). ELBO_t decodes the other agent's moves at the steps
still to come, u_t, ..., u_{T-1}, from one sample of q_t and the states s_t, ..., s_{T-1} they are
made in, and regularises q_t towards q_{t-1}. Unlike variBAD's, only the future is decoded: the
past has been seen (the thesis's choice, section 7.5). The loss is the sum over t = 0..T-1 of
-ELBO_t (optionally on subsampled t), averaged over trajectories. The RL loss stays out of it.
Of ``VAEConfig``, ``subsample_decodes`` and the reward and state loss weights are variBAD's and
go unused: every future move of a sampled t is decoded, with weight 1.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from fastadapt_ros.agent import Agent
from training.config import VAEConfig
from training.vae import filtering_kl, posteriors, subsample

#: What ``other_action_elbo_loss`` reports, in this order.
STATS = ("vae/action_reconstruction", "vae/kl", "vae/loss")
#: Starts decoded per call of the decoder: each call's rows reach from its earliest start to the
#: end, so decoding all T starts at once would spend half the decoder's work on padding.
STARTS_PER_DECODE = 10


def other_action_elbo_loss(agent: Agent, config: VAEConfig, batch: dict[str, torch.Tensor],
                           generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """The negative ELBO of the other agent's moves, for [T, B] trajectories in ``batch``.

    ``batch`` holds what ``training.vae.elbo_loss`` takes and ``other_actions`` [T, B], the other
    agent's move at each step (made from state prev_obs[t]).
    """
    steps, trajectories = batch["rewards"].shape
    means, logvars = posteriors(agent, batch)
    starts = subsample(steps, config.subsample_elbos, generator)  # the beliefs q_t that decode
    std = torch.exp(0.5 * logvars[starts])
    latent = means[starts] + std * torch.randn(std.shape, generator=generator)  # [E, B, L]

    rec = torch.cat([_future_nll(agent, batch, starts[chunk], latent[chunk], config.avg_reconstruction_terms)
                     for chunk in torch.arange(len(starts)).split(STARTS_PER_DECODE)])  # [E, B]

    kl = filtering_kl(agent, means, logvars)[starts]  # [E, B]
    reduce = (lambda x: x.mean(0)) if config.avg_elbo_terms else (lambda x: x.sum(0))  # noqa: E731
    rec_loss, kl_loss = reduce(rec).mean(), reduce(kl).mean()
    loss = rec_loss + config.kl_weight * kl_loss
    return loss, dict(zip(STATS, (rec_loss.item(), kl_loss.item(), loss.item())))


def _future_nll(agent: Agent, batch: dict[str, torch.Tensor], starts: torch.Tensor, latent: torch.Tensor,
                average: bool) -> torch.Tensor:
    """Each trajectory's negative log-likelihood [E, B] of the other agent's moves after each of
    ``starts`` (ascending), from ``latent`` [E, B, L] sampled from those beliefs; ``average``: the
    mean over the moves instead of their sum."""
    steps, trajectories = batch["rewards"].shape
    # Row (e, j) of the future of start t_e is step t_e + j, where that is before T: K = T - t_0
    # rows, the earliest start's future. The padding after the last step comes after every real
    # one, so the decoder's GRU never reads it first.
    horizon = steps - int(starts[0])
    future = starts[:, None] + torch.arange(horizon)[None]  # [E, K]
    valid = (future < steps).to(torch.float32)
    future = future.clamp(max=steps - 1)
    states = agent.vae_states(batch["prev_obs"])[future]  # [E, K, B, D]
    ends = len(starts) * trajectories
    logits = agent.action_decoder(latent.reshape(ends, -1),
                                  states.permute(1, 0, 2, 3).reshape(horizon, ends, -1))  # [K, E*B, A]
    targets = batch["other_actions"][future].permute(1, 0, 2).reshape(horizon, ends)
    nll = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), targets.reshape(-1), reduction="none")
    nll = nll.reshape(horizon, len(starts), trajectories).permute(1, 0, 2) * valid[..., None]  # [E, K, B]
    return nll.sum(1) / valid.sum(1, keepdim=True) if average else nll.sum(1)
