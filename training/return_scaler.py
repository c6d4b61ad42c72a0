"""Reward normalisation for PPO: divide by a running std of the discounted return."""
from __future__ import annotations

import torch

from fastadapt_ros.running_normaliser import RunningNormaliser


class ReturnScaler:
    def __init__(self, num_envs: int, gamma: float, clip: float = 10.0):
        self.gamma = gamma
        self.clip = clip
        self.returns = torch.zeros(num_envs, dtype=torch.float64)
        self.stats = RunningNormaliser(1)

    def __call__(self, rewards: torch.Tensor, episode_over: bool) -> torch.Tensor:
        self.returns = self.returns * self.gamma + rewards.to(torch.float64)
        self.stats.update(self.returns[:, None])
        scaled = rewards / torch.sqrt(self.stats.var + self.stats.epsilon).to(rewards.dtype)
        if episode_over:
            self.returns.zero_()
        return torch.clamp(scaled, -self.clip, self.clip)

    def state(self) -> dict:
        return {"returns": self.returns, "stats": self.stats.state_dict()}

    def load_state(self, state: dict) -> None:
        self.returns = state["returns"].clone()
        self.stats.load_state_dict(state["stats"])
