"""Does a Meta-World reach agent read its goal from where the object lies?

    python -m experiments.ml1_reach.object_position_probe CHECKPOINT [CHECKPOINT ...] [--episodes K] [--seed 0]

Reach's reward ignores the object, but v3's ML1 draws an object position with every goal, and on
the 50 train goals it tells them apart: an agent can learn "object here, goal there" instead of
inferring the goal from its rewards, and no test goal pays for that. The probe rolls each agent out
(mean actions) once on each of the 50 train goals, then on the same goals with each object moved to
another train goal's object position (the next one in the benchmark's order at least 15 cm from this
goal in x-y, as the benchmark's own rule asks), and once on each test goal. A drop from the first to
the second is what the object told the agent. A figure-printing script, not a test.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from fastadapt_ros.checkpoint import load_checkpoint
from sim_bridge.meta_world import MIN_OBJECT_GOAL_DISTANCE
from training.evaluate import NoTaskSet, task_set, test_rollout

OBJECT, GOAL = slice(0, 3), slice(3, 6)


def objects_swapped(goals: np.ndarray) -> np.ndarray:
    """Each task with the object of the next task (cyclically) whose object is far enough from its goal."""
    swapped = goals.copy()
    for i, task in enumerate(goals):
        for k in range(1, len(goals)):
            other = goals[(i + k) % len(goals), OBJECT]
            if np.linalg.norm(other[:2] - task[GOAL][:2]) >= MIN_OBJECT_GOAL_DISTANCE:
                swapped[i, OBJECT] = other
                break
        else:
            raise ValueError(f"no other object lies far enough from goal {i}")
    return swapped


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--episodes", type=int, help="episodes per task (default: as trained)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for path in args.checkpoints:
        agent, info = load_checkpoint(path)
        try:
            train = task_set(info.env_id, train_tasks=True)
        except NoTaskSet:
            parser.error(f"{path} is for {info.env_id}, not a Meta-World ML1 distribution")
        episodes = args.episodes or int(info.extra.get("episodes_per_task", 1))
        print(f"{path}: {info.env_id}, {info.algorithm}, {info.frames} frames; success per episode, mean actions")
        # Where every task's object starts in one place (the FixedObject variants) there is nothing to swap.
        one_place = bool(np.all(train[:, OBJECT] == train[0, OBJECT]))
        conditions = [("train goals", train, True),
                      *([] if one_place else [("train goals, another goal's object", objects_swapped(train), True)]),
                      ("test goals", task_set(info.env_id, train_tasks=False), False)]
        for label, fixed, train_tasks in conditions:
            rollout = test_rollout(agent, info.env_id, len(fixed), episodes, args.seed, deterministic=True,
                                   train_tasks=train_tasks, fixed_tasks=fixed)
            print(f"  {label:36s}", "  ".join(f"{s:6.1%}" for s in rollout.successes.mean(0)))


if __name__ == "__main__":
    main()
