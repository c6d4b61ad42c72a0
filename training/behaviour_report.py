"""Which strategy a sparse-reward agent meta-learned, per held-out task (thesis chapter 8).

    python -m training.behaviour_report CHECKPOINT [CHECKPOINT ...] [--tasks 100] [--plot paths.png]

Each deterministic rollout on a held-out task is classified by what the agent did:
- TreasureMountain: s2, it climbs to the mountain top, where the treasure's position shows, then
  reaches the treasure (the Bayes-optimal strategy HyperX learns); s1, it reaches the treasure
  without visiting the top (walking the circle, what variBAD learns); top only; neither.
- MultiStageGridworld: the last goal it reached in order, G3 (HyperX), G2 (variBAD + r(s)), G1
  (variBAD) or none.
- SparseHalfCheetahDir: where it first left |x| <= 5, the zone without a task reward: on the
  task's side; on the wrong side and then turned to the task's (the Bayes-optimal strategy when
  the guess was wrong); on the wrong side only; or it never left (variBAD, RL²).
``--plot`` draws the paths of every checkpoint given, one row each (Treasure Mountain, multi-stage
Gridworld).
"""
from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sim_bridge.half_cheetah import SPARSE_HALF_WIDTH
from sim_bridge.multi_stage_gridworld import GOAL_REWARDS
from sim_bridge.treasure_mountain import MOUNTAIN_TOP_RADIUS, TREASURE_RADIUS
from training.run_control import run_command

if TYPE_CHECKING:
    from fastadapt_ros.checkpoint import CheckpointInfo

TREASURE_MOUNTAIN = ("s2: top, then treasure", "s1: treasure without the top", "top only", "neither")
MULTI_STAGE = ("G3 reached", "G2 reached", "G1 reached", "no goal")
SPARSE_CHEETAH = ("out on the task's side", "out the wrong side, then the task's", "out the wrong side only",
                  "never out of |x| <= 5")


def first_step(hits: np.ndarray) -> int | None:
    index = np.flatnonzero(hits)
    return int(index[0]) if index.size else None


def treasure_mountain_strategy(positions: np.ndarray, treasure: np.ndarray) -> tuple[str, int | None, int | None]:
    """(strategy, step the top is first reached, step the treasure is first reached) of [T, 2] positions."""
    top = first_step(np.linalg.norm(positions, axis=1) <= MOUNTAIN_TOP_RADIUS)
    found = first_step(np.linalg.norm(positions - treasure, axis=1) <= TREASURE_RADIUS)
    if found is not None:
        strategy = TREASURE_MOUNTAIN[0] if top is not None and top < found else TREASURE_MOUNTAIN[1]
    else:
        strategy = TREASURE_MOUNTAIN[2] if top is not None else TREASURE_MOUNTAIN[3]
    return strategy, top, found


def multi_stage_stage(rewards: np.ndarray) -> str:
    """The last goal reached, from the rewards of one rollout (each goal pays its own reward)."""
    for goal_reward, stage in zip(reversed(GOAL_REWARDS), MULTI_STAGE):
        if np.any(np.isclose(rewards, goal_reward)):
            return stage
    return MULTI_STAGE[-1]


def sparse_cheetah_exit(x: np.ndarray, direction: float) -> str:
    """Where a rollout's torso x positions [T] first left the zone without a task reward."""
    out = first_step(np.abs(x) > SPARSE_HALF_WIDTH)
    if out is None:
        return SPARSE_CHEETAH[3]
    if x[out] * direction > 0:
        return SPARSE_CHEETAH[0]
    turned = first_step(x * direction > SPARSE_HALF_WIDTH) is not None
    return SPARSE_CHEETAH[1] if turned else SPARSE_CHEETAH[2]


def behaviours(env_id: str, rollout, obs_names: tuple[str, ...]) -> tuple[tuple[str, ...], list[str]]:
    """(the env's behaviour names, the behaviour on each task of ``rollout``)."""
    tasks = range(rollout.returns.shape[0])
    if env_id == "TreasureMountain":
        return TREASURE_MOUNTAIN, [treasure_mountain_strategy(rollout.obs[:, i, :2], rollout.tasks[i])[0]
                                   for i in tasks]
    if env_id == "MultiStageGridworld":
        return MULTI_STAGE, [multi_stage_stage(rollout.rewards[:, i]) for i in tasks]
    if env_id == "SparseHalfCheetahDir":
        x = obs_names.index("torso/x")
        return SPARSE_CHEETAH, [sparse_cheetah_exit(rollout.obs[:, i, x], float(rollout.tasks[i][0])) for i in tasks]
    raise SystemExit(f"no behaviour classes for {env_id}; this report knows TreasureMountain, MultiStageGridworld "
                     "and SparseHalfCheetahDir")


def report(checkpoint: Path, tasks: int, seed: int) -> tuple[str, CheckpointInfo, object]:
    """(text, checkpoint info, rollout) for one checkpoint on ``tasks`` held-out tasks."""
    from fastadapt_ros.checkpoint import load_checkpoint
    from training.evaluate import confidence_interval, test_rollout

    agent, info = load_checkpoint(checkpoint)
    rollout = test_rollout(agent, info.env_id, tasks, 1, seed, deterministic=True)
    names, found = behaviours(info.env_id, rollout, agent.observation_space.names)
    counts = Counter(found)
    mean, low, high = confidence_interval(rollout.returns[:, 0])
    lines = [f"{checkpoint} ({info.env_id}, {info.algorithm}, {info.frames:,} frames), {tasks} held-out tasks:",
             f"  return {mean:.1f} [{low:.1f}, {high:.1f}]"]
    lines += [f"  {name}: {counts[name]} ({counts[name] / tasks:.0%})" for name in names]
    return "\n".join(lines), info, rollout


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.behaviour_report", description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", type=Path, nargs="+")
    parser.add_argument("--tasks", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--plot", type=Path, help="draw the paths on six tasks into this file (Treasure Mountain, "
                                                  "multi-stage Gridworld; all checkpoints of one environment)")
    args = parser.parse_args(argv)
    from training.plots import plot_label

    rollouts, labels, env_ids = [], [], set()
    for checkpoint in args.checkpoints:
        text, info, rollout = report(checkpoint, args.tasks, args.seed)
        print(text)
        rollouts.append(rollout)
        labels.append(plot_label(checkpoint, info.frames))
        env_ids.add(info.env_id)
    if args.plot:
        from training.plots import PATH_PLOTS, plot_paths

        if len(env_ids) != 1 or not env_ids <= PATH_PLOTS.keys():
            raise SystemExit(f"--plot draws the checkpoints of one of {sorted(PATH_PLOTS)}; these are of "
                             f"{sorted(env_ids)}")
        print(plot_paths(env_ids.pop(), rollouts, args.plot, labels))


if __name__ == "__main__":
    run_command(main)
