"""Compare agents of different methods on the same held-out tasks, episode by episode (thesis figures 6.4, 6.5).

    python -m training.compare CHECKPOINT [CHECKPOINT ...] [--tasks N | --each-task] [--episodes K]
        [--labels A B ...] [--plot-returns FILE] [--plot-paths FILE] [--sample] [--seed 0]

Every checkpoint is of one environment: belief agents (variBAD, HyperX, RL², the oracles) act
through ``training.evaluate.test_rollout``, PEARL by posterior sampling
(``training.pearl.posterior_sampling_rollout``), all on the same tasks from the same starts (one
seed; what an env draws as it steps, Treasure Hunt's coins, follows what each agent did). It
prints each agent's return in each episode k of the task with its 95% CI over the tasks (and
success rate, where the env reports one), and each later agent's paired difference from the
first: the per-task differences' mean and CI, which is narrower than the agents' own where their
returns rise and fall together over the tasks. Where each task of a finite set runs once and
every agent is deterministic (no PEARL, whose z is sampled), the figures are exact and carry no
interval. CAVIA and MAML adapt by gradient steps on fresh episodes, not within a task's
episodes: ``training.evaluate`` reports them.

``--plot-returns`` draws the returns per episode, one line per agent (figure 6.5);
``--plot-paths`` the agents' paths on the first tasks, every episode in its colour (figure 6.4 for
SparsePointRobot; also Treasure Mountain and the multi-stage Gridworld).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import torch

from fastadapt_ros.checkpoint import CheckpointError, CheckpointInfo, load_checkpoint, load_pearl_agent, \
    read_checkpoint_info
from fastadapt_ros.gradient_adaptation import METHODS as GRADIENT_METHODS
from training.evaluate import (NoTaskSet, TestRollout, add_task_arguments, default_eval_episodes, describe_mean,
                               describe_success, describe_tasks, positive_int, resolve_tasks, test_rollout,
                               trained_episodes)
from training.run_control import run_command


@dataclass
class Compared:
    path: Path
    info: CheckpointInfo
    rollout: TestRollout
    #: The user's name for it, if any.
    label: str | None = None


def read_infos(paths: list[Path]) -> list[CheckpointInfo]:
    """The checkpoints' descriptions, refused (CheckpointError) unless they can be compared."""
    infos = [read_checkpoint_info(path) for path in paths]
    for path, info in zip(paths, infos):
        if info.algorithm in GRADIENT_METHODS:
            raise CheckpointError(f"{path} is a {info.algorithm} agent, which adapts by gradient steps on fresh "
                                  "episodes rather than within a task's: training.evaluate reports it")
        if info.env_id != infos[0].env_id:
            raise CheckpointError(f"{path} is an agent on {info.env_id}, {paths[0]} one on {infos[0].env_id}: "
                                  "compare agents of one environment")
    return infos


def roll_out(path: Path, info: CheckpointInfo, tasks: int | None, episodes: int, seed: int,
             deterministic: bool, train_tasks: bool) -> TestRollout:
    if info.algorithm == "pearl":
        from training.pearl import posterior_sampling_rollout

        agent, _ = load_pearl_agent(path)
        return posterior_sampling_rollout(agent, info.env_id, tasks, episodes, seed, deterministic,
                                          train_tasks=train_tasks)
    agent, _ = load_checkpoint(path)
    return test_rollout(agent, info.env_id, tasks, episodes, seed, deterministic, train_tasks=train_tasks)


def describe_agent(info: CheckpointInfo) -> str:
    if info.algorithm == "pearl":
        return f"pearl, {info.frames:,} frames, z drawn anew each episode"
    return f"{info.algorithm}, {info.frames:,} frames, trained on {trained_episodes(info)} episode(s) per task"


