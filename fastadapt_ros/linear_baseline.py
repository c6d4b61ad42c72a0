"""The linear value baseline of Finn et al.'s policy-gradient inner loop (Duan et al., 2016).

Per task, a ridge regression of the discounted return on features of the state and the time step
(s, s², t, t², t³, 1, with t the step over 100), fitted to that task's own episodes and used
as the GAE critic of those same episodes. It has no learned state that outlives the fit, so a
deployed agent fits it on the robot exactly as training fitted it.
"""
from __future__ import annotations

import torch

RIDGE = 1e-5


def features(obs: torch.Tensor) -> torch.Tensor:
    """[..., T, D] states of episodes -> [..., T, 2D + 4] regression features."""
    steps = obs.shape[-2]
    t = (torch.arange(steps, dtype=obs.dtype) / 100.0).expand(*obs.shape[:-1])[..., None]
    clipped = obs.clamp(-10.0, 10.0)
    return torch.cat((clipped, clipped ** 2, t, t ** 2, t ** 3, torch.ones_like(t)), dim=-1)


def discounted_returns(rewards: torch.Tensor, gamma: float) -> torch.Tensor:
    """[..., T] rewards -> the return from each step to the episode's end."""
    returns = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[..., 0])
    for t in reversed(range(rewards.shape[-1])):
        running = rewards[..., t] + gamma * running
        returns[..., t] = running
    return returns


def fitted_values(obs: torch.Tensor, rewards: torch.Tensor, gamma: float,
                  fit_to: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """Each task's baseline, fitted to its episodes and evaluated on them.

    obs [B, R, T, D] and rewards [B, R, T] for B tasks of R episodes; returns values [B, R, T].
    With ``fit_to`` (obs, rewards) the baseline is fitted to those episodes of each task instead.
    The ridge grows tenfold until the normal equations solve to finite numbers (at most four times).
    """
    fit_obs, fit_rewards = fit_to if fit_to is not None else (obs, rewards)
    phi = features(fit_obs).flatten(1, 2)  # [B, R*T, F]
    targets = discounted_returns(fit_rewards, gamma).flatten(1, 2)[..., None]
    gram = phi.transpose(1, 2) @ phi
    moment = phi.transpose(1, 2) @ targets
    eye = torch.eye(gram.shape[-1], dtype=gram.dtype)
    ridge = RIDGE
    for _ in range(5):
        try:
            coefficients = torch.linalg.solve(gram + ridge * eye, moment)
        except torch.linalg.LinAlgError:  # singular: a wider ridge
            coefficients = torch.full_like(moment, float("nan"))
        if bool(torch.isfinite(coefficients).all()):
            break
        ridge *= 10
    return (features(obs).flatten(1, 2) @ coefficients).reshape(rewards.shape)


def gae(rewards: torch.Tensor, values: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    """Generalised advantage estimates of [..., T] episodes that end at T (value 0 after)."""
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[..., 0])
    next_value = torch.zeros_like(rewards[..., 0])
    for t in reversed(range(rewards.shape[-1])):
        delta = rewards[..., t] + gamma * next_value - values[..., t]
        running = delta + gamma * lam * running
        advantages[..., t] = running
        next_value = values[..., t]
    return advantages


def normalised_advantages(obs: torch.Tensor, rewards: torch.Tensor, gamma: float, lam: float,
                          fit_to: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """Each task's GAE over its fitted baseline (see ``fitted_values``), normalised over the task: [B, R * T]."""
    advantages = gae(rewards, fitted_values(obs, rewards, gamma, fit_to), gamma, lam).flatten(1)
    return (advantages - advantages.mean(1, keepdim=True)) / (advantages.std(1, keepdim=True) + 1e-8)
