"""Write an untrained (randomly initialised) agent checkpoint for any environment.

Both nodes run with it before any training exists:

    python -m fastadapt_ros.make_checkpoint --env HalfCheetahDir --out agent.safetensors
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from fastadapt_ros.agent import Agent
from fastadapt_ros.architecture import default_architecture
from fastadapt_ros.checkpoint import CheckpointInfo, save_checkpoint


def make_untrained_checkpoint(env_id: str, path, seed: int = 0) -> Path:
    from sim_bridge.registry import make_env

    env = make_env(env_id)
    torch.manual_seed(seed)
    arch = default_architecture(env_id)
    agent = Agent(arch, env.observation_spec, env.action_spec)
    info = CheckpointInfo(env_id, "untrained", arch, env.observation_spec, env.action_spec,
                          extra={"seed": seed, "episodes_per_task": env.default_episodes_per_task})
    return save_checkpoint(path, agent, info)


def main(argv=None) -> None:
    from sim_bridge.registry import ENV_IDS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", required=True, choices=ENV_IDS)
    parser.add_argument("--out", required=True, type=Path, help="checkpoint file to write")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random initialisation")
    args = parser.parse_args(argv)
    print(make_untrained_checkpoint(args.env, args.out, args.seed))


if __name__ == "__main__":
    main()
