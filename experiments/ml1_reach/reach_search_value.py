"""What finding the goal's x is worth in ML1 reach's own reward, by scripted hands.

    python -m experiments.ml1_reach.reach_search_value [--env ML1ReachFreshGoals] [--sweep-cm 5 10]

On each of the benchmark's 50 test goals a proportional controller drives the hand (full speed,
1 cm a step, until near its target) through two episodes, the BAMDP of training, as three
agents would that know the goal's y and z from their rewards:

- **x unknown**: to the goal's y and z at the goal region's centre in x, in both episodes (what
  the trained agents do);
- **search**: the same until it arrives, then a sweep in x to the centre + W and to the
  centre - W, then straight to the goal, and in episode 2 straight to the goal (a search that
  reads x perfectly off the sweep);
- **goal known**: straight to the goal in both episodes (the multi-task oracle's bound).

It prints each one's return and success rate per episode, and, from the step the search would
start (where the three part ways), the discounted return over the rest of the BAMDP for the
discount factors of the runs: under a γ where "search" does not beat "x unknown", PPO's
objective does not pay for learning the search. A figure-printing script, not a test.
"""
from __future__ import annotations

import argparse

import numpy as np

from experiments.ml1_reach.reach_miss_report import FINGERTIP_BELOW_HAND
from sim_bridge.meta_world import benchmark_goals
from sim_bridge.registry import make_env

#: Within this distance of a waypoint the hand takes the next one.
ARRIVED = 0.01
GAMMAS = (0.97, 0.99, 0.995)


def waypoints(plan: str, goal: np.ndarray, centre_x: float, sweep: float, episode: int) -> list[np.ndarray]:
    """Hand targets, in order, for one episode of ``plan``; the last one is held."""
    hand_goal = goal + FINGERTIP_BELOW_HAND
    blind = hand_goal.copy()
    blind[0] = centre_x
    if plan == "goal known" or (plan == "search" and episode == 1):
        return [hand_goal]
    if plan == "x unknown":
        return [blind]
    return [blind, blind + [sweep, 0, 0], blind - [sweep, 0, 0], hand_goal]


def run_episode(env, targets: list[np.ndarray]) -> tuple[np.ndarray, bool, int | None]:
    """Rewards, success and the step the hand first reached its first target."""
    obs = env.reset()[0]
    rewards, success, arrived, current = [], False, None, 0
    for step in range(env.horizon):
        hand = obs[0:3]
        if np.linalg.norm(targets[current] - hand) < ARRIVED:
            arrived = step if arrived is None else arrived
            current = min(current + 1, len(targets) - 1)
        action = np.zeros(env.action_spec.size)
        action[:3] = np.clip((targets[current] - hand) * 100.0, -1.0, 1.0)  # 1 cm per unit
        obs, reward, _, _, info = env.step(action)
        rewards.append(reward)
        success |= info["success"]
    return np.asarray(rewards), success, arrived


def discounted(rewards: np.ndarray, gamma: float) -> float:
    return float(np.sum(rewards * gamma ** np.arange(len(rewards))))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="ML1ReachFreshGoals")
    parser.add_argument("--sweep-cm", type=float, nargs="+", default=[5.0, 10.0],
                        help="how far the search sweeps to each side of the centre")
    args = parser.parse_args(argv)
    env = make_env(args.env)
    train_goals, goals = benchmark_goals(env.benchmark_name)
    centre_x = float(train_goals[:, 3].mean())  # where an agent that has not found x heads
    plans = [("x unknown", 0.0), *[("search", w / 100) for w in args.sweep_cm], ("goal known", 0.0)]
    returns, successes, values = (np.zeros((len(plans), len(goals), n)) for n in (2, 2, len(GAMMAS)))
    starts = np.zeros(len(goals), dtype=int)
    for i, task in enumerate(goals):
        env.set_task(task)
        goal = task[3:6]
        runs = [[run_episode(env, waypoints(plan, goal, centre_x, sweep, k)) for k in range(2)]
                for plan, sweep in plans]
        # Where the approach without x (plans[0]) arrives, the plans part ways: the rest of the BAMDP
        # is valued from there.
        start = starts[i] = runs[0][0][2] or 0
        for p, episodes in enumerate(runs):
            rest = np.concatenate([episodes[0][0][start:], episodes[1][0]])
            returns[p, i] = [rewards.sum() for rewards, _, _ in episodes]
            successes[p, i] = [success for _, success, _ in episodes]
            values[p, i] = [discounted(rest, g) for g in GAMMAS]
    print(f"{args.env}: {len(goals)} test goals, 2 episodes of {env.horizon} steps, scripted hands; "
          f"the search starts at step {int(np.median(starts))} (median), from x = {centre_x * 100:.1f} cm")
    print(f"  {'plan':<16} {'return ep1':>10} {'ep2':>7} {'success ep1':>11} {'ep2':>4}  "
          + "  ".join(f"{'value from there, γ ' + str(g):>25}" for g in GAMMAS))
    for p, (plan, sweep) in enumerate(plans):
        name = plan if plan != "search" else f"search ±{sweep * 100:.0f} cm"
        print(f"  {name:<16} {returns[p, :, 0].mean():10.1f} {returns[p, :, 1].mean():7.1f} "
              f"{successes[p, :, 0].mean():11.0%} {successes[p, :, 1].mean():4.0%}  "
              + "  ".join(f"{v:25.1f}" for v in values[p].mean(0)))


if __name__ == "__main__":
    main()