def report(compared: list[Compared], exact: bool, echo=print) -> None:
    """Each agent's return per episode and, after the first, its paired difference from the first."""
    first = compared[0]
    for j, entry in enumerate(compared):
        name = entry.path if entry.label is None else f"{entry.label} ({entry.path})"
        echo(f"[{j + 1}] {name}: {describe_agent(entry.info)}")
        for k in range(entry.rollout.returns.shape[1]):
            line = f"  episode {k + 1}: return {describe_mean(entry.rollout.returns[:, k], exact)}"
            if j > 0:
                difference = entry.rollout.returns[:, k] - first.rollout.returns[:, k]
                line += f"   minus [1]: {describe_mean(difference, exact)}"
            echo(line + describe_success(entry.rollout, k))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.compare", description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", type=Path, metavar="CHECKPOINT",
                        help="agents of one environment, the first the one the others are compared to")
    add_task_arguments(parser, default_tasks=100)
    parser.add_argument("--episodes", type=positive_int,
                        help="episodes per task (default: 1.5 x the most any agent trained on, PEARL's its "
                             "evaluations' episodes, at least one more)")
    parser.add_argument("--sample", action="store_true", help="sample actions instead of the mean/mode")
    parser.add_argument("--labels", nargs="+", help="the agents' names in the report and plots (default: run "
                                                    "name and frames)")
    parser.add_argument("--plot-returns", type=Path, metavar="FILE", help="draw the returns per episode into FILE")
    parser.add_argument("--plot-paths", type=Path, metavar="FILE",
                        help="draw the paths on the first six tasks into FILE (SparsePointRobot, TreasureMountain, "
                             "MultiStageGridworld)")
    parser.add_argument("--path-episodes", type=positive_int, help="draw the first this many episodes of each path "
                                                                   "(default: all)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.labels is not None and len(args.labels) != len(args.checkpoints):
        parser.error(f"{len(args.labels)} labels for {len(args.checkpoints)} checkpoints")
    if args.path_episodes is not None and args.plot_paths is None:
        parser.error("--path-episodes says how many episodes --plot-paths draws; give --plot-paths FILE")
    from training.plots import PATH_PLOTS, plot_episode_returns, plot_file_error, plot_label, plot_paths

    plots = [path for path in (args.plot_returns, args.plot_paths) if path is not None]
    if len(plots) == 2 and plots[0].resolve() == plots[1].resolve():
        parser.error("--plot-returns and --plot-paths name the same file")
    for path in plots:
        error = plot_file_error(path)
        if error:
            parser.error(error)
    try:
        infos = read_infos(args.checkpoints)
    except CheckpointError as error:
        parser.exit(2, f"{parser.prog}: error: {error}\n")
    env_id = infos[0].env_id
    if args.plot_paths is not None and env_id not in PATH_PLOTS:
        parser.error(f"--plot-paths draws agents of {', '.join(sorted(PATH_PLOTS))}; these are of {env_id}")
    deterministic = not args.sample
    try:
        tasks = resolve_tasks(args, env_id, deterministic)
    except NoTaskSet as error:
        parser.error(str(error))
    labels = args.labels or [plot_label(path, info.frames) for path, info in zip(args.checkpoints, infos)]
    trained = [trained_episodes(info) for info in infos]
    episodes = args.episodes or max(default_eval_episodes(t) for t in trained)
    exact = tasks is None and deterministic and all(info.algorithm != "pearl" for info in infos)
    print(f"{env_id}; {describe_tasks(tasks, args.train_tasks)}, the same for every agent, {episodes} episodes each; "
          f"{'deterministic' if deterministic else 'sampled'} actions"
          + ("; exact: each task once" if exact else "; means with 95% CIs over the tasks"))
    compared = []
    for j, (path, info) in enumerate(zip(args.checkpoints, infos)):
        try:
            rollout = roll_out(path, info, tasks, episodes, args.seed, deterministic, args.train_tasks)
        except (CheckpointError, NoTaskSet) as error:
            parser.exit(2, f"{parser.prog}: error: {error}\n")
        compared.append(Compared(path, info, rollout, None if args.labels is None else args.labels[j]))
    report(compared, exact)
    rollouts = [entry.rollout for entry in compared]
    if args.plot_returns is not None:
        print(plot_episode_returns(rollouts, args.plot_returns, trained[0] if len(set(trained)) == 1 else None,
                                   labels))
    if args.plot_paths is not None:
        print(plot_paths(env_id, rollouts, args.plot_paths, labels, episodes=args.path_episodes))


if __name__ == "__main__":
    run_command(main)
