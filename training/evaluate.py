"""Evaluate a checkpoint on held-out tasks, for more episodes per task than it was trained for.

    python -m training.evaluate CHECKPOINT [CHECKPOINT ...] [--tasks N | --each-task] [--episodes K] [--seed 0]
        [--sample] [--train-tasks]

Where the task set is finite and its episodes depend only on the task (Gridworld's 21 goals, the
multi-stage Gridworld's 48 tasks, Meta-World's 50 test goals) and actions are deterministic, it
rolls out each task once and prints the exact mean return of each episode k of the BAMDP and each
task's returns: there is nothing to sample, so no confidence interval. Otherwise (sampled actions,
or infinite distributions) it draws ``--tasks`` tasks (100) and prints means with 95% confidence
intervals; ``--tasks N`` asks for draws, ``--each-task`` for each task once, whatever the default.
Task distributions that report success (Meta-World) also get the success rate of each episode k:
an episode succeeds if ``success`` is set at any of its steps. The trainer logs the same numbers
(``eval/episode_k``, ``eval/success_k``) through the same function. Held-out tasks are the
benchmark's test goals where it has them (Meta-World), else fresh draws. ``--train-tasks`` rolls
out on the training set instead (Meta-World's train goals), to tell a failure to generalise from
a failure to learn. Several checkpoints of one config (its seeds: ``SWEEP_DIR/CONFIG/seed*/agent.safetensors``)
are each evaluated alike, on the same tasks, then summarised: each figure's mean over the agents
with a 95% Student-t interval across them (each agent's figure exact where its evaluation is).
"""
from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch

from fastadapt_ros.agent import Agent
from fastadapt_ros.checkpoint import (CheckpointError, load_checkpoint, load_context_policy, load_pearl_agent,
                                      read_checkpoint_info)
from fastadapt_ros.gradient_adaptation import METHODS as GRADIENT_METHODS
from sim_bridge.registry import make_env
from training.run_control import run_command
from training.vec_env import VecBAMDP, refuse_early_ends

#: Offsets the task seed so evaluation tasks are fresh draws, not the training tasks' stream.
HELD_OUT_SEED_OFFSET = 1_000_003


@dataclass
class TestRollout:
    """One BAMDP per held-out task: returns [N, episodes] and, per message, what the agent saw."""

    returns: np.ndarray
    tasks: np.ndarray
    #: [messages, N, ...]: observations, belief means and log-variances after each message.
    obs: np.ndarray
    means: np.ndarray
    logvars: np.ndarray
    #: [messages, N]: the reward each message carried (0 at episode starts).
    rewards: np.ndarray
    #: [messages, N, A]: the applied action that led to each message (the null action at episode starts).
    actions: np.ndarray
    #: [N, episodes]: whether the episode succeeded; None where the env reports no success.
    successes: np.ndarray | None = None


def oracle_input(agent: Agent, envs: VecBAMDP) -> torch.Tensor | None:
    """What an oracle conditions on now, [N, n]: the true tasks or the exact beliefs; None for others."""
    if not agent.is_oracle:
        return None
    return envs.exact_beliefs() if agent.arch.oracle_input == "exact_belief" else envs.tasks()


class NoTaskSet(ValueError):
    """The distribution is no finite set of tasks to run each of once (``TaskEnv.finite_task_set``)."""


def task_set(env_id: str, train_tasks: bool) -> np.ndarray:
    """The distribution's finite held-out (or training) task set, [tasks, task size]."""
    tasks = make_env(env_id).finite_task_set(held_out=not train_tasks)
    if tasks is None:
        raise NoTaskSet(f"{env_id} has no finite task set to run each task of once (Gridworld, "
                        "MultiStageGridworld and Meta-World's ML1 have); draw tasks with --tasks N")
    return tasks


def task_set_size(env_id: str, train_tasks: bool = False) -> int | None:
    """How many tasks ``task_set`` has; None where the distribution has no finite set."""
    try:
        return len(task_set(env_id, train_tasks))
    except NoTaskSet:
        return None


