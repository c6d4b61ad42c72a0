"""PPO's reward scaling: each reward over the std of every discounted return seen so far."""
from __future__ import annotations

import numpy as np
import torch

from fastadapt_ros.running_normaliser import RunningNormaliser
from training.return_scaler import ReturnScaler


def rewards_and_ends(steps=40, envs=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(steps, envs, generator=g) * 5.0, [t % 10 == 9 for t in range(steps)]


def test_rewards_are_divided_by_the_std_of_all_returns_so_far_and_returns_restart_at_ends():
    rewards, ends = rewards_and_ends()
    scaler, gamma = ReturnScaler(3, 0.9, clip=np.inf), 0.9
    running, seen = np.zeros(3), []
    for reward, end in zip(rewards, ends):
        running = running * gamma + reward.double().numpy()
        seen.extend(running)
        expected = reward.double().numpy() / np.sqrt(np.var(seen) + 1e-8)
        np.testing.assert_allclose(scaler(reward, end).numpy(), expected, rtol=1e-5)
        if end:
            running = np.zeros(3)


def test_scaled_rewards_are_clipped():
    scaler = ReturnScaler(2, 0.9, clip=0.5)
    scaler(torch.tensor([0.1, -0.1]), False)
    assert scaler(torch.tensor([100.0, -100.0]), False).tolist() == [0.5, -0.5]


def test_a_resumed_scaler_continues_exactly_and_reads_the_normalisers_layout():
    rewards, ends = rewards_and_ends(seed=1)
    straight, first = ReturnScaler(3, 0.97), ReturnScaler(3, 0.97)
    for reward, end in zip(rewards[:25], ends[:25]):
        straight(reward, end), first(reward, end)
    state = first.state()
    assert set(state["stats"]) == set(RunningNormaliser(1).state_dict())  # what older runs saved
    resumed = ReturnScaler(3, 0.97)
    resumed.load_state(state)
    for reward, end in zip(rewards[25:], ends[25:]):
        torch.testing.assert_close(resumed(reward, end), straight(reward, end))
