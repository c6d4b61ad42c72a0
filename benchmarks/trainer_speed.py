"""Where the trainer's time goes, per iteration, for one task distribution (default ML1Reach).

    python benchmarks/trainer_speed.py [--env ML1Reach] [--iterations 3] [--algorithm varibad] [--set KEY=VALUE]
                                       [--pytorch-step]      # --set rollout_workers=N: the envs in N actors

Prints the environments' step alone (as many as the trainer steps, stepped as it steps them, with
random actions: the simulator's limit) and, for a MuJoCo distribution, MuJoCo's own ``mj_step`` on
the same models (what the Python around the physics adds), then the
trainer at the env's thesis settings: frames/s, and each iteration split into the rollout
(environment steps plus the batched agent step), the VAE update and the PPO update.
``--pytorch-step`` steps the agent in PyTorch during rollouts instead of in NumPy.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_bridge.registry import env_class  # noqa: E402
from training.config import apply_overrides, default_config  # noqa: E402
from training.meta_train import Trainer  # noqa: E402
from training.vec_env import VecBAMDP, make_vec_bamdp  # noqa: E402


def env_steps_per_second(env_id: str, num_envs: int, steps: int, threads: int, workers: int) -> float:
    """Environment steps per second of ``num_envs`` environments stepped together, ``steps`` times
    (in ``workers`` rollout workers' actors where that is not 0)."""
    envs = make_vec_bamdp(env_id, num_envs, 1, 0, threads, workers)
    rng = np.random.default_rng(0)
    envs.start_tasks()
    spec = envs.action_spec
    # Drawn before the clock starts: drawing them costs more than a cheap environment's step.
    shape = (steps, num_envs) if spec.is_discrete else (steps, num_envs, len(spec.low))
    actions = torch.as_tensor(rng.integers(spec.n, size=shape) if spec.is_discrete
                              else rng.uniform(spec.low, spec.high, size=shape).astype(np.float32))
    start, taken = time.perf_counter(), 0
    for action in actions:
        done = envs.step(action)[2]
        taken += int(envs.stepped.sum())  # not those waiting out an episode that ended early
        if done:
            envs.next_episodes()
    return taken / (time.perf_counter() - start)


def mujoco_steps_per_second(env_id: str, num_envs: int, steps: int) -> float | None:
    """Environment steps per second of MuJoCo's own ``mj_step`` on ``num_envs`` of the models from
    their tasks' start states, as many substeps as one environment step takes: a step without the
    Python, or any other MuJoCo pass, around it. None for a distribution that is not a MuJoCo model."""
    import mujoco

    vec = VecBAMDP(env_id, num_envs, 1, seed=0)
    vec.start_tasks()
    envs = vec.envs
    if not all(hasattr(env.env, "model") for env in envs):
        return None
    models = [(env.env.model, env.env.data) for env in envs]
    substeps = round(envs[0].env.dt / models[0][0].opt.timestep)
    start = time.perf_counter()
    for _ in range(steps):
        for model, data in models:
            mujoco.mj_step(model, data, nstep=substeps)
    return steps * num_envs / (time.perf_counter() - start)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="ML1Reach")
    parser.add_argument("--algorithm", default="varibad")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (training runs use 1 or 2)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field, as meta_train's --set (repeatable)")
    parser.add_argument("--pytorch-step", action="store_true",
                        help="step the agent in PyTorch during rollouts (Agent.step), not in NumPy")
    args = parser.parse_args(argv)

    # The VAE trains from the first iteration on, as it does after the thesis's precollection,
    # and skips MeLIBA's one-off pretraining.
    try:
        config = apply_overrides(default_config(args.env, args.algorithm),
                                 ["vae.precollect_len=0", "vae.pretrain_len=0", f"num_threads={args.threads}",
                                  *args.set])
    except ValueError as error:  # an unknown env, algorithm or config field, or a bad value
        parser.error(str(error))
    steps = max(1, 3000 // config.ppo.num_processes)
    alone = env_steps_per_second(args.env, config.ppo.num_processes, steps, config.env_threads,
                                 config.rollout_workers)
    print(f"{args.env} step alone ({config.ppo.num_processes} envs as the trainer steps them, random actions): "
          f"{alone:,.0f} env steps/s")
    # A fallen robot's model would run on under mj_step alone, while the trainer waits it out.
    early_ends = env_class(args.env).terminates_early
    physics = None if early_ends else mujoco_steps_per_second(args.env, config.ppo.num_processes, steps)
    if early_ends:
        print("  (no comparison with MuJoCo's mj_step alone: episodes end early, and the step counts those taken)")
    if physics is not None:
        print(f"  MuJoCo's mj_step alone on the same models, the same substeps: {physics:,.0f} env steps/s "
              f"(the rest of a step, Python and any other MuJoCo pass, is {1 - alone / physics:.0%} of it)")
    try:
        trainer = Trainer(config)
    except ValueError as error:  # a method that cannot run on the env
        parser.error(str(error))
    trainer.use_numpy_step &= not args.pytorch_step
    frames = config.ppo.num_processes * config.ppo.num_steps
    trainer.iterate()  # warm-up: buffers, first trajectories
    parts = {"rollout": [], "VAE update": [], "PPO update": []}
    env_frames = trainer.env_frames
    for _ in range(args.iterations):
        start = time.perf_counter()
        rollout = trainer.collect()
        collected = time.perf_counter()
        trainer.update_vae()
        trained_vae = time.perf_counter()
        trainer.update_policy(rollout)
        parts["rollout"].append(collected - start)
        parts["VAE update"].append(trained_vae - collected)
        parts["PPO update"].append(time.perf_counter() - trained_vae)
    total = sum(np.mean(v) for v in parts.values())
    taken = (trainer.env_frames - env_frames) / args.iterations
    env_share = taken / alone / np.mean(parts["rollout"])
    step = "NumPy" if trainer.use_numpy_step else "PyTorch"
    print(f"trainer ({args.algorithm}, {config.ppo.num_processes} x {config.ppo.num_steps} steps per iteration, "
          f"{args.threads} thread(s), {config.env_threads} env thread(s), {config.rollout_workers} rollout "
          f"worker(s), agent stepped in {step}): "
          f"{frames / total:,.0f} frames/s, "
          f"{total:.2f} s per iteration")
    if trainer.early_ends:
        print(f"  of those frames the environments stepped {taken / frames:.0%} ({taken / total:,.0f} env frames/s); "
              "the rest waited out episodes that ended early")
    for name, times in parts.items():
        print(f"  {name}: {np.mean(times):.2f} s ({np.mean(times) / total:.0%})")
    print(f"  of the rollout, environment steps take about {env_share:.0%} (at the rate of the step alone); "
          "the rest is the agent's batched step and bookkeeping")


if __name__ == "__main__":
    main()
