"""Plots a run writes: learning curve, test return per episode, and the belief over a rollout.

    python -m training.plots RUN_DIR      # (re)draw the plots of a run from its files
    python -m training.plots RUN_DIR --agent RUN_DIR/snapshots/agent-N.safetensors   # of a snapshot, into agent-N/
    python -m training.plots --compare RUN_DIR [RUN_DIR ...] --out curves.png   # runs side by side
"""
from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from fastadapt_ros.agent import Agent  # noqa: E402
from fastadapt_ros.checkpoint import CheckpointError, load_checkpoint  # noqa: E402
from fastadapt_ros.wire_format import latent_names  # noqa: E402
from training.evaluate import TestRollout, confidence_interval  # noqa: E402
from training.run_control import run_command  # noqa: E402
from training.run_progress import headline_metric, read_rows  # noqa: E402


def _column(rows, key):
    pairs = [(float(r["frames"]), float(r[key])) for r in rows if r.get(key) not in (None, "")]
    return np.array(pairs).T if pairs else None


def plot_learning_curve(run_dir: Path, reference: float | None = None, out: Path | None = None,
                        agent_frames: int | None = None) -> Path:
    """Returns over frames; where the benchmark defines success (Meta-World), the test success
    rate of each episode k in a second panel. ``agent_frames`` marks where a snapshot was taken."""
    rows = list(csv.DictReader(open(run_dir / "progress.csv")))
    success_keys = sorted(k for k in rows[0] if k.startswith("eval/success_"))
    if success_keys:
        fig, (ax, success_ax) = plt.subplots(1, 2, figsize=(12, 4))
        for key in success_keys:
            column = _column(rows, key)
            if column is not None:
                success_ax.plot(*column, label=f"episode {key.rsplit('_', 1)[1]}")
        success_ax.set(xlabel="frames", ylabel="test success rate", ylim=(-0.02, 1.02))
        success_ax.legend()
        success_ax.grid(alpha=0.3)
    else:
        fig, ax = plt.subplots(figsize=(7, 4))
    episode_keys = sorted(k for k in rows[0] if k.startswith("eval/episode_"))
    training = _column(rows, "return/bamdp")
    if training is not None:
        ax.plot(*training, label="training BAMDP return (sampled actions)", color="grey", alpha=0.6)
    trained = sum(1 for k in rows[0] if k.startswith("return/episode_"))
    evals = [_column(rows, k) for k in episode_keys[:trained]]
    if all(e is not None for e in evals) and evals:
        if trained > 1:  # with one episode the sum is episode 1's curve
            ax.plot(evals[0][0], sum(e[1] for e in evals), label=f"test return, episodes 1-{trained}", color="C0")
        ax.plot(*evals[0], label="test return, episode 1", color="C1")
    if reference is not None:
        ax.axhline(reference, color="k", linestyle="--", label="Bayes-optimal")
    if agent_frames is not None:
        ax.axvline(agent_frames, color="C2", linestyle=":", label=f"this agent ({agent_frames:,} frames)")
    ax.set_xlabel("frames")
    ax.set_ylabel("return")
    ax.legend()
    ax.grid(alpha=0.3)
    return _save(fig, (out or run_dir) / "learning_curve.png")


def plot_label(checkpoint: Path, frames: int) -> str:
    """A checkpoint's name in a legend: its run's (a snapshot's run is two folders up) and how far it had trained."""
    run = checkpoint.parent.parent if checkpoint.parent.name == "snapshots" else checkpoint.parent
    return f"{run.name or checkpoint.stem}\n{frames:.3g} frames".replace("e+0", "e")


def plot_episode_returns(rollouts: list[TestRollout], path: Path, trained_episodes: int | None,
                         labels: list[str] | None = None) -> Path:
    """The return in each episode of the task, with its 95% CI over the tasks: one line per rollout;
    a line after the episodes the agents trained on (``trained_episodes``, where they share it)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for j, rollout in enumerate(rollouts):
        stats = np.array([confidence_interval(rollout.returns[:, k]) for k in range(rollout.returns.shape[1])])
        k = np.arange(1, len(stats) + 1)
        ax.errorbar(k, stats[:, 0], yerr=[stats[:, 0] - stats[:, 1], stats[:, 2] - stats[:, 0]], marker="o",
                    markersize=3, capsize=3, label=None if labels is None else labels[j])
    if trained_episodes is not None:
        ax.axvline(trained_episodes + 0.5, color="grey", linestyle=":", label="trained for")
    ax.set_xlabel("episode k of the task")
    ax.set_ylabel("return (95% CI)")
    if len(k) <= 12:
        ax.set_xticks(k)
    ax.legend()
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_belief_rollout(rollout: TestRollout, path: Path, task_names) -> Path:
    """Latent mean and log-variance over the first held-out task's rollout."""
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    top.plot(rollout.means[:, 0])
    bottom.plot(rollout.logvars[:, 0])
    task = ", ".join(f"{n}={v:.2f}" for n, v in zip(task_names, rollout.tasks[0]))
    top.set_title(f"belief over one test rollout ({task})")
    top.set_ylabel("latent mean")
    bottom.set_ylabel("latent log-variance")
    bottom.set_xlabel("message (episode starts included)")
    return _save(fig, path)


