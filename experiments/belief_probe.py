"""How much a checkpoint's belief knows about the task, step by step through a held-out episode.

    python -m experiments.belief_probe CHECKPOINT [--tasks 50] [--steps 0,1,10,50,100,499]

For each probed step t of episode 1, on held-out tasks (deterministic actions):
- decoder RMSE, own belief: the reward decoder's prediction of *every* reward of the episode
  from the belief mean at t (what the VAE is trained to do), against the rewards received;
- decoder RMSE, other task's belief: the same from another task's belief at t. Equal to the
  own-belief figure where the decoder ignores the latent; the gap is what the belief adds;
- task R²: how well a (ridge) linear map of the belief mean at t predicts each varying element
  of the true task, fitted on all tasks but one and scored on that one, for each in turn. A belief
  can know the task and still score low here where it encodes it nonlinearly; the decoder
  figures do not depend on that.

For a Bernoulli decoder the prediction is the probability of the goal reward, compared with
whether the reward was the goal's. Needs an agent with a reward decoder (variBAD, HyperX).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fastadapt_ros.agent import Agent  # noqa: E402
from fastadapt_ros.checkpoint import load_checkpoint  # noqa: E402
from sim_bridge.registry import make_env  # noqa: E402
from training.evaluate import TestRollout, test_rollout  # noqa: E402


def rollout_transitions(agent: Agent, rollout: TestRollout, episodes: int) -> dict[str, torch.Tensor]:
    """The rollout's transitions as the trainer stores them for the VAE, [episodes x horizon, N, ...]:
    prev_obs, actions (as the encoder takes them), rewards, next_obs (raw); episode starts are not
    transitions."""
    per_episode = len(rollout.obs) // episodes  # the start message, then one per step
    prev = np.concatenate([np.arange(k * per_episode, (k + 1) * per_episode - 1) for k in range(episodes)])
    following = prev + 1
    as_tensor = lambda x: torch.as_tensor(x, dtype=torch.float32)  # noqa: E731
    actions = agent.encoder_action(torch.as_tensor(rollout.actions[following]).flatten(0, 1)).reshape(
        len(following), rollout.actions.shape[1], -1)
    return {"prev_obs": as_tensor(rollout.obs[prev]), "actions": actions,
            "rewards": as_tensor(rollout.rewards[following]), "next_obs": as_tensor(rollout.obs[following])}


@torch.no_grad()
def decoder_rmse(agent: Agent, rollout: TestRollout, means: np.ndarray) -> float:
    """RMSE of a one-episode rollout's rewards decoded from one belief mean per task, ``means`` [N, L]."""
    decoder = agent.reward_decoder
    batch = rollout_transitions(agent, rollout, 1)
    prev_obs, next_obs = agent.vae_states(batch["prev_obs"]), agent.vae_states(batch["next_obs"])
    actions, rewards = batch["actions"], batch["rewards"]
    latent = torch.as_tensor(means, dtype=torch.float32).expand(len(rewards), -1, -1)
    predicted = decoder.expected_reward_signal(decoder(latent, prev_obs, actions, next_obs))
    target = (rewards > 0).to(torch.float32) if decoder.arch.likelihood == "bernoulli" else rewards
    return float(((predicted - target) ** 2).mean().sqrt())


def held_out_r2(features: np.ndarray, targets: np.ndarray, ridge: float = 0.1) -> np.ndarray:
    """Leave-one-task-out R² of a ridge-regularised linear map features [N, L] -> targets [N, K].

    Features are standardised on the fitting tasks; the ridge (``ridge`` x their number) keeps
    a fit on few tasks from chasing the belief's small within-cluster differences.
    """
    predicted = np.empty_like(targets)
    for left_out in range(len(features)):
        fit = np.arange(len(features)) != left_out
        mean, std = features[fit].mean(0), features[fit].std(0) + 1e-8
        x, y = (features[fit] - mean) / std, targets[fit] - targets[fit].mean(0)
        weights = np.linalg.solve(x.T @ x + ridge * fit.sum() * np.eye(x.shape[1]), x.T @ y)
        predicted[left_out] = (features[left_out] - mean) / std @ weights + targets[fit].mean(0)
    return 1.0 - ((targets - predicted) ** 2).sum(0) / ((targets - targets.mean(0)) ** 2).sum(0)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--tasks", type=int, default=50)
    parser.add_argument("--steps", default="0,1,10,50,100,200,499", help="steps of episode 1 to probe")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    agent, info = load_checkpoint(args.checkpoint)
    if agent.reward_decoder is None:
        parser.error(f"{args.checkpoint} has no reward decoder ({info.algorithm}); nothing to probe")
    rollout = test_rollout(agent, info.env_id, args.tasks, 1, args.seed, deterministic=True)
    task_names = make_env(info.env_id).task_names
    varying = np.flatnonzero(rollout.tasks.std(0) > 1e-6)
    steps = [t for t in map(int, args.steps.split(",")) if t < len(rollout.means)]
    rewards = rollout.rewards[1:]
    print(f"{info.env_id}, {info.algorithm}, {info.frames} frames; {args.tasks} held-out tasks, episode 1, "
          f"rewards: std within episodes {rewards.std(0).mean():.3f}, overall {rewards.std():.3f}")
    print(f"{'step':>5}  {'decoder RMSE own belief':>23}  {'other task':>10}  "
          + "  ".join(f"R² {task_names[i]:>8}" for i in varying))
    other = np.roll(np.arange(args.tasks), 1)
    for t in steps:
        means = rollout.means[t]
        r2 = held_out_r2(means, rollout.tasks[:, varying])
        own, others = decoder_rmse(agent, rollout, means), decoder_rmse(agent, rollout, means[other])
        print(f"{t:5d}  {own:23.3f}  {others:10.3f}  " + "  ".join(f"{v:11.2f}" for v in r2))


if __name__ == "__main__":
    main()
