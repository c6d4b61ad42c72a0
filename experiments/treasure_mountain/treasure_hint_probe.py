"""Can a Treasure Mountain agent use the hint? Put it on the mountain top and see.

    python -m experiments.treasure_mountain.treasure_hint_probe CHECKPOINT [CHECKPOINT ...] [--tasks 40]

Strategy s2 has two halves: climbing to read the treasure's position, and then walking straight
to it. Rollouts of an agent that never climbs say nothing about the second half, so this probe
does the climbing for it: on ``--tasks`` treasures evenly spaced round the circle, a scripted
climb (ten steps of +0.1 in y, from the start to the top; the hint is visible from the ninth)
is fed to the agent's belief as ordinary transitions, and then the agent acts, deterministically,
for the rest of the episode. Printed per checkpoint:
- task R² before and after the top: the leave-one-task-out ridge R² of the treasure's x and y
  from the belief mean after step 8 (the hint not yet seen) and after step 10 (seen). High after
  means the belief holds the position, which the policy no longer sees in the state off the top;
- the treasure's trace in the belief after the top: the spread of the belief mean across tasks
  over the posterior's own std, for the latent dimension where it is largest. R² is blind to
  scale; a trace well under 1 is a position the belief holds but a belief sample (what the
  decoders see) mostly hides, and a small part of what the policy's first layer sees;
- treasure reached from the top: the share of tasks on which the agent gets to the treasure after
  the climb, the median step it arrives at (a straight walk arrives at about 20) and the mean
  return of the episode, climb included.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from experiments.belief_probe import held_out_r2  # noqa: E402
from fastadapt_ros.agent import Agent  # noqa: E402
from fastadapt_ros.checkpoint import load_checkpoint  # noqa: E402
from sim_bridge.treasure_mountain import MAX_STEP, TREASURE_REWARD, TreasureMountain  # noqa: E402

CLIMB_STEPS = 10  # from (0, -1) to the top at (0, 0) at the largest step
BEFORE_HINT_STEP, AFTER_HINT_STEP = 8, 10


def evenly_spaced_treasures(num_tasks: int) -> np.ndarray:
    # Offset from the axes so that no treasure sits on the scripted climb's line.
    angles = np.linspace(0.0, 2.0 * np.pi, num_tasks, endpoint=False) + np.pi / num_tasks
    return np.stack([np.cos(angles), np.sin(angles)], axis=1)


@torch.no_grad()
def climb_then_act(agent: Agent, treasures: np.ndarray) -> dict[str, np.ndarray]:
    """Scripted climb, then the agent's own actions, through ``Agent.step`` as the node runs it.

    Returns the belief means and log-variances after every step [H + 1, N, L], the rewards [H, N]
    and the step at which each task's treasure was first reached (0 where never).
    """
    envs = []
    for treasure in treasures:
        env = TreasureMountain()
        env.set_task(treasure)
        envs.append(env)
    n = len(envs)
    yes, no = torch.ones(n, dtype=torch.bool), torch.zeros(n, dtype=torch.bool)
    obs = torch.as_tensor(np.stack([env.reset()[0] for env in envs]))
    belief, out = agent.step(agent.prior(n), obs, agent.null_action(n), torch.zeros(n), no, yes, True)
    climb = torch.tensor([0.0, MAX_STEP]).expand(n, -1)
    means, logvars, rewards = [belief.mean], [belief.logvar], []
    for t in range(1, TreasureMountain.horizon + 1):
        action = climb if t <= CLIMB_STEPS else agent.applied_action(out.action)
        steps = [env.step(a) for env, a in zip(envs, action.numpy())]
        obs = torch.as_tensor(np.stack([s[0] for s in steps]))
        reward = torch.tensor([s[1] for s in steps], dtype=torch.float32)
        belief, out = agent.step(belief, obs, action, reward, yes, no, True)
        means.append(belief.mean)
        logvars.append(belief.logvar)
        rewards.append(reward.numpy())
    rewards = np.stack(rewards)
    found = rewards == TREASURE_REWARD
    first = np.where(found.any(0), found.argmax(0) + 1, 0)
    return {"means": torch.stack(means).numpy(), "logvars": torch.stack(logvars).numpy(), "rewards": rewards,
            "first_treasure_step": first}


def belief_trace(means: np.ndarray, logvars: np.ndarray) -> float:
    """Largest over latent dimensions of (std of the mean across tasks) / (mean posterior std); [N, L] each."""
    return float((means.std(0) / np.exp(0.5 * logvars).mean(0)).max())


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--tasks", type=int, default=40)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    treasures = evenly_spaced_treasures(args.tasks)
    print(f"{args.tasks} treasures evenly spaced on the circle; scripted climb of {CLIMB_STEPS} steps, then the agent")
    print(f"{'checkpoint':>48}  {'frames':>10}  {'R² x, y before top':>18}  {'after top':>10}  "
          f"{'trace':>5}  {'treasure reached':>16}  {'median step':>11}  {'return':>7}")
    for path in args.checkpoints:
        agent, info = load_checkpoint(path)
        if info.env_id != TreasureMountain.env_id:
            parser.error(f"{path} is a {info.env_id} agent, not a {TreasureMountain.env_id} one")
        result = climb_then_act(agent, treasures)
        before, after = (held_out_r2(result["means"][t], treasures) for t in (BEFORE_HINT_STEP, AFTER_HINT_STEP))
        first = result["first_treasure_step"]
        median = f"{np.median(first[first > 0]):.0f}" if (first > 0).any() else "-"
        name = "/".join(Path(path).parts[-2:])
        trace = belief_trace(result["means"][AFTER_HINT_STEP], result["logvars"][AFTER_HINT_STEP])
        print(f"{name:>48}  {info.frames:10d}  {before[0]:8.2f}, {before[1]:.2f}  "
              f"{after[0]:5.2f}, {after[1]:.2f}  {trace:5.2f}  {(first > 0).mean():16.0%}  {median:>11}  "
              f"{result['rewards'].sum(0).mean():7.1f}")


if __name__ == "__main__":
    main()