def plot_belief_per_task(rollout: TestRollout, path: Path, task_names, latent_names: list[str]) -> Path:
    """Each latent element's mean (line) and standard deviation (band) over every task's rollout,
    one colour per task: for a belief over another agent, thesis figure 7.2b (row by row, m's
    elements first, then m_t's)."""
    columns = math.ceil(len(latent_names) / 2)
    fig, axes = plt.subplots(2, columns, figsize=(4 * columns, 5), sharex=True, squeeze=False)
    steps = np.arange(rollout.means.shape[0])
    std = np.exp(0.5 * rollout.logvars)
    for i, (ax, name) in enumerate(zip(axes.flat, latent_names)):
        for n, task in enumerate(rollout.tasks):
            label = ", ".join(f"{name}={v:g}" for name, v in zip(task_names, task))
            ax.plot(steps, rollout.means[:, n, i], color=f"C{n}", label=label)
            ax.fill_between(steps, rollout.means[:, n, i] - std[:, n, i], rollout.means[:, n, i] + std[:, n, i],
                            color=f"C{n}", alpha=0.2)
        ax.set_title(name)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("step")
    axes.flat[0].legend(fontsize=8)
    return _save(fig, path)


def plot_probe_accuracy(accuracies: np.ndarray, chance: float, path, title: str) -> Path:
    """A probe's accuracy at telling the other agent's type per step (thesis figure 7.3c)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(accuracies, marker=".", label="logistic regression on the belief")
    ax.axhline(chance, color="grey", linestyle=":", label="chance")
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("step")
    ax.set_ylabel("test accuracy")
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3)
    return _save(fig, Path(path))


@torch.no_grad()
def plot_gridworld_belief(agent: Agent, rollout: TestRollout, path: Path, horizon: int, panels: int = 8) -> Path:
    """The decoder's probability of the goal reward in each cell, at moments of a test rollout: of
    the task with the lowest first-episode return, the longest search, where the belief moves most."""
    cells = torch.tensor([[x, y] for y in range(5) for x in range(5)], dtype=torch.float32)
    task = int(np.argmin(rollout.returns[:, 0]))
    # Most panels in the first episode, where the belief changes; the last at the rollout's end.
    steps = np.r_[np.linspace(0, horizon, panels - 1).round(), len(rollout.means) - 1].astype(int)
    fig, axes = plt.subplots(1, panels, figsize=(2 * panels, 2.4))
    for ax, t in zip(axes, steps):
        latent = torch.as_tensor(rollout.means[t, task], dtype=torch.float32)
        logits = agent.reward_decoder(latent[None], agent.vae_states(cells), None, agent.vae_states(cells))
        grid = agent.reward_decoder.expected_reward_signal(logits).numpy().reshape(5, 5)
        ax.imshow(grid, origin="lower", cmap="Reds", vmin=0, vmax=1)
        path_so_far = rollout.obs[: t + 1, task].astype(float)
        restarts = np.flatnonzero(np.abs(np.diff(path_so_far, axis=0)).sum(1) > 1) + 1  # back to the start
        path_so_far = np.insert(path_so_far, restarts, np.nan, axis=0)  # no line across the jump
        ax.plot(path_so_far[:, 0], path_so_far[:, 1], color="k", linewidth=1)
        ax.plot(*rollout.tasks[task], marker="*", color="gold", markersize=12)
        ax.set_title(f"message {t}")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("decoder's p(goal) per cell; path so far; goal (star)")
    return _save(fig, path)


def _draw_episodes(ax, episodes: list[np.ndarray], **style) -> None:
    """Each episode's path in a colour of its own (episode 1 in C0)."""
    for k, positions in enumerate(episodes):
        ax.plot(positions[:, 0], positions[:, 1], color=f"C{k % 10}", label=f"episode {k + 1}", **style)