@torch.no_grad()
def test_rollout(agent: Agent, env_id: str, num_tasks: int | None, episodes: int, seed: int,
                 deterministic: bool, train_tasks: bool = False,
                 override: Callable[[int, int, torch.Tensor], torch.Tensor] | None = None,
                 fixed_tasks: np.ndarray | None = None) -> TestRollout:
    """The agent rolled out through ``Agent.step`` on ``num_tasks`` held-out tasks (or training tasks);
    ``num_tasks`` None: once on each task of the benchmark's set (``task_set``).

    ``override(episode, step, applied)``, where given, replaces the applied actions [N, A] at each
    step (a scripted move, for diagnostics); the agent is told the action that was applied.
    ``fixed_tasks`` [num_tasks, task size], where given, are the tasks to run instead of draws.
    """
    if num_tasks is None:
        if fixed_tasks is not None:
            raise ValueError("fixed_tasks are the tasks to run; leave num_tasks at their number")
        fixed_tasks = task_set(env_id, train_tasks)
        num_tasks = len(fixed_tasks)
    # Sampled actions come from the seed too, and the caller's generator (a run's) is left as it was.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed + HELD_OUT_SEED_OFFSET)
        return _rollout(agent, env_id, num_tasks, episodes, seed, deterministic, train_tasks, override, fixed_tasks)


def _rollout(agent, env_id, num_tasks, episodes, seed, deterministic, train_tasks, override, fixed_tasks):
    envs = VecBAMDP(env_id, num_tasks, episodes, seed + HELD_OUT_SEED_OFFSET, held_out=not train_tasks,
                    fixed_tasks=fixed_tasks)
    n = len(envs)
    no = torch.zeros(n, dtype=torch.bool)
    obs, new_task = envs.start_tasks()
    tasks = envs.tasks()
    task = oracle_input(agent, envs)
    belief, out = agent.step(agent.prior(n), obs, agent.null_action(n), torch.zeros(n), no, new_task,
                             deterministic, task)
    trace, rewards, actions = [(obs, belief)], [np.zeros(n)], [agent.null_action(n)]
    returns, successes = np.zeros((n, episodes)), np.zeros((n, episodes), dtype=bool)
    for episode in range(episodes):
        for step in range(envs.horizon):
            applied = agent.applied_action(out.action)
            if override is not None:
                applied = override(episode, step, applied)
            obs, reward, _ = envs.step(applied)
            returns[:, episode] += reward.numpy()
            if envs.reports_success:
                successes[:, episode] |= [info["success"] for info in envs.last_infos]
            task = oracle_input(agent, envs)
            # An env whose episode ended early waits it out: no transition, the belief is kept.
            belief, out = agent.step(belief, obs, applied, reward, envs.stepped, no, deterministic, task)
            trace.append((obs, belief))
            rewards.append(reward.numpy())
            actions.append(applied)
        if episode + 1 < episodes:
            obs, new_task = envs.next_episodes()
            task = oracle_input(agent, envs)
            belief, out = agent.step(belief, obs, applied, torch.zeros(n), no, new_task, deterministic, task)
            trace.append((obs, belief))
            rewards.append(np.zeros(n))
            actions.append(agent.null_action(n))
    stack = lambda get: np.stack([get(o, b).numpy() for o, b in trace])  # noqa: E731
    return TestRollout(returns, tasks.numpy(), stack(lambda o, b: o), stack(lambda o, b: b.mean),
                       stack(lambda o, b: b.logvar), np.stack(rewards), torch.stack(actions).numpy(),
                       successes if envs.reports_success else None)


def trained_episodes(info) -> int:
    """The episodes per task a checkpoint's agent was trained for (a BAMDP's k); for PEARL, which
    trains on single episodes, the episodes its evaluations ran."""
    return int(info.extra.get("episodes_per_task", 3 if info.algorithm == "pearl" else 1))


