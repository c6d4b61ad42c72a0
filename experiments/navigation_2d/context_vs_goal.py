"""What CAVIA's 2-parameter context says about the goal after its inner steps (thesis figure 5.8b).

    python -m experiments.navigation_2d.context_vs_goal CHECKPOINT [--tasks 200] [--steps 2] [--plot FILE]
        [--later-lr-factor F]

The agent adapts to ``--tasks`` new Navigation2D goals as the run's evaluations do (20 sampled
rollouts per step, each step on the episodes of the step before); then each goal coordinate is
fitted by least squares as a linear function of the context, and the fit's R² printed per
coordinate after each step, with each context parameter's correlation with each coordinate after
the last. ``--later-lr-factor`` scales the step size of the steps after the first (the agent's
own by default). The plot shows the
contexts coloured by the goal's x and by its y. A figure-printing script, not a test.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace

import numpy as np

from fastadapt_ros.checkpoint import CheckpointError, load_context_policy
from training.evaluate import positive_float
from training.gradient_meta_rl import evaluation_trainer


def linear_fit_r2(inputs: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """R² of the least-squares fit of each target column as an affine function of ``inputs``."""
    design = np.column_stack((inputs, np.ones(len(inputs))))
    coefficients, *_ = np.linalg.lstsq(design, targets, rcond=None)
    residual = ((targets - design @ coefficients) ** 2).sum(0)
    return 1 - residual / ((targets - targets.mean(0)) ** 2).sum(0)


def plot(contexts: np.ndarray, goals: np.ndarray, r2: np.ndarray, path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 4), constrained_layout=True)
    for k, (ax, name) in enumerate(zip(axes, "xy")):
        points = ax.scatter(contexts[:, 0], contexts[:, 1], c=goals[:, k], cmap="coolwarm", s=14, vmin=-0.5, vmax=0.5)
        fig.colorbar(points, ax=ax, label=f"goal {name}")
        ax.set(xlabel="context parameter 1", ylabel="context parameter 2",
               title=f"coloured by the goal's {name} (linear fit R² {r2[k]:.3f})")
    fig.suptitle(title, fontsize=9)
    fig.savefig(path, dpi=120)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--tasks", type=int, default=200, help="new goals (the thesis plots 200)")
    parser.add_argument("--steps", type=int, default=2, help="inner steps before reading the context")
    parser.add_argument("--seed", type=int, default=0, help="seed of the goals and the rollouts")
    parser.add_argument("--later-lr-factor", type=positive_float,
                        help="step size of the steps after the first, as a fraction of the first's")
    parser.add_argument("--plot", help="write the figure to this file")
    args = parser.parse_args(argv)
    try:
        policy, info = load_context_policy(args.checkpoint)
    except CheckpointError as e:
        sys.exit(f"error: {e}")
    if info.env_id != "Navigation2D" or info.architecture.context_size != 2 or info.algorithm != "cavia":
        sys.exit(f"error: {args.checkpoint} is a {info.algorithm} agent for {info.env_id} with "
                 f"{info.architecture.context_size} context parameters; this probe reads CAVIA's 2 on Navigation2D")
    if args.later_lr_factor is not None:
        policy.arch = replace(policy.arch, later_lr_factor=args.later_lr_factor)
    trainer = evaluation_trainer(info, args.tasks, args.steps, args.seed)
    returns, contexts = trainer.adapt_to_test_tasks(policy)
    goals, context = trainer.test_tasks, contexts[-1]
    print(f"{args.checkpoint}: {info.frames:,} frames; {args.tasks} new goals, {args.steps} inner steps, "
          f"later steps at {policy.arch.later_lr_factor:g} x lr {policy.arch.inner_lr:g}")
    print("mean return after 0.." + str(args.steps) + " steps: " + ", ".join(f"{r:.2f}" for r in returns.mean(1)))
    for step in range(1, args.steps + 1):
        r2 = linear_fit_r2(contexts[step], goals)
        change = np.linalg.norm(contexts[step] - contexts[step - 1], axis=1).mean()
        print(f"after {step} step(s): R² of the goal's x from the context: {r2[0]:.3f}; of its y: {r2[1]:.3f} "
              f"(the step moved the context by {change:.3f} on average)")
    for i in range(2):
        print(f"context parameter {i + 1}: correlation with x {np.corrcoef(context[:, i], goals[:, 0])[0, 1]:+.3f}, "
              f"with y {np.corrcoef(context[:, i], goals[:, 1])[0, 1]:+.3f}")
    if args.plot:
        plot(context, goals, r2, args.plot, f"{args.checkpoint}: CAVIA's context after {args.steps} inner steps")
        print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
