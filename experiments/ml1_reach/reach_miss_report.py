"""Where a Meta-World reach agent misses its goals: success by goal axis and how close failures came.

    python -m experiments.ml1_reach.reach_miss_report CHECKPOINT [--tasks 50] [--episodes 2] [--seed 0] [--sample]
        [--probe STEP [--probe-steps N]]

Rolls the agent out on the benchmark's test goals (``training.evaluate``'s rollout) with its
mean action, or with sampled actions (``--sample``: what the policy's noise finds that its mean
does not), and prints, per episode: the success rate; the closest approach of the failed episodes
(success is a fingertip within 5 cm of the goal); per goal axis, the correlation of where the
fingertip ended with where the goal is (1: the agent found that coordinate) and its mean
absolute end error on successes and failures; and the success rate of goals near to and far
from the goal region's centre along each axis (median split).

``--probe STEP`` asks whether the agent could use the sideways move it does not make: from step
STEP of episode 1 the hand's x action is overridden, full right for N steps, full left for 2N,
full right for N (at most N cm each way and back, about 7 cm for N = 10 as the hand lags; y, z
and the gripper stay the agent's), and then the agent has control again. Episode 1 then counts as
a success only where the fingertip comes within 5 cm after the sweep, which may pass the goal by
itself. A figure-printing script, not a test.
"""
from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np
import torch

from fastadapt_ros.checkpoint import load_checkpoint
from sim_bridge.meta_world import TASK_NAMES
from sim_bridge.registry import make_env
from training.evaluate import test_rollout

#: The observation gives the end effector's position; the fingers' centre, which success is
#: measured from, sits this far below it (constant over the gripper's opening).
FINGERTIP_BELOW_HAND = np.array([0.0, 0.0, 0.045])
SUCCESS_RADIUS = 0.05
GOAL = slice(3, 6)


def first_message_after_sweep(start: int, quarter: int) -> int:
    """The first message of episode 1 after the agent has control back from a sweep at ``start``."""
    return start + 4 * quarter + 1


def x_sweep(starts: np.ndarray, quarter: int) -> Callable[[int, int, torch.Tensor], torch.Tensor]:
    """A ``test_rollout`` override: from step ``starts[i]`` of episode 1, BAMDP i's x action is
    full right for ``quarter`` steps, full left for twice that and full right again (4 x quarter)."""
    pattern = torch.tensor([1.0, -1.0, 1.0]).repeat_interleave(torch.tensor([quarter, 2 * quarter, quarter]))
    starts = torch.as_tensor(starts)

    def override(episode: int, step: int, applied: torch.Tensor) -> torch.Tensor:
        offset = step - starts
        inside = (offset >= 0) & (offset < len(pattern))
        if episode != 0 or not inside.any():
            return applied
        applied = applied.clone()
        applied[inside, 0] = pattern[offset[inside]]
        return applied

    return override


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--tasks", type=int, default=50)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sample", action="store_true", help="sample actions instead of taking the mean")
    parser.add_argument("--probe", type=int, metavar="STEP", help="override the hand's x action from this step")
    parser.add_argument("--probe-steps", type=int, default=10, metavar="N", help="steps of each quarter of the sweep")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    agent, info = load_checkpoint(args.checkpoint)
    env = make_env(info.env_id)
    if not getattr(env, "benchmark_name", "").startswith("reach"):
        parser.error(f"{args.checkpoint} was trained on {info.env_id}, not a Meta-World reach distribution")
    probe = None if args.probe is None else x_sweep(np.full(args.tasks, args.probe), args.probe_steps)
    after_sweep = None if args.probe is None else first_message_after_sweep(args.probe, args.probe_steps)
    rollout = test_rollout(agent, info.env_id, args.tasks, args.episodes, args.seed,
                           deterministic=not args.sample, override=probe)
    goals, names = rollout.tasks[:, GOAL], TASK_NAMES[GOAL]
    off_centre = np.abs(goals - goals.mean(0))
    far = off_centre > np.median(off_centre, axis=0)
    # Messages per episode: the start observation, then one per step.
    per_episode = env.horizon + 1
    print(f"{info.env_id}, {info.algorithm}, {info.frames} frames; {args.tasks} test goals, "
          f"{'sampled' if args.sample else 'mean'} actions"
          + ("" if args.probe is None else f"; episode 1 swept in x from step {args.probe}, "
             f"success counted after the sweep (step {after_sweep - 1} on)"))
    for k in range(args.episodes):
        fingertip = rollout.obs[k * per_episode:(k + 1) * per_episode, :, 0:3] - FINGERTIP_BELOW_HAND
        distance = np.linalg.norm(fingertip - goals[None], axis=-1)
        success = rollout.successes[:, k]
        if k == 0 and after_sweep is not None:
            distance = distance[after_sweep:]
            success = (distance <= SUCCESS_RADIUS).any(0)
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
