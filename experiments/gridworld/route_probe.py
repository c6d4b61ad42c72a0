"""Where a Gridworld agent loses return against the Bayes-optimal plan, and whether its route is
the best it could follow on from its own first episode.

    python -m experiments.gridworld.route_probe CHECKPOINT [CHECKPOINT ...]

For each agent (mean actions, each of the 21 goals once): its exact return per episode, the goals
its first episode leaves unsearched, the best return any second-episode search of those cells
could earn (every order tried) against its own, and its discounted 60-step return under the
thesis's γ = 0.95 against the Bayes-optimal plan's. The plan comes from
``training.gridworld_bayes_optimal`` (minutes). A figure-printing script, not a test.
"""
from __future__ import annotations

import argparse
import itertools
import sys

import numpy as np
import torch

from fastadapt_ros.checkpoint import load_checkpoint
from sim_bridge.gridworld import GOAL_CELLS, GOAL_REWARD, START, STEP_REWARD, Gridworld
from training.evaluate import test_rollout
from training.gridworld_bayes_optimal import BayesOptimalPlanner, episode_returns_of_plan, return_once_found

H, EPISODES, GAMMA = Gridworld.horizon, 4, 0.95


def best_search_return(cells) -> tuple[float, tuple]:
    """The highest summed episode return over ``cells`` (each the goal once) of any order of searching them."""
    best = (-np.inf, ())
    for order in itertools.permutations(cells):
        position, t, total = START, 0, 0.0
        for cell in order:
            t += abs(cell[0] - position[0]) + abs(cell[1] - position[1])
            position = cell
            total += STEP_REWARD * (t - 1) + return_once_found(cell, t) if t <= H else STEP_REWARD * H
        best = max(best, (total, order))
    return best


def plan_rewards(plan) -> np.ndarray:
    """[goals, H * EPISODES] rewards of following the plan (staying on the goal once found, then walking to it)."""
    searched_at = {cell: (episode, step) for episode, cells in enumerate(plan) for cell, step in cells}
    rewards = np.full((len(GOAL_CELLS), H * EPISODES), STEP_REWARD)
    for g, goal in enumerate(GOAL_CELLS):
        found, step = searched_at.get(goal, (EPISODES, 0))
        for episode in range(found, EPISODES):
            first = step if episode == found else sum(goal) - sum(START)
            rewards[g, episode * H + first - 1:(episode + 1) * H] = GOAL_REWARD
    return rewards


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.gridworld.route_probe",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    sys.setrecursionlimit(10 * H * EPISODES)
    planner = BayesOptimalPlanner(EPISODES, search_episodes=2)
    planner.value(0, 0, START, (1 << len(GOAL_CELLS)) - 1)
    plan = planner.plan()
    optimal = plan_rewards(plan)
    assert np.allclose(optimal.reshape(len(GOAL_CELLS), EPISODES, H).sum(2), episode_returns_of_plan(plan, EPISODES))
    discount = GAMMA ** np.arange(H * EPISODES)
    print(f"Bayes-optimal plan: return {optimal.sum(1).mean():.3f}, "
          f"discounted (γ {GAMMA}) {(optimal @ discount).mean():.3f}")
    for e, cells in enumerate(plan):
        print(f"  episode {e + 1} searches " + " ".join(f"{cell}@{step}" for cell, step in cells))
    for path in args.checkpoints:
        agent, info = load_checkpoint(path)
        rollout = test_rollout(agent, "Gridworld", None, EPISODES, seed=0, deterministic=True)
        starts = [e * (H + 1) for e in range(EPISODES)]  # the episode-start messages carry no reward
        rewards = np.delete(rollout.rewards, starts, axis=0).T
        per_episode = rollout.returns.mean(0)
        print(f"{path} ({info.frames:,} frames): return {rollout.returns.sum(1).mean():.3f} "
              f"(episodes {', '.join(f'{v:.3f}' for v in per_episode)}), discounted {(rewards @ discount).mean():.3f}")
        missed = [tuple(goal) for goal, ret in zip(GOAL_CELLS, rollout.returns[:, 0]) if ret <= STEP_REWARD * H + 1e-9]
        best, order = best_search_return(missed)
        own = sum(rollout.returns[GOAL_CELLS.index(cell), 1] for cell in missed)
        print(f"  unsearched in episode 1: {' '.join(map(str, missed))}")
        print(f"  their episode-2 return: {own:.2f}; the best search of them: {best:.2f} ({' '.join(map(str, order))})")


if __name__ == "__main__":
    main()
