"""Where a Meta-World reach agent misses its goals: success by goal axis and how close failures came.

    PYTHONPATH=. python benchmarks/reach_miss_report.py CHECKPOINT [--tasks 50] [--episodes 2] [--seed 0] [--sample]

Rolls the agent out on the benchmark's test goals (``training.evaluate``'s rollout) with its
mean action, or with sampled actions (``--sample``: what the policy's noise finds that its mean
does not), and prints, per episode: the success rate; the closest approach of the failed episodes
(success is a fingertip within 5 cm of the goal); per goal axis, the correlation of where the
fingertip ended with where the goal is (1: the agent found that coordinate) and its mean
absolute end error on successes and failures; and the success rate of goals near to and far
from the goal region's centre along each axis (median split). A figure-printing script, not a test.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from fastadapt_ros.checkpoint import load_checkpoint
from sim_bridge.meta_world import TASK_NAMES
from sim_bridge.registry import make_env
from training.evaluate import test_rollout

#: The observation gives the end effector's position; the fingers' centre, which success is
#: measured from, sits this far below it (constant over the gripper's opening).
FINGERTIP_BELOW_HAND = np.array([0.0, 0.0, 0.045])
GOAL = slice(3, 6)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--tasks", type=int, default=50)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sample", action="store_true", help="sample actions instead of taking the mean")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    agent, info = load_checkpoint(args.checkpoint)
    env = make_env(info.env_id)
    if not getattr(env, "benchmark_name", "").startswith("reach"):
        parser.error(f"{args.checkpoint} was trained on {info.env_id}, not a Meta-World reach distribution")
    rollout = test_rollout(agent, info.env_id, args.tasks, args.episodes, args.seed,
                           deterministic=not args.sample)
    goals, names = rollout.tasks[:, GOAL], TASK_NAMES[GOAL]
    off_centre = np.abs(goals - goals.mean(0))
    far = off_centre > np.median(off_centre, axis=0)
    # Messages per episode: the start observation, then one per step.
    per_episode = env.horizon + 1
    print(f"{info.env_id}, {info.algorithm}, {info.frames} frames; {args.tasks} test goals, "
          f"{'sampled' if args.sample else 'mean'} actions")
    for k in range(args.episodes):
        fingertip = rollout.obs[k * per_episode:(k + 1) * per_episode, :, 0:3] - FINGERTIP_BELOW_HAND
        distance = np.linalg.norm(fingertip - goals[None], axis=-1)
        success = rollout.successes[:, k]
        end_error = np.abs(fingertip[-1] - goals)
        closest = distance.min(0)[~success] * 100
        print(f"episode {k + 1}: success {success.mean():.0%}; failures' closest approach (cm): "
              + (f"median {np.median(closest):.1f}, range {closest.min():.1f}-{closest.max():.1f}"
                 if len(closest) else "none failed"))
        print(f"  {'axis':>7}  {'corr(end, goal)':>15}  {'end error cm: success':>21}  {'failure':>7}  "
              f"{'success, goal near centre':>25}  {'far':>5}")
        for i, name in enumerate(names):
            corr = np.corrcoef(fingertip[-1, :, i], goals[:, i])[0, 1]
            error = [f"{end_error[mask, i].mean() * 100:.1f}" if mask.any() else "-" for mask in (success, ~success)]
            print(f"  {name:>7}  {corr:15.2f}  {error[0]:>21}  {error[1]:>7}  "
                  f"{success[~far[:, i]].mean():25.0%}  {success[far[:, i]].mean():5.0%}")


if __name__ == "__main__":
    main()