def _draw_treasure_mountain(ax, episodes: list[np.ndarray], task: np.ndarray) -> None:
    from sim_bridge.treasure_mountain import MOUNTAIN_RADIUS, MOUNTAIN_TOP_RADIUS, START, WALL

    angles = np.linspace(0, 2 * np.pi, 200)
    ax.plot(np.cos(angles), np.sin(angles), color="grey", linestyle=":", linewidth=1)
    ax.add_patch(plt.Circle((0, 0), MOUNTAIN_RADIUS, color="tan", alpha=0.5))
    ax.add_patch(plt.Circle((0, 0), MOUNTAIN_TOP_RADIUS, color="saddlebrown", alpha=0.8))
    _draw_episodes(ax, episodes, linewidth=1.2)
    ax.plot(*START, marker="o", color="k", markersize=4)
    ax.plot(*task, marker="*", color="gold", markeredgecolor="k", markersize=12)
    ax.set_xlim(-WALL, WALL)
    ax.set_ylim(-WALL, WALL)


def _draw_multi_stage_gridworld(ax, episodes: list[np.ndarray], task: np.ndarray) -> None:
    from sim_bridge.multi_stage_gridworld import FLOOR, START, WIDTH

    for x, y in FLOOR:
        ax.add_patch(plt.Rectangle((x - 0.5, y - 0.5), 1, 1, facecolor="0.92", edgecolor="0.75", linewidth=0.5))
    for k, (x, y) in enumerate(task.reshape(3, 2)):
        ax.text(x, y, f"G{k + 1}", ha="center", va="center", fontsize=7, weight="bold", color=f"C{k + 1}")
    # A small drift along the path separates steps that go back over the same cells.
    drift = np.linspace(-0.25, 0.25, len(episodes[0]))[:, None]
    _draw_episodes(ax, [positions + drift for positions in episodes], linewidth=1, alpha=0.8)
    ax.plot(*START, marker="o", color="k", markersize=3)
    ax.set_xlim(-0.6, WIDTH - 0.4)
    ax.set_ylim(-0.6, 2.6)


def _draw_sparse_point_robot(ax, episodes: list[np.ndarray], task: np.ndarray) -> None:
    from sim_bridge.point_robot import GOAL_RADIUS

    angles = np.linspace(0, np.pi, 100)
    ax.plot(np.cos(angles), np.sin(angles), color="grey", linestyle=":", linewidth=1)  # where goals lie
    ax.add_patch(plt.Circle(task, GOAL_RADIUS, color="gold", alpha=0.4))  # where the reward is
    _draw_episodes(ax, episodes, linewidth=1.2)
    ax.plot(0, 0, marker="o", color="k", markersize=4)
    ax.set_xlim(-1.3, 1.3)
    ax.set_ylim(-0.3, 1.3)


#: Environments whose agent's path is drawn by ``plot_paths``: (draw one task, tasks per row, panel size, title).
PATH_PLOTS = {
    "TreasureMountain": (_draw_treasure_mountain, 6, (2.2, 2.4),
                         "Treasure Mountain: paths from the start (dot), one colour an episode; treasure (star), "
                         "mountain top (dark)"),
    "MultiStageGridworld": (_draw_multi_stage_gridworld, 3, (4.4, 1.4),
                            "Multi-stage Gridworld: paths from the start (dot), one colour an episode; goals G1-G3, "
                            "open in order"),
    "SparsePointRobot": (_draw_sparse_point_robot, 3, (3.0, 2.0),
                         "Sparse 2D navigation: paths from the origin (dot); the goal's rewarding disc (gold) "
                         "on the semicircle of goals"),
}


