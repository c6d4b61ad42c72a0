"""How far a CAVIA or MAML agent's one inner step moves it on HalfCheetahDir's two directions.

    python -m experiments.half_cheetah.inner_step_size CHECKPOINT [CHECKPOINT ...] [--seed 0]

For each direction (forward, backward): the mean return of 20 sampled rollouts with the initial
parameters, the agent's trained inner step on them, and the mean return of 20 more with the
adapted ones; with how far the step moved the context (CAVIA) and the policy's mean action over
the first rollouts' states. A step that barely moves the mean action cannot tell the directions
apart, whatever its sign. A figure-printing script, not a test.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from fastadapt_ros.checkpoint import CheckpointError, load_context_policy
from training.gradient_meta_rl import EpisodeSampler

DIRECTIONS = np.array([[1.0], [-1.0]])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--seed", type=int, default=0, help="seed of the rollouts' noise")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for path in args.checkpoints:
        try:
            policy, info = load_context_policy(path)
        except CheckpointError as e:
            sys.exit(f"error: {e}")
        if info.env_id != "HalfCheetahDir":
            sys.exit(f"error: {path} is an agent for {info.env_id}; this probe runs HalfCheetahDir")
        sampler = EpisodeSampler(info.env_id, len(DIRECTIONS), info.architecture.rollouts_per_step, args.seed)
        generator = torch.Generator().manual_seed(args.seed)
        parameters, context = policy.start(len(DIRECTIONS))
        before = sampler.sample(policy, DIRECTIONS, parameters, context, generator)
        adapted, adapted_context = policy.adapted_parameters(before, parameters, context)
        adapted, adapted_context = [p.detach() for p in adapted], adapted_context.detach()
        after = sampler.sample(policy, DIRECTIONS, adapted, adapted_context, generator)
        obs = before.obs.flatten(1, 2)
        with torch.no_grad():
            moved = (policy.distribution(adapted, adapted_context, obs).mean
                     - policy.distribution(parameters, context, obs).mean).norm(dim=-1).mean(1)
        print(f"{path}: {info.algorithm}, {info.frames:,} frames, inner lr {info.architecture.inner_lr:g}")
        for k, name in enumerate(("forward", "backward")):
            context_move = (f", context moved {float((adapted_context[k] - context[k].detach()).norm()):.3f}"
                            if context.shape[-1] else "")
            returns = [float(e.rewards[k].sum(-1).mean()) for e in (before, after)]
            print(f"  {name}: return {returns[0]:8.2f} -> {returns[1]:8.2f}; "
                  f"mean action moved {float(moved[k]):.3f}{context_move}")


if __name__ == "__main__":
    main()