def default_eval_episodes(trained_episodes: int) -> int:
    """More episodes than trained: 1.5 x, and at least one more."""
    return max(trained_episodes + 1, math.ceil(1.5 * trained_episodes))


def confidence_interval(values: np.ndarray) -> tuple[float, float, float]:
    """Mean and 95% normal-approximation interval over the first axis."""
    mean = float(values.mean())
    half = 1.96 * float(values.std(ddof=1)) / math.sqrt(len(values)) if len(values) > 1 else float("nan")
    return mean, mean - half, mean + half


def t_interval(values) -> tuple[float, float, float]:
    """Mean and 95% Student-t interval: for a few values (seeds), where the normal one is too narrow."""
    values = np.asarray(values, dtype=float)
    mean = float(values.mean())
    if len(values) < 2:
        return mean, float("nan"), float("nan")
    from scipy.stats import t

    half = float(t.ppf(0.975, len(values) - 1)) * float(values.std(ddof=1)) / math.sqrt(len(values))
    return mean, mean - half, mean + half


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def positive_float(text: str) -> float:
    value = float(text)
    if not value > 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def add_task_arguments(parser: argparse.ArgumentParser, default_tasks: int) -> None:
    """Which tasks to roll out: ``--tasks N`` draws or ``--each-task``, held-out or ``--train-tasks``, ``--seed``.

    Neither given: each task once where the task set is finite, else ``default_tasks`` draws (``resolve_tasks``).
    """
    count = parser.add_mutually_exclusive_group()
    count.add_argument("--tasks", type=positive_int, default=None,
                       help=f"draw this many tasks (with replacement) and roll out each (default: each task once "
                            f"where the task set is finite, else {default_tasks})")
    count.add_argument("--each-task", action="store_true",
                       help="roll out once on each task of the finite task set (Gridworld's 21 goals, "
                            "Meta-World's 50 test goals, ...)")
    parser.set_defaults(default_tasks=default_tasks)
    parser.add_argument("--train-tasks", action="store_true",
                        help="roll out on the training task set (Meta-World's train goals) instead of the held-out one")
    parser.add_argument("--seed", type=int, default=0, help="seeds the task draws and resets")


def resolve_tasks(args: argparse.Namespace, env_id: str, deterministic: bool = True) -> int | None:
    """The ``num_tasks`` for ``test_rollout`` that the arguments ask for: None for each task once."""
    if args.each_task:
        return None
    if args.tasks is not None:
        return args.tasks
    finite = task_set_size(env_id, args.train_tasks) is not None
    return None if deterministic and finite else args.default_tasks


def describe_tasks(tasks: int | None, train_tasks: bool) -> str:
    """``tasks`` None: each task of the set once."""
    kind = "training" if train_tasks else "held-out"
    return f"each {kind} task once" if tasks is None else f"{tasks} {kind} tasks"


def describe_mean(values: np.ndarray, exact: bool) -> str:
    """A mean over tasks: exact, or with its 95% CI."""
    if exact:
        return f"{values.mean():9.3f}"
    mean, low, high = confidence_interval(values)
    return f"{mean:9.2f}  95% CI [{low:9.2f}, {high:9.2f}]"


def describe_success(rollout: TestRollout, episode: int) -> str:
    """The episode's success rate, where the env reports success."""
    return "" if rollout.successes is None else f"  success {rollout.successes[:, episode].mean():6.1%}"


