"""Which strategy a Treasure Mountain agent meta-learned (thesis section 8.4.1).

    python -m training.treasure_mountain_report CHECKPOINT [CHECKPOINT ...] [--tasks 100] [--plot paths.png]

On held-out tasks (deterministic actions) each rollout is classified by where the agent went:
- s2: climbs to the mountain top, where the treasure's position shows, then reaches the
  treasure: the Bayes-optimal strategy HyperX learns;
- s1: reaches the treasure without visiting the top (walking the circle): what variBAD learns;
- top only / neither: what is left.
"""
from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np

from sim_bridge.treasure_mountain import MOUNTAIN_TOP_RADIUS, TREASURE_RADIUS

STRATEGIES = ("s2: top, then treasure", "s1: treasure without the top", "top only", "neither")


def first_step(hits: np.ndarray) -> int | None:
    index = np.flatnonzero(hits)
    return int(index[0]) if index.size else None


def classify(positions: np.ndarray, treasure: np.ndarray) -> tuple[str, int | None, int | None]:
    """(strategy, step the top is first reached, step the treasure is first reached) of [T, 2] positions."""
    top = first_step(np.linalg.norm(positions, axis=1) <= MOUNTAIN_TOP_RADIUS)
    found = first_step(np.linalg.norm(positions - treasure, axis=1) <= TREASURE_RADIUS)
    if found is not None:
        strategy = STRATEGIES[0] if top is not None and top < found else STRATEGIES[1]
    else:
        strategy = STRATEGIES[2] if top is not None else STRATEGIES[3]
    return strategy, top, found


def report(checkpoint: Path, tasks: int, seed: int) -> tuple[str, object]:
    from fastadapt_ros.checkpoint import load_checkpoint
    from training.evaluate import confidence_interval, test_rollout

    agent, info = load_checkpoint(checkpoint)
    if info.env_id != "TreasureMountain":
        raise SystemExit(f"{checkpoint} is a {info.env_id} agent, not a TreasureMountain one")
    rollout = test_rollout(agent, info.env_id, tasks, 1, seed, deterministic=True)
    results = [classify(rollout.obs[:, i, :2], rollout.tasks[i]) for i in range(tasks)]
    counts = Counter(strategy for strategy, _, _ in results)
    found = [f for _, _, f in results if f is not None]
    mean, low, high = confidence_interval(rollout.returns[:, 0])
    lines = [f"{checkpoint} ({info.algorithm}, {info.frames:,} frames), {tasks} held-out tasks:",
             f"  return {mean:.1f} [{low:.1f}, {high:.1f}]"]
    lines += [f"  {name}: {counts[name]} ({counts[name] / tasks:.0%})" for name in STRATEGIES]
    if found:
        lines.append(f"  treasure first reached at step {np.median(found):.0f} (median of {len(found)})")
    return "\n".join(lines), rollout


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", type=Path, nargs="+")
    parser.add_argument("--tasks", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--plot", type=Path, help="draw the first checkpoints' paths on six tasks into this file")
    args = parser.parse_args(argv)
    rollouts = []
    for checkpoint in args.checkpoints:
        text, rollout = report(checkpoint, args.tasks, args.seed)
        print(text)
        rollouts.append((checkpoint, rollout))
    if args.plot:
        from training.plots import plot_treasure_mountain_paths

        print(plot_treasure_mountain_paths([r for _, r in rollouts], args.plot,
                                           [c.parent.name or c.stem for c, _ in rollouts]))


if __name__ == "__main__":
    main()
