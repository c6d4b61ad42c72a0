"""Write an untrained (randomly initialised) agent checkpoint for any environment.

Both nodes run with it before any training exists:

    python -m fastadapt_ros.make_checkpoint --env HalfCheetahDir --out agent.safetensors
    python -m fastadapt_ros.make_checkpoint --env Navigation2D --algorithm cavia --out cavia.safetensors

A belief agent (the default) has the env's variBAD architecture; a CAVIA or MAML one the
thesis's settings for the env (``training.gradient_meta_rl.default_gradient_config``), a PEARL
one PEARL's (``training.pearl.default_pearl_config``).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from fastadapt_ros.agent import Agent
from fastadapt_ros.architecture import default_architecture
from fastadapt_ros.checkpoint import CheckpointInfo, save_checkpoint
from fastadapt_ros.context_policy import ContextPolicy
from fastadapt_ros.gradient_adaptation import METHODS as GRADIENT_METHODS


def make_untrained_checkpoint(env_id: str, path, seed: int = 0, algorithm: str = "untrained") -> Path:
    from sim_bridge.registry import make_env

    env = make_env(env_id)
    torch.manual_seed(seed)
    if algorithm in GRADIENT_METHODS:
        from training.gradient_meta_rl import default_gradient_config

        config = default_gradient_config(env_id, algorithm)
        policy = ContextPolicy(config.policy, env.observation_spec.size, env.action_spec.network_size)
        info = CheckpointInfo(env_id, algorithm, config.policy, env.observation_spec, env.action_spec,
                              training_config=config.to_dict(), extra={"seed": seed, "untrained": True})
        return save_checkpoint(path, policy, info)
    if algorithm == "pearl":
        from fastadapt_ros.pearl import PearlAgent
        from training.pearl import default_pearl_config

        config = default_pearl_config(env_id)
        agent = PearlAgent(config.architecture, env.observation_spec, env.action_spec)
        info = CheckpointInfo(env_id, "pearl", config.architecture, env.observation_spec, env.action_spec,
                              training_config=config.to_dict(),
                              extra={"seed": seed, "untrained": True, "episodes_per_task": config.eval_episodes})
        return save_checkpoint(path, agent, info)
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
    parser.add_argument("--algorithm", default="untrained", choices=("untrained", *GRADIENT_METHODS, "pearl"),
                        help="a belief agent (untrained), a CAVIA or MAML policy, or a PEARL agent")
    args = parser.parse_args(argv)
    try:
        print(make_untrained_checkpoint(args.env, args.out, args.seed, args.algorithm))
    except ValueError as e:
        parser.error(str(e))


if __name__ == "__main__":
    main()
