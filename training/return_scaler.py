"""Reward normalisation for PPO: divide by a running std of the discounted return."""
from __future__ import annotations

import math

import torch


class ReturnScaler:
    """Scales each step's rewards by the std of all discounted returns seen so far.

    The statistics are of one number (parallel-moments update, as in PPO codebases), kept as
    Python floats: this runs at every step of every rollout, up to three times, so it avoids the
    per-operation cost of tiny tensors. ``state`` has RunningNormaliser's layout.
    """

    def __init__(self, num_envs: int, gamma: float, clip: float = 10.0, epsilon: float = 1e-8):
        self.gamma, self.clip, self.epsilon = gamma, clip, epsilon
        self.returns = torch.zeros(num_envs, dtype=torch.float64)
        self.mean, self.var, self.count = 0.0, 1.0, epsilon

    def __call__(self, rewards: torch.Tensor, episode_over: bool, stepped: torch.Tensor | None = None) -> torch.Tensor:
        """``stepped`` [N], where given: the envs that took this step; the others' returns and the
        statistics pass it by (an env waiting out an episode that ended early)."""
        returns = self.returns * self.gamma + rewards.to(torch.float64)
        if stepped is None:
            self.returns = counted = returns
        else:
            self.returns = torch.where(stepped, returns, self.returns)
            counted = self.returns[stepped]
        n = len(counted)
        if n:
            batch_mean, batch_var = float(counted.mean()), float(counted.var(unbiased=False))
            delta, total = batch_mean - self.mean, self.count + n
            self.mean += delta * n / total
            self.var = (self.var * self.count + batch_var * n + delta**2 * self.count * n / total) / total
            self.count = total
        if episode_over:
            self.returns = torch.zeros_like(self.returns)
        return torch.clamp(rewards / math.sqrt(self.var + self.epsilon), -self.clip, self.clip)

    def state(self) -> dict:
        stats = {"mean": torch.tensor([self.mean], dtype=torch.float64),
                 "var": torch.tensor([self.var], dtype=torch.float64),
                 "count": torch.tensor(self.count, dtype=torch.float64)}
        return {"returns": self.returns, "stats": stats}

    def load_state(self, state: dict) -> None:
        self.returns = state["returns"].clone()
        stats = state["stats"]
        self.mean, self.var, self.count = (float(stats[k].reshape(())) for k in ("mean", "var", "count"))
