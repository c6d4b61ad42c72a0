"""Can a reach agent's VAE learn the goal's x once its data holds sideways moves?

    python -m experiments.ml1_reach.reach_sweep_vae_fit CHECKPOINT [--trajectories 64] [--updates 400]
        [--no-sweep] [--tasks 50] [--seed 0]

The agent rolls out on fresh goals (sampled actions, as in training) with an x sweep
(``reach_miss_report.x_sweep``) forced at a random step of episode 1 of each BAMDP, or with none
(``--no-sweep``, the control: as much training on the agent's own behaviour). A copy of its
encoder and reward decoder is then trained on those BAMDPs with the ELBO and the VAE settings
it was trained with; the policy is not touched. Before and after, on the test goals with a sweep
at step 50 of episode 1 (mean actions), it prints the belief's leave-one-task-out R² for the
goal's x, y, z (``belief_probe.held_out_r2``) just before the sweep, just after it and at the
episode's end, and the episode's rewards decoded from the belief after the sweep (RMSE). If the
VAE learns x from sweeps the agent's blind spot is what it does, not what it can infer. A
figure-printing script, not a test.
"""
from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from experiments.belief_probe import decoder_rmse, held_out_r2, rollout_transitions  # noqa: E402
from experiments.ml1_reach.reach_miss_report import GOAL, first_message_after_sweep, x_sweep  # noqa: E402
from fastadapt_ros.agent import Agent  # noqa: E402
from fastadapt_ros.checkpoint import load_checkpoint  # noqa: E402
from sim_bridge.registry import make_env  # noqa: E402
from training.config import TrainConfig  # noqa: E402
from training.evaluate import test_rollout  # noqa: E402
from training.vae import elbo_loss  # noqa: E402

QUARTER = 10  # steps per quarter of the sweep: about 7 cm each way as the hand lags
TEST_SWEEP_AT = 50  # the hand has reached the goal region by then


def report(label: str, agent: Agent, env_id: str, tasks: int, seed: int) -> None:
    rollout = test_rollout(agent, env_id, tasks, 1, seed, deterministic=True,
                           override=x_sweep(np.full(tasks, TEST_SWEEP_AT), QUARTER))
    goals = rollout.tasks[:, GOAL]
    after = first_message_after_sweep(TEST_SWEEP_AT, QUARTER)
    cells = []
    for message in (TEST_SWEEP_AT, after, len(rollout.means) - 1):
        r2 = held_out_r2(rollout.means[message], goals)
        cells.append(" ".join(f"{v:5.2f}" for v in r2))
    rmse = decoder_rmse(agent, rollout, rollout.means[after])
    print(f"{label:>28}  {cells[0]:>17}  {cells[1]:>17}  {cells[2]:>17}  {rmse:12.3f}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--trajectories", type=int, default=64, help="BAMDPs to train the VAE on")
    parser.add_argument("--updates", type=int, default=400, help="VAE updates; 0: report the checkpoint only")
    parser.add_argument("--no-sweep", action="store_true", help="train on the agent's own behaviour only")
    parser.add_argument("--tasks", type=int, default=50, help="test goals to report on")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    agent, info = load_checkpoint(args.checkpoint)
    env = make_env(info.env_id)
    if not getattr(env, "benchmark_name", "").startswith("reach") or agent.reward_decoder is None:
        parser.error(f"{args.checkpoint} is not a variBAD-style agent on a Meta-World reach distribution")
    vae = TrainConfig.from_dict(info.training_config).vae
    episodes = info.training_config["episodes_per_task"]
    names = [env.task_names[i].split("/")[-1] for i in range(GOAL.start, GOAL.stop)]
    print(f"{info.env_id}, {info.algorithm}, {info.frames} frames; VAE trained {args.updates} updates on "
          f"{args.trajectories} BAMDPs {'without' if args.no_sweep else 'with'} a sweep; "
          f"{args.tasks} test goals, sweep at step {TEST_SWEEP_AT}")
    print(f"{'':>28}  {'R² ' + '/'.join(names) + ' before':>17}  {'after the sweep':>17}  "
          f"{'at the end':>17}  {'reward RMSE':>12}")
    report("the checkpoint", agent, info.env_id, args.tasks, args.seed)
    if args.updates == 0:  # only the checkpoint's own belief, e.g. to compare runs' snapshots
        return

    rng = np.random.default_rng(args.seed)
    starts = rng.integers(0, env.horizon - 4 * QUARTER, args.trajectories)
    rollout = test_rollout(agent, info.env_id, args.trajectories, episodes, args.seed, deterministic=False,
                           train_tasks=True, override=None if args.no_sweep else x_sweep(starts, QUARTER))
    data = rollout_transitions(agent, rollout, episodes)

    tuned = copy.deepcopy(agent)
    modules = [tuned.encoder, tuned.reward_decoder]
    optimiser = torch.optim.Adam([p for m in modules for p in m.parameters()], lr=vae.lr)
    generator = torch.Generator().manual_seed(args.seed)
    for update in range(args.updates):
        pick = torch.randint(args.trajectories, (vae.batch_num_trajs,), generator=generator)
        loss, _ = elbo_loss(tuned, vae, {k: v[:, pick] for k, v in data.items()}, generator)
        optimiser.zero_grad()
        loss.backward()
        for module, limit in zip(modules, (vae.encoder_max_grad_norm, vae.decoder_max_grad_norm)):
            if limit > 0:
                nn.utils.clip_grad_norm_(module.parameters(), limit)
        optimiser.step()
        if (update + 1) % max(1, args.updates // 4) == 0:
            report(f"after {update + 1} updates", tuned, info.env_id, args.tasks, args.seed)


if __name__ == "__main__":
    main()
