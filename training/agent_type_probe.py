"""How well an agent's belief names the other agent's type, step by step (thesis figure 7.3c).

    python -m training.agent_type_probe CHECKPOINT [--fit 80] [--test 20] [--seed 0] [--plot FILE]

Rolls out ``--fit`` + ``--test`` games with sampled actions against fresh draws of the other
agent, then at every step fits a multinomial logistic regression (L2, C = 1, as scikit-learn's
default the thesis used) from the belief's means and log-variances (MeLIBA's m and m_t; RL²'s
GRU head; LIOM's policy sees a sample of it) to the other agent's type on the first ``--fit``
games, and prints its accuracy on the other ``--test``. Chance is one over the number of types.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from fastadapt_ros.checkpoint import CheckpointError, load_checkpoint
from training.evaluate import positive_int, test_rollout
from training.run_control import run_command


def fit_logistic_regression(features: np.ndarray, labels: np.ndarray, classes: int, c: float = 1.0,
                            iterations: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Weights [F, classes] and biases [classes] minimising the summed cross-entropy plus
    ||W||^2 / (2 c), scikit-learn's objective, by L-BFGS on standardised ``features`` [N, F]."""
    x = torch.as_tensor(features, dtype=torch.float64)
    y = torch.as_tensor(labels, dtype=torch.long)
    weights = torch.zeros(x.shape[1], classes, dtype=torch.float64, requires_grad=True)
    biases = torch.zeros(classes, dtype=torch.float64, requires_grad=True)
    optimiser = torch.optim.LBFGS([weights, biases], max_iter=iterations, line_search_fn="strong_wolfe")

    def objective():
        optimiser.zero_grad()
        loss = torch.nn.functional.cross_entropy(x @ weights + biases, y, reduction="sum")
        loss = loss + (weights ** 2).sum() / (2 * c)
        loss.backward()
        return loss

    optimiser.step(objective)
    return weights.detach().numpy(), biases.detach().numpy()


def probe_accuracy(fit_x: np.ndarray, fit_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray,
                   classes: int) -> float:
    """Test accuracy of a logistic regression fitted on (fit_x, fit_y), features standardised on fit_x."""
    mean, std = fit_x.mean(0), fit_x.std(0) + 1e-8
    weights, biases = fit_logistic_regression((fit_x - mean) / std, fit_y, classes)
    predicted = np.argmax(((test_x - mean) / std) @ weights + biases, axis=1)
    return float(np.mean(predicted == test_y))


def accuracy_per_step(agent, env_id: str, fit: int, test: int, seed: int) -> tuple[np.ndarray, int]:
    """The probe's test accuracy at each message of a game, and the number of types."""
    rollout = test_rollout(agent, env_id, fit + test, 1, seed, deterministic=False)
    types, labels = np.unique(rollout.tasks[:, 0], return_inverse=True)
    features = np.concatenate((rollout.means, rollout.logvars), axis=-1)  # [messages, N, 2L]
    accuracies = [probe_accuracy(step[:fit], labels[:fit], step[fit:], labels[fit:], len(types))
                  for step in features]
    return np.array(accuracies), len(types)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.agent_type_probe", description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a belief agent's checkpoint, in a task distribution with another agent")
    parser.add_argument("--fit", type=positive_int, default=80, help="games the probe is fitted on (default 80)")
    parser.add_argument("--test", type=positive_int, default=20, help="games it is tested on (default 20)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--plot", help="draw the accuracy per step into this file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        agent, info = load_checkpoint(args.checkpoint)
    except CheckpointError as error:
        parser.error(str(error))
    if agent.is_oracle or agent.arch.belief_input == "none":
        parser.error(f"{args.checkpoint} is a {info.algorithm} agent: it has no belief to probe")
    accuracies, types = accuracy_per_step(agent, info.env_id, args.fit, args.test, args.seed)
    print(f"{info.env_id}, {info.algorithm}, {info.frames} frames: the other agent's type from the belief, "
          f"{args.fit} games fitted, {args.test} tested, sampled actions (chance {1 / types:.2f})")
    for step, accuracy in enumerate(accuracies):
        print(f"  step {step:3d}: accuracy {accuracy:.2f}")
    if args.plot:
        from training.plots import plot_probe_accuracy

        print(plot_probe_accuracy(accuracies, 1 / types, args.plot, f"{info.env_id}, {info.algorithm}"))


if __name__ == "__main__":
    run_command(main)
