"""What a recorded run shows: per-episode returns and the belief over time, as a table and a plot.

    python -m fastadapt_ros.recording_report RUN.mcap [--plot RUN.png]
    ros2 run fastadapt_ros recording_report RUN.mcap [--plot RUN.png]     # installed

It warns about every step of the loop whose transition, action, belief or surprise the recording lacks,
and about every topic's messages lost between publisher and recording: where the publisher's sequence
number jumps by more than 1. A sequence number that falls back is a new publisher (a restarted node):
it is noted, not counted as a gap.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fastadapt_ros.recording import Recording, RecordingError, recording_parser


@dataclass
class BeliefTrace:
    """A belief (and surprise) per step of a recording, as recorded or as replayed."""

    steps: np.ndarray
    means: np.ndarray  # [N, L]
    logvars: np.ndarray  # [N, L]
    surprise_steps: np.ndarray
    surprises: np.ndarray

    @classmethod
    def recorded(cls, rec: Recording) -> "BeliefTrace":
        steps = np.array(sorted(rec.beliefs), dtype=int)
        width = len(next(iter(rec.beliefs.values()))[0]) if rec.beliefs else 0
        means = np.array([rec.beliefs[s][0] for s in steps], dtype=np.float32).reshape(len(steps), width)
        logvars = np.array([rec.beliefs[s][1] for s in steps], dtype=np.float32).reshape(len(steps), width)
        surprise_steps = np.array(sorted(rec.surprises), dtype=int)
        surprises = np.array([rec.surprises[s][2] for s in surprise_steps])
        return cls(steps, means, logvars, surprise_steps, surprises)


def step_ranges(steps: list[int]) -> str:
    """Sorted steps as ranges: ``0-52, 700``."""
    runs: list[list[int]] = []
    for s in steps:
        if runs and s == runs[-1][1] + 1:
            runs[-1][1] = s
        else:
            runs.append([s, s])
    return ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in runs)


def episode_table(rec: Recording) -> str:
    lines = [f"{'task':>5} {'episode':>7} {'steps':>6} {'return':>10}"]
    for ep in rec.episodes():
        note = "" if ep.complete else "  (cut off by the recording)"
        lines.append(f"{ep.task:>5} {ep.episode + 1:>7} {ep.steps:>6} {ep.ret:>10.2f}{note}")
    return "\n".join(lines)


def plot_recording(rec: Recording, trace: BeliefTrace, path: Path, title: str) -> Path:
    """Reward, latent mean (with one standard deviation) and surprise over the recorded steps."""
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    steps = np.array([tr.step for _, tr in rec.transitions])
    rewards = np.array([np.nan if tr.episode_start else tr.reward for _, tr in rec.transitions])
    fig, (ax_r, ax_b, ax_s) = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    ax_r.plot(steps, rewards, color="k", linewidth=0.8)
    ax_r.set_ylabel("reward")
    std = np.exp(0.5 * trace.logvars)
    for i in range(trace.means.shape[1]):
        ax_b.plot(trace.steps, trace.means[:, i], linewidth=0.9, label=f"latent {i}")
        ax_b.fill_between(trace.steps, trace.means[:, i] - std[:, i], trace.means[:, i] + std[:, i], alpha=0.2)
    ax_b.set_ylabel("belief mean ± std")
    if 0 < trace.means.shape[1] <= 8:  # a recording without beliefs has nothing to label
        ax_b.legend(loc="upper right", fontsize=7, ncol=4)
    ax_s.plot(trace.surprise_steps, trace.surprises, color="C3", linewidth=0.8)
    ax_s.set_ylabel("surprise (reward NLL)")
    ax_s.set_xlabel("step")
    if trace.surprises.size and np.nanmax(trace.surprises) > 0:
        ax_s.set_yscale("symlog", linthresh=1e-2)
    for _, tr in rec.transitions:
        if tr.episode_start:
            for ax in (ax_r, ax_b, ax_s):
                ax.axvline(tr.step, color="k" if tr.new_task else "grey", linewidth=1.2 if tr.new_task else 0.5,
                           linestyle="-" if tr.new_task else ":")
    ax_r.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv=None) -> None:
    parser = recording_parser("fastadapt_ros.recording_report", __doc__)
    parser.add_argument("--plot", type=Path, help="write the plot here (default: next to the recording, .png)")
    args = parser.parse_args(argv)
    try:
        rec = Recording.load(args.recording)
    except RecordingError as e:
        raise SystemExit(f"error: {e}") from None
    env = (rec.env_info or {}).get("env_id", "unknown env")
    agents = ", ".join(f"{m['algorithm']} {Path(m['checkpoint']).name}" for m in rec.models) or "not recorded"
    print(f"{args.recording}: {env}, {len(rec.transitions)} steps, agent(s): {agents}")
    loop_steps = rec.transitions[-1][1].step + 1
    if rec.left_out:
        print(f"note: {rec.left_out} transition(s) left out, of other streams (a restarted or second sim, a stray "
              f"publisher) or out of order: this report covers stream {rec.stream}, the one with the most")
    for topic, steps in rec.missing_steps().items():
        print(f"warning: the recording lacks {topic} for {len(steps)} of the loop's {loop_steps} steps "
              f"({step_ranges(steps)})")
    for topic, gaps in rec.sequence_gaps.items():
        missing = ", ".join(f"{a + 1}-{b - 1}" if b - a > 2 else f"{a + 1}" for a, b in gaps)
        print(f"warning: the recording lacks {sum(b - a - 1 for a, b in gaps)} message(s) of {topic} in "
              f"{len(gaps)} sequence gap(s) (sequence {missing})")
    for topic, count in rec.new_publishers.items():
        print(f"note: {topic}'s sequence number fell back {count} time(s): a new publisher (a restarted node), "
              "not a gap")
    print(episode_table(rec))
    plot = plot_recording(rec, BeliefTrace.recorded(rec), args.plot or args.recording.with_suffix(".png"),
                          f"{args.recording.name}: {env}, recorded belief")
    print(f"plot: {plot}")


if __name__ == "__main__":
    main()
