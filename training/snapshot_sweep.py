"""Evaluate every snapshot of a run, to choose the agent to ship on tasks apart from those reported.

    python -m training.snapshot_sweep RUN_DIR [RUN_DIR ...] [--tasks N | --each-task] [--seed 0] [--train-tasks]
        [--from-frames N] [--plot FILE]

Runs can oscillate (a sparse-reward strategy found and lost again; Meta-World success swinging
by tens of points from one snapshot to the next), which makes the last checkpoint a poor pick.
Each snapshot in RUN_DIR/snapshots, and the run's final agent, is rolled out deterministically
for the episodes it was trained on, once on each held-out task where the task set is finite
(``--train-tasks``: the training set; Meta-World's 50 goals, Gridworld's 21), else on ``--tasks``
draws (50). The rows go to
RUN_DIR/snapshot_sweep-{held-out,train}-seedS-{tasksN,each-task}.csv as each is done, and a
rerun evaluates only the snapshots not in it yet. The best is the one with the highest episode-1
success rate where the environment reports success, else (and among equals) the highest return
over the episodes it was trained on, the BAMDP's objective (Gridworld's four: every snapshot that
searches well earns the same in episode 1). Choose on one set of tasks (``--seed 1`` or ``--train-tasks``; with
``--each-task`` only ``--train-tasks`` gives other goals) and report the chosen agent on another
(``training.evaluate``): the best of many snapshots on the reported tasks overstates it.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
from pathlib import Path

import torch

from fastadapt_ros.checkpoint import load_checkpoint, read_checkpoint_info
from training.evaluate import (
    NoTaskSet, add_task_arguments, confidence_interval, describe_tasks, resolve_tasks, test_rollout, trained_episodes,
)
from training.run_control import run_command


def sweep_file(run_dir: Path, tasks: int | None, seed: int, train_tasks: bool) -> Path:
    """Where the sweep of ``run_dir`` on this task set (``tasks`` None: each task once) keeps its rows."""
    count = "each-task" if tasks is None else f"tasks{tasks}"
    return run_dir / f"snapshot_sweep-{'train' if train_tasks else 'held-out'}-seed{seed}-{count}.csv"


def read_rows(path: Path) -> list[dict]:
    """The rows of a sweep file, numbers as numbers (``frames`` an int)."""
    with open(path, newline="") as f:
        rows = [{key: (value if key == "checkpoint" else float(value)) for key, value in raw.items() if value != ""}
                for raw in csv.DictReader(f)]
    for row in rows:
        row["frames"] = int(row["frames"])
    return rows


def write_rows(path: Path, rows: list[dict]) -> None:
    """All rows, by frames; written beside and renamed, so a killed sweep leaves the last whole file."""
    fields = list(dict.fromkeys(key for row in rows for key in row))
    partial = path.with_name(path.name + ".partial")
    with open(partial, "w", newline="") as f:
        writer = csv.DictWriter(f, fields)
        writer.writeheader()
        writer.writerows(sorted(rows, key=lambda row: row["frames"]))
    os.replace(partial, path)


def evaluate_checkpoint(path: Path, tasks: int | None, seed: int, train_tasks: bool) -> dict:
    """One row: the checkpoint's frames, episode-1 return with its 95% interval, the return over the
    trained episodes (``return_trained``), success per episode."""
    agent, info = load_checkpoint(path)
    episodes = trained_episodes(info)
    rollout = test_rollout(agent, info.env_id, tasks, episodes, seed, deterministic=True, train_tasks=train_tasks)
    mean, low, high = confidence_interval(rollout.returns[:, 0])
    row = {"frames": info.frames, "checkpoint": str(path), "return_1": mean,
           "return_trained": float(rollout.returns.sum(1).mean())}
    if tasks is not None:  # draws: an interval; each task once: the exact mean, none
        row.update(return_1_low=low, return_1_high=high)
    if rollout.successes is not None:
        row.update({f"success_{k + 1}": float(rate) for k, rate in enumerate(rollout.successes.mean(0))})
    return row


def best_row(rows: list[dict]) -> dict:
    """The highest episode-1 success rate (where there is one), then the highest return over the
    trained episodes."""
    return max(rows, key=lambda row: (row.get("success_1", 0.0), row["return_trained"]))


def describe(row: dict) -> str:
    successes = sorted(key for key in row if key.startswith("success_"))
    exact = "return_1_low" not in row  # each task once
    interval = " (exact)" if exact else f" [{row['return_1_low']:9.1f}, {row['return_1_high']:9.1f}]"
    text = (f"{row['frames']:>12,}  episode 1 return {row['return_1']:9.1f}{interval}"
            f"  trained episodes {row['return_trained']:9.3f}")
    return text + "".join(f"  success ep{key.split('_')[1]} {row[key]:4.0%}" for key in successes)


def sweep(run_dir: Path, tasks: int | None, seed: int, train_tasks: bool, from_frames: int = 0,
          log=print) -> list[dict]:
    """The rows of every snapshot of ``run_dir`` from ``from_frames`` on, evaluating those not yet swept."""
    path = sweep_file(run_dir, tasks, seed, train_tasks)
    rows = {row["frames"]: row for row in read_rows(path)} if path.exists() else {}
    checkpoints = [c for c in [*(run_dir / "snapshots").glob("agent-*.safetensors"), run_dir / "agent.safetensors"]
                   if c.exists()]
    frames = {c: read_checkpoint_info(c).frames for c in checkpoints}
    for checkpoint in sorted(checkpoints, key=frames.get):
        # A row from before the trained episodes' return was kept is evaluated again.
        if frames[checkpoint] < from_frames or "return_trained" in rows.get(frames[checkpoint], {}):
            continue
        rows[frames[checkpoint]] = evaluate_checkpoint(checkpoint, tasks, seed, train_tasks)
        write_rows(path, list(rows.values()))
        log(describe(rows[frames[checkpoint]]))
    return sorted((row for row in rows.values() if row["frames"] >= from_frames), key=lambda row: row["frames"])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.snapshot_sweep", description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", type=Path, nargs="+")
    add_task_arguments(parser, default_tasks=50)
    parser.add_argument("--from-frames", type=int, default=0, help="leave out snapshots from before this many frames")
    parser.add_argument("--plot", type=Path, help="draw the runs' episode-1 success and return, and the return over "
                                                  "the trained episodes, over frames here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    sweeps = {}
    for run_dir in args.run_dirs:
        if not (run_dir / "config.json").is_file():
            parser.error(f"{run_dir} is not a run directory (no config.json)")
        try:
            tasks = resolve_tasks(args, json.loads((run_dir / "config.json").read_text())["env_id"])
            print(f"{run_dir}: {describe_tasks(tasks, args.train_tasks)}, seed {args.seed}")
            rows = sweep(run_dir, tasks, args.seed, args.train_tasks, args.from_frames)
        except NoTaskSet as error:
            parser.error(str(error))
        if not rows:
            raise SystemExit(f"{run_dir} has no snapshots from {args.from_frames:,} frames on")
        best = best_row(rows)
        print(f"  best: {describe(best).strip()}\n        {best['checkpoint']}")
        sweeps[run_dir.name] = rows
    if args.plot:
        from training.plots import plot_snapshot_sweeps

        print(plot_snapshot_sweeps(sweeps, args.plot))


if __name__ == "__main__":
    run_command(main)
