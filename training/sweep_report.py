"""Aggregate a sweep over seeds: each config's test return with its 95% interval across seeds.

    python -m training.sweep_report SWEEP_DIR [--metric eval/episode_1] [--compare A B] [--plot FILE]

A config is a directory of ``seedN`` runs (``training.sweep`` makes them). For each, at every
frame count its runs logged an evaluation at, the mean over the seeds that got there and its
95% Student-t interval across them (the thesis's shaded curves); then each seed's last value,
their mean and interval, and the runs' wall time. ``--compare A B`` pairs two configs on the
seeds both have: the per-seed differences of their last values, the mean difference and its
interval, and on how many seeds A is above B. The plot (``SWEEP_DIR/sweep_report.png`` unless
``--plot``) draws the curves. The values are what the runs logged: deterministic actions on
held-out tasks, exact where the task set is finite. To evaluate every seed's final agent anew,
give them all to ``training.evaluate``, which prints the interval across them.
"""
from __future__ import annotations

import argparse
import json
import re
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from training.evaluate import t_interval
from training.run_control import run_command
from training.run_progress import headline_metric, metric_series, read_rows
from training.sweep import SWEEP_FILE


@dataclass
class SeedRun:
    seed: int
    #: (frames, value) of every evaluation the run logged.
    series: list[tuple[int, float]]
    wall_s: float


def load_sweep(sweep_dir: Path, metric: str | None) -> tuple[dict[str, list[SeedRun]], dict[str, str]]:
    """Config label -> its seeds' runs, and config label -> the metric followed: ``metric``, or
    else the config's headline one (``run_progress.HEADLINE_METRICS``: CAVIA's differs from variBAD's)."""
    configs: dict[str, list[SeedRun]] = defaultdict(list)
    metrics: dict[str, str] = {}
    for run_dir in sorted(sweep_dir.glob("*/seed*")):
        match = re.fullmatch(r"seed(\d+)", run_dir.name)
        rows = read_rows(run_dir) if match and run_dir.is_dir() else []
        if not rows:
            continue
        label = run_dir.parent.name
        followed = metrics.setdefault(label, metric or headline_metric(rows))
        if followed is None or followed not in rows[0]:
            raise ValueError(f"{run_dir}/progress.csv has no column {followed or 'eval/...'}")
        configs[label].append(SeedRun(int(match[1]), metric_series(rows, followed), float(rows[-1]["wall_s"])))
    if not configs:
        raise ValueError(f"{sweep_dir} holds no runs with logged rows (CONFIG/seedN/progress.csv)")
    for runs in configs.values():
        runs.sort(key=lambda run: run.seed)
    return dict(configs), metrics


def curve(runs: list[SeedRun]) -> np.ndarray:
    """[frames, mean, low, high, seeds] at every frame count any seed evaluated at."""
    by_frames: dict[int, list[float]] = defaultdict(list)
    for run in runs:
        for frames, value in run.series:
            by_frames[frames].append(value)
    return np.array([(frames, *t_interval(values), len(values)) for frames, values in sorted(by_frames.items())])


def finals(runs: list[SeedRun]) -> dict[int, tuple[int, float]]:
    """seed -> (frames, value) of its last evaluation."""
    return {run.seed: run.series[-1] for run in runs if run.series}


def describe_interval(values) -> str:
    mean, low, high = t_interval(values)
    if len(values) < 2:
        return f"{mean:.3f} on one seed: no interval across seeds"
    return f"{mean:.3f}  95% CI [{low:.3f}, {high:.3f}] over {len(values)} seed(s)"