def plot_paths(env_id: str, rollouts: list[TestRollout], path: Path, labels: list[str], tasks: int = 6,
               episodes: int | None = None) -> Path:
    """Paths on the first ``tasks`` held-out tasks (fewer if fewer ran), one block of rows per rollout
    set; the first ``episodes`` of each task (default all), each in its colour."""
    draw, columns, (width, height), title = PATH_PLOTS[env_id]
    tasks = min(tasks, *(len(rollout.tasks) for rollout in rollouts))
    columns = min(columns, tasks)
    rows_each = math.ceil(tasks / columns)
    fig, axes = plt.subplots(rows_each * len(rollouts), columns, figsize=(width * columns,
                             height * rows_each * len(rollouts) + 0.4), squeeze=False)
    for block, (rollout, label) in enumerate(zip(rollouts, labels)):
        for i in range(rows_each * columns):
            ax = axes[block * rows_each + i // columns, i % columns]
            ax.set_xticks([])
            ax.set_yticks([])
            if i >= tasks:
                ax.axis("off")
                continue
            ran = rollout.returns.shape[1]
            per_episode = rollout.obs[:, i, :2].reshape(ran, -1, 2)  # each episode's start and steps
            draw(ax, list(per_episode[:episodes]), rollout.tasks[i])
            ax.set_aspect("equal")
            if i == 0:
                ax.set_ylabel(label, fontsize=8)
                if min(ran, episodes or ran) > 1:
                    ax.legend(fontsize=6, loc="lower left")
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def plot_runs_compared(run_dirs: list[Path], path: Path, labels: list[str] | None = None) -> Path:
    """Several runs' held-out return over frames, in one plot (ablations, figure 5.7): in episode 1
    for belief agents, after one step for CAVIA and MAML; where every run evaluates success
    (Meta-World), their episode-1 test success rate beside it."""
    runs = [read_rows(run_dir) for run_dir in run_dirs]
    metrics = []
    for run_dir, rows in zip(run_dirs, runs):
        metric = headline_metric(rows)
        if metric is None or _column(rows, metric) is None:
            raise ValueError(f"{run_dir} has no held-out evaluations in its progress.csv yet")
        metrics.append(metric)
    other = next((i for i, metric in enumerate(metrics) if metric != metrics[0]), None)
    if other is not None:
        raise ValueError(f"{run_dirs[0]} is judged by {metrics[0]}, {run_dirs[other]} by {metrics[other]}: "
                         "compare runs of one kind (belief agents, or CAVIA and MAML)")
    with_success = all(_column(rows, "eval/success_1") is not None for rows in runs)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4)) if with_success else plt.subplots(figsize=(7, 4))
    axes = np.atleast_1d(axes)
    returns = "test return, episode 1" if metrics[0] == "eval/episode_1" else "test return after one step"
    panels = [(metrics[0], returns), ("eval/success_1", "test success rate, episode 1")]
    for ax, (key, ylabel) in zip(axes, panels):
        for rows, label in zip(runs, labels or [d.name for d in run_dirs]):
            ax.plot(*_column(rows, key), label=label)
        ax.set(xlabel="frames", ylabel=ylabel)
        ax.legend()
        ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_seed_curves(curves: dict[str, np.ndarray], path: Path, ylabel: str) -> Path:
    """Each config's mean over seeds against frames, shaded over its 95% interval across seeds
    (the thesis's curves); ``curves``: label -> [frames, mean, low, high] rows."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, (frames, mean, low, high) in ((k, np.asarray(v).T) for k, v in curves.items()):
        line, = ax.plot(frames, mean, label=label)
        shown = np.isfinite(low)
        ax.fill_between(frames[shown], low[shown], high[shown], color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set(xlabel="frames", ylabel=ylabel)
    ax.legend()
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_snapshot_sweeps(sweeps: dict[str, list[dict]], path: Path) -> Path:
    """Each run's snapshots evaluated on the same tasks (``training.snapshot_sweep``): the
    episode-1 return with its 95% interval, the return over the trained episodes (what the sweep
    picks by) dashed where it is not episode 1's, and where every run has it the success rate per
    episode."""
    with_success = all("success_1" in row for rows in sweeps.values() for row in rows)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4)) if with_success else plt.subplots(figsize=(7, 4))
    return_ax, success_ax = (axes[0], axes[1]) if with_success else (axes, None)
    for (label, rows), color in zip(sweeps.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"]):
        frames = [row["frames"] for row in rows]
        return_ax.plot(frames, [row["return_1"] for row in rows], color=color, label=label)
        if all("return_1_low" in row for row in rows):  # draws, not each task once
            return_ax.fill_between(frames, [row["return_1_low"] for row in rows],
                                   [row["return_1_high"] for row in rows], color=color, alpha=0.2)
        if any(row["return_trained"] != row["return_1"] for row in rows):  # trained on several episodes
            return_ax.plot(frames, [row["return_trained"] for row in rows], color=color, linestyle="--",
                           label=f"{label}, the trained episodes together")
        if success_ax is not None:
            success_ax.plot(frames, [row["success_1"] for row in rows], color=color, label=f"{label}, episode 1")
            if all("success_2" in row for row in rows):
                success_ax.plot(frames, [row["success_2"] for row in rows], color=color, linestyle=":",
                                label=f"{label}, episode 2")
    return_ax.set(xlabel="frames", ylabel="return: episode 1 (95% CI); trained episodes (dashed)")
    if success_ax is not None:
        success_ax.set(xlabel="frames", ylabel="success rate", ylim=(-0.02, 1.02))
    for ax in np.atleast_1d(axes):
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_file_error(path: Path) -> str | None:
    """Why a plot cannot be written to ``path`` (checked before the rollouts), or None."""
    if path.exists():
        return f"{path} exists; give another file name (nothing was written)"
    if not path.parent.is_dir():
        return f"{path.parent} is not a directory to write {path.name} into"
    probe = plt.figure()
    formats = sorted(probe.canvas.get_supported_filetypes())
    plt.close(probe)
    if path.suffix.lstrip(".").lower() not in formats:
        return f"{path}: matplotlib writes {', '.join('.' + f for f in formats)}, not {path.suffix or 'no suffix'}"
    return None


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_run_plots(run_dir: Path, tasks: int = 32, seed: int = 0, reference: float | None = None,
                    checkpoint: Path | None = None) -> list[Path]:
    """Evaluate the run's final agent on held-out tasks and draw all plots into the run directory;
    with ``checkpoint`` (a snapshot, the agent one ships) its test plots instead, into a directory
    named after it beside it, so that the run's own plots stay as they are."""
    from sim_bridge.registry import make_env
    from training.evaluate import default_eval_episodes, task_set_size, test_rollout

    agent, info = load_checkpoint(checkpoint or run_dir / "agent.safetensors")
    config = run_dir / "config.json"
    run_env = json.loads(config.read_text())["env_id"] if config.is_file() else None
    if checkpoint is not None and run_env not in (None, info.env_id):
        raise CheckpointError(f"{checkpoint} is a {info.env_id} agent, not one of {run_dir}'s ({run_env})")
    out = run_dir if checkpoint is None else checkpoint.with_suffix("")
    out.mkdir(exist_ok=True)
    trained = int(info.extra.get("episodes_per_task", 1))
    rollout = test_rollout(agent, info.env_id, tasks, default_eval_episodes(trained), seed, deterministic=True)
    env = make_env(info.env_id)
    paths = [plot_learning_curve(run_dir, reference, out, None if checkpoint is None else info.frames),
             plot_episode_returns([rollout], out / "episode_returns.png", trained)]
    if not agent.is_oracle and agent.arch.belief_input != "none":
        paths.append(plot_belief_rollout(rollout, out / "belief_rollout.png", env.task_names))
        if agent.action_decoder is not None and task_set_size(info.env_id):  # a belief over other agents' types
            encoder = agent.arch.encoder
            names = (latent_names(encoder.latent_dim, encoder.temporal_latent_dim).split(",")
                     if encoder.temporal_latent_dim else [f"latent_{i}" for i in range(encoder.belief_size)])
            each_type = test_rollout(agent, info.env_id, None, trained, seed, deterministic=True)
            paths.append(plot_belief_per_task(each_type, out / "other_agent_belief.png", env.task_names, names))
        if info.env_id == "Gridworld" and agent.reward_decoder is not None:
            paths.append(plot_gridworld_belief(agent, rollout, out / "gridworld_belief.png", env.horizon))
    if info.env_id in PATH_PLOTS:
        paths.append(plot_paths(info.env_id, [rollout], out / "paths.png", [out.name]))
    return paths


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.plots", description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", type=Path, nargs="+")
    parser.add_argument("--reference", type=float, help="draw this return as a reference line")
    parser.add_argument("--compare", action="store_true", help="the runs' test returns in one plot, into --out")
    parser.add_argument("--out", type=Path, help="the --compare plot's file")
    parser.add_argument("--agent", type=Path, metavar="CHECKPOINT",
                        help="the test plots of this checkpoint (e.g. the snapshot shipped) rather than the run's "
                             "final agent, into a directory named after it; one RUN_DIR")
    args = parser.parse_args(argv)
    if args.compare:
        if args.out is None:
            parser.error("--compare needs --out FILE")
        error = plot_file_error(args.out)
        if error:
            parser.error(error)
        try:
            print(plot_runs_compared(args.run_dirs, args.out))
        except ValueError as error:
            parser.error(str(error))
        return
    if args.agent is not None and len(args.run_dirs) != 1:
        parser.error("--agent takes one RUN_DIR, the run the checkpoint comes from")
    for run_dir in args.run_dirs:
        if not (run_dir / "progress.csv").is_file():
            parser.error(f"{run_dir} is not a run directory (no progress.csv)")
        try:
            paths = write_run_plots(run_dir, reference=args.reference, checkpoint=args.agent)
        except CheckpointError as error:
            parser.error(str(error))
        for path in paths:
            print(path)


if __name__ == "__main__":
    run_command(main)