def report(rollout: TestRollout, trained: int, exact: bool, task_names: tuple[str, ...], echo=print) -> None:
    """Per-episode means (exact, or with 95% CIs over tasks), and for an exact evaluation each task's returns."""
    returns = rollout.returns
    for k in range(returns.shape[1]):
        echo(f"  episode {k + 1}: return {describe_mean(returns[:, k], exact)}{describe_success(rollout, k)}")
    together = returns[:, :trained].sum(1)
    if exact:
        echo(f"  first {trained} episode(s) together: {together.mean():.3f} (exact: each task once, "
             "deterministic actions)")
        echo(f"  per task ({', '.join(task_names)}): return of each episode; first {trained} together")
        for task, task_returns, total in zip(rollout.tasks, returns, together):
            cells = " ".join(f"{v:8.2f}" for v in task_returns)
            echo(f"    ({', '.join(f'{v:.4g}' for v in task)}): {cells}  | {total:8.2f}")
    else:
        mean, low, high = confidence_interval(together)
        echo(f"  first {trained} episode(s) together: {mean:.2f}  95% CI [{low:.2f}, {high:.2f}]")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.evaluate", description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", metavar="CHECKPOINT",
                        help="an agent's .safetensors checkpoint (a run's agent.safetensors); several, e.g. the "
                             "seeds of one config, are each evaluated alike and then summarised across them")
    add_task_arguments(parser, default_tasks=100)
    parser.add_argument("--episodes", type=positive_int,
                        help="episodes per task (default: 1.5 x trained, at least +1)")
    parser.add_argument("--sample", action="store_true", help="sample actions instead of the mean/mode")
    parser.add_argument("--steps", type=positive_int, default=3,
                        help="CAVIA and MAML: inner gradient steps to adapt by, each on fresh episodes (default 3)")
    parser.add_argument("--later-lr-factor", type=positive_float,
                        help="CAVIA and MAML: step size of the steps after the first, as a fraction of the "
                             "first's (default: the checkpoint's)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        infos = [read_checkpoint_info(path) for path in args.checkpoints]
    except CheckpointError as error:
        parser.exit(2, f"{parser.prog}: error: {error}\n")
    first = infos[0]
    if first.algorithm in GRADIENT_METHODS:
        try:
            refuse_early_ends(first.env_id, f"{first.algorithm}'s evaluation")
        except ValueError as error:
            parser.error(str(error))
    kind = lambda i: (i.env_id, i.algorithm, i.extra.get("episodes_per_task"))  # noqa: E731
    for path, info in zip(args.checkpoints, infos):
        if kind(info) != kind(first):
            parser.error(f"{path} is a {info.algorithm} agent on {info.env_id}, {args.checkpoints[0]} a "
                         f"{first.algorithm} one on {first.env_id} (or trained on other episodes per task): "
                         "give one config's seeds together")
    evaluate_one = (evaluate_gradient_adaptation if first.algorithm in GRADIENT_METHODS
                    else evaluate_pearl_agent if first.algorithm == "pearl" else evaluate_belief_agent)
    results = []
    for path in args.checkpoints:
        if len(args.checkpoints) > 1:
            print(f"{path}:")
        results.append(evaluate_one(path, args, parser))
    if len(results) > 1:
        report_across_agents(results[0][0], [values for _, values in results])


def evaluate_belief_agent(path: str, args: argparse.Namespace,
                          parser: argparse.ArgumentParser) -> tuple[list[str], np.ndarray]:
    """Report one belief agent's returns; its figures' names and per-task values [tasks, figures]."""
    try:
        agent, info = load_checkpoint(path)
    except CheckpointError as error:
        parser.exit(2, f"{parser.prog}: error: {error}\n")
    if args.later_lr_factor is not None:
        parser.error("--later-lr-factor is for CAVIA and MAML agents")
    trained = trained_episodes(info)
    episodes = args.episodes or default_eval_episodes(trained)
    deterministic = not args.sample
    try:
        tasks = resolve_tasks(args, info.env_id, deterministic)
        rollout = test_rollout(agent, info.env_id, tasks, episodes, args.seed, deterministic,
                               train_tasks=args.train_tasks)
    except NoTaskSet as error:
        parser.error(str(error))
    print(f"{info.env_id}, {info.algorithm}, {info.frames} frames; {describe_tasks(tasks, args.train_tasks)}, "
          f"{'deterministic' if deterministic else 'sampled'} actions; trained on {trained} episode(s) per task")
    together = min(trained, episodes)  # --episodes can ask for fewer than it trained on
    report(rollout, together, exact=tasks is None and deterministic, task_names=make_env(info.env_id).task_names)
    names = [f"episode {k + 1}" for k in range(episodes)] + [f"first {together} episode(s) together"]
    return names, np.column_stack([rollout.returns, rollout.returns[:, :together].sum(1)])


def evaluate_gradient_adaptation(path: str, args: argparse.Namespace,
                                 parser: argparse.ArgumentParser) -> tuple[list[str], np.ndarray]:
    """A CAVIA or MAML checkpoint: the return after 0 .. --steps inner steps, each on fresh episodes."""
    from training.gradient_meta_rl import evaluate_checkpoint

    if args.each_task or args.train_tasks or args.episodes:
        parser.error("--each-task, --train-tasks and --episodes are for belief agents; a CAVIA or MAML "
                     "agent is evaluated by --steps on --tasks new tasks")
    policy, info = load_context_policy(path)
    if args.later_lr_factor is not None:
        policy.arch = replace(policy.arch, later_lr_factor=args.later_lr_factor)
    tasks = args.tasks or info.training_config["eval_tasks"]
    returns = evaluate_checkpoint(policy, info, tasks, args.steps, args.seed)
    arch = policy.arch
    print(f"{info.env_id}, {info.algorithm}, {info.frames} frames; {tasks} new tasks, "
          f"{arch.rollouts_per_step} episodes with sampled actions before each step of lr {arch.inner_lr:g} "
          f"({arch.inner_lr * arch.later_lr_factor:g} after the first)")
    for step, per_task in enumerate(returns):
        mean, low, high = confidence_interval(per_task)
        print(f"  after {step} step(s): return {mean:9.2f}  95% CI [{low:9.2f}, {high:9.2f}]")
    return [f"after {step} step(s)" for step in range(len(returns))], returns.T


def evaluate_pearl_agent(path: str, args: argparse.Namespace,
                         parser: argparse.ArgumentParser) -> tuple[list[str], np.ndarray]:
    """A PEARL checkpoint: each episode's return under posterior sampling (``training.pearl``)."""
    from training.pearl import posterior_sampling_rollout

    if args.later_lr_factor is not None:
        parser.error("--later-lr-factor is for CAVIA and MAML agents")
    try:
        agent, info = load_pearl_agent(path)
    except CheckpointError as error:
        parser.exit(2, f"{parser.prog}: error: {error}\n")
    # Draws of z make every figure a sample, each task once too: the default stays the run's draws.
    tasks = None if args.each_task else args.tasks or info.training_config["eval_tasks"]
    episodes = args.episodes or trained_episodes(info)
    try:
        rollout = posterior_sampling_rollout(agent, info.env_id, tasks, episodes, args.seed,
                                             deterministic=not args.sample, train_tasks=args.train_tasks)
    except NoTaskSet as error:
        parser.error(str(error))
    print(f"{info.env_id}, pearl, {info.frames} frames; {describe_tasks(tasks, args.train_tasks)}, "
          f"{'sampled' if args.sample else 'mean'} actions, z drawn from the prior in episode 1 and from the "
          "posterior of the episodes before in each later")
    report(rollout, episodes, exact=False, task_names=make_env(info.env_id).task_names)
    names = [f"episode {k + 1}" for k in range(episodes)] + [f"first {episodes} episode(s) together"]
    return names, np.column_stack([rollout.returns, rollout.returns.sum(1)])


def report_across_agents(names: list[str], values: list[np.ndarray], echo=print) -> None:
    """Several agents of one config (its seeds), each on the same tasks: each figure's mean over
    the agents' means with a 95% Student-t interval across them. Where the tasks are draws, each
    agent's mean carries their spread too; where they are the whole set (exact), only the seeds'."""
    echo(f"across the {len(values)} agents (the mean of their means over the tasks; 95% Student-t interval):")
    for j, name in enumerate(names):
        mean, low, high = t_interval([v[:, j].mean() for v in values])
        echo(f"  {name}: {mean:9.3f}  95% CI across agents [{low:9.3f}, {high:9.3f}]")


if __name__ == "__main__":
    run_command(main)