def report_config(label: str, runs: list[SeedRun], metric: str, echo=print) -> None:
    echo(f"{label}: {metric}, seeds {', '.join(str(run.seed) for run in runs)}")
    echo(f"  {'frames':>12}  {'mean':>9}  {'95% CI across seeds':>22}  seeds")
    for frames, mean, low, high, n in curve(runs):
        interval = f"[{low:9.3f}, {high:9.3f}]" if n > 1 else f"{'no interval':>22}"
        echo(f"  {int(frames):>12,}  {mean:9.3f}  {interval}  {int(n)}")
    last = finals(runs)
    if last:
        echo("  last evaluation per seed: " + ", ".join(f"seed {seed} {value:.3f} ({frames:,} frames)"
                                                      for seed, (frames, value) in last.items()))
        echo(f"  last evaluations: {describe_interval([value for _, value in last.values()])}")
    walls = [run.wall_s for run in runs]
    echo(f"  wall time per run: {min(walls) / 60:.1f}-{max(walls) / 60:.1f} min (sum {sum(walls) / 3600:.2f} h)")


def paired_seeds(a: str, b: str, configs: dict[str, list[SeedRun]], metrics: dict[str, str]) -> list[int]:
    """The seeds on which two configs can be compared; ValueError where they cannot be."""
    for label in (a, b):
        if label not in configs:
            raise ValueError(f"no config {label!r} with logged rows; there are {', '.join(configs)}")
    if metrics[a] != metrics[b]:
        raise ValueError(f"{a} follows {metrics[a]} and {b} {metrics[b]}: give both one --metric")
    seeds = sorted(set(finals(configs[a])) & set(finals(configs[b])))
    if not seeds:
        raise ValueError(f"{a} and {b} have no evaluated seed in common")
    return seeds


def compare(a: str, b: str, seeds: list[int], configs: dict[str, list[SeedRun]], echo=print) -> None:
    """The paired comparison of two configs' last evaluations on ``seeds``."""
    finals_a, finals_b = finals(configs[a]), finals(configs[b])
    differences = [finals_a[s][1] - finals_b[s][1] for s in seeds]
    echo(f"{a} minus {b}, paired on seeds {', '.join(map(str, seeds))}:")
    echo("  per seed: " + ", ".join(f"{d:+.3f}" for d in differences))
    echo(f"  mean difference {describe_interval(differences)}; {a} above on "
         f"{sum(d > 0 for d in differences)} of {len(seeds)}")


def sweep_wall_time(sweep_dir: Path) -> str | None:
    path = sweep_dir / SWEEP_FILE
    if not path.is_file():
        return None
    invocations = json.loads(path.read_text())["invocations"]
    total = sum(i["wall_s"] for i in invocations)
    return f"sweep wall time: {total / 60:.1f} min over {len(invocations)} invocation(s) of training.sweep"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.sweep_report", description=__doc__.splitlines()[0])
    parser.add_argument("sweep_dir", type=Path, metavar="SWEEP_DIR")
    parser.add_argument("--metric", help="the progress.csv column to aggregate (default: eval/after_1_steps for "
                                         "CAVIA and MAML, else eval/episode_1)")
    parser.add_argument("--compare", nargs=2, metavar=("A", "B"), help="two config labels to pair on their seeds")
    parser.add_argument("--plot", type=Path, help="where to draw the curves (default SWEEP_DIR/sweep_report.png)")
    args = parser.parse_args(argv)
    try:
        configs, metrics = load_sweep(args.sweep_dir, args.metric)
        seeds = paired_seeds(*args.compare, configs, metrics) if args.compare else None
    except ValueError as error:
        parser.error(str(error))
    for label, runs in configs.items():
        report_config(label, runs, metrics[label])
    if args.compare:
        compare(*args.compare, seeds, configs)
    wall = sweep_wall_time(args.sweep_dir)
    if wall:
        print(wall)
    from training.plots import plot_seed_curves

    curves = {label if len(set(metrics.values())) == 1 else f"{label} ({metrics[label]})": curve(runs)[:, :4]
              for label, runs in configs.items() if any(run.series for run in runs)}
    if curves:
        ylabel = metrics[next(iter(configs))] if len(set(metrics.values())) == 1 else "test return"
        print(f"plot: {plot_seed_curves(curves, args.plot or args.sweep_dir / 'sweep_report.png', ylabel)}")


if __name__ == "__main__":
    run_command(main)
