"""Does a HyperX run's hyper-state bonus point back to the middle room once G2 is found?

    python -m experiments.multistage_gridworld.multistage_novelty_probe RUN_DIR

The multi-stage Gridworld's G3 lies in the middle room, which the agent has already crossed on
its way to G1 and G2: by its states alone the room is explored (why variBAD + r(s) never finds
G3, thesis section 8.4.2). HyperX's novelty is on the hyper-state (state, belief), and finding
G2 changes the belief, so the room should look new again. This probe reads the run's own
networks from its training state (the deployable checkpoint has no RND; a carried state will do)
and feeds two scripted walks per task to the belief, as ordinary transitions:
- with G2:    start, G1, the outer room's entrance, G2, back to the entrance, then to G3;
- without G2: the same but turning back at the entrance, so G2 stays unfound (and G3 closed).
Their last legs, from the entrance back to G3, cross the same cells; only the belief differs.
Printed over all 48 tasks: the median ratio of the raw novelty bonus on that leg's middle-room
cells with G2 found to without (above 1: the bonus pulls the agent back after G2), the share of
tasks where it is above 1, and the novelty standing on G2 against that of walking back.
"""
from __future__ import annotations

import argparse
import sys
from collections import deque
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from fastadapt_ros.agent import Agent  # noqa: E402
from sim_bridge.multi_stage_gridworld import (FLOOR, MOVES, ROOM_X, START, TASKS,  # noqa: E402
                                              MultiStageGridworld)
from training.config import TrainConfig  # noqa: E402
from training.exploration import ExplorationBonuses  # noqa: E402
from training.meta_train import TRAINING_STATE  # noqa: E402
from training.training_state import load_training_state  # noqa: E402

STAY = MOVES.index((0, 0))
G2_STAY_STEPS = 3  # steps stood on G2 before walking back


def shortest_path(start: tuple[int, int], goal: tuple[int, int]) -> list[int]:
    """Actions of a shortest walk over the floor from ``start`` to ``goal`` (breadth first)."""
    came_from = {start: None}
    frontier = deque([start])
    while frontier:
        cell = frontier.popleft()
        if cell == goal:
            break
        for action, (dx, dy) in enumerate(MOVES):
            nxt = (cell[0] + dx, cell[1] + dy)
            if action != STAY and nxt in FLOOR and nxt not in came_from:
                came_from[nxt] = (cell, action)
                frontier.append(nxt)
    actions = []
    while came_from[goal] is not None:
        goal, action = came_from[goal]
        actions.append(action)
    return actions[::-1]


def scripted_walks(task: tuple[int, ...]) -> tuple[list[int], list[int], int]:
    """The walks with and without G2 for one task, and the length of their shared last leg."""
    g1, g2, g3 = task[0:2], task[2:4], task[4:6]
    outer_x = ROOM_X["left"] if g2[0] < ROOM_X["middle"] else ROOM_X["right"]
    entrance = (outer_x + 2, 1) if outer_x == ROOM_X["left"] else (outer_x, 1)  # the room's corridor end
    to_entrance = shortest_path(START, g1) + [STAY] + shortest_path(g1, entrance)
    last_leg = shortest_path(entrance, g3)
    with_g2 = to_entrance + shortest_path(entrance, g2) + [STAY] * G2_STAY_STEPS + shortest_path(g2, entrance)
    return with_g2 + last_leg, to_entrance + last_leg, len(last_leg)


@torch.no_grad()
def hyperstates_along(agent: Agent, bonuses: ExplorationBonuses, task: tuple[int, ...],
                      actions: list[int]) -> tuple[torch.Tensor, list[tuple[int, int]], int]:
    """The novelty network's input after each step of a scripted walk [T, D], the cells reached
    and the goals reached at the end."""
    env = MultiStageGridworld()
    env.set_task(np.array(task, dtype=np.float64))
    env.reset()
    belief, hyperstates, cells = agent.prior(1), [], []
    for action in actions:
        obs, reward, *_ = env.step(action)
        obs = torch.as_tensor(obs).reshape(1, -1)
        belief = agent.update_belief(belief, torch.tensor([action]), torch.tensor([reward], dtype=torch.float32), obs)
        hyperstates.append(bonuses.hyperstate(obs, agent.policy_condition(belief, None)))
        cells.append(tuple(int(v) for v in obs[0]))
    return torch.cat(hyperstates), cells, env.goals_reached


def in_middle_room(cell: tuple[int, int]) -> bool:
    return ROOM_X["middle"] <= cell[0] < ROOM_X["middle"] + 3


def probe(agent: Agent, bonuses: ExplorationBonuses, tasks=TASKS) -> dict[str, np.ndarray]:
    """Per task: the ratio of last-leg middle-room novelty with G2 found to without, and the mean
    novelty standing on G2 and walking back from it."""
    ratios, on_g2, walking_back = [], [], []
    for task in tasks:
        with_g2, without_g2, leg = scripted_walks(task)
        found, cells, reached = hyperstates_along(agent, bonuses, task, with_g2)
        unfound, unfound_cells, unfound_reached = hyperstates_along(agent, bonuses, task, without_g2)
        with torch.no_grad():
            found, unfound = bonuses.rnd(found).numpy(), bonuses.rnd(unfound).numpy()
        if not (reached == 3 and unfound_reached == 1 and cells[-leg:] == unfound_cells[-leg:]):
            raise RuntimeError(f"task {task}: the scripted walks do not reach the goals they should")
        # The leg's middle-room cells before G3 (stepping on it pays 100 on one walk only).
        room = [i for i in range(-leg, -1) if in_middle_room(cells[i])]
        ratios.append(found[room].mean() / unfound[room].mean())
        g2_index = cells.index(tuple(task[2:4]))
        on_g2.append(found[g2_index:g2_index + G2_STAY_STEPS + 1].mean())
        walking_back.append(found[g2_index + G2_STAY_STEPS + 1:-1].mean())  # up to G3
    return {"ratio": np.array(ratios), "on_g2": np.array(on_g2), "walking_back": np.array(walking_back)}


def load_run(run_dir: Path) -> tuple[Agent, ExplorationBonuses, int]:
    """The agent and the novelty networks of a run (no RND buffer needed), and its frames."""
    state = load_training_state(run_dir / TRAINING_STATE)
    config = TrainConfig.from_dict(state["config"])
    if config.env_id != "MultiStageGridworld" or not config.exploration.hyperstate_weight:
        raise SystemExit(f"{run_dir}: not a multi-stage Gridworld run with a hyper-state bonus")
    env = MultiStageGridworld()
    agent = Agent(config.architecture, env.observation_spec, env.action_spec)
    agent.load_state_dict(state["agent"])
    bonuses = ExplorationBonuses(config.exploration, agent, 1, config.ppo.gamma, config.num_frames)
    bonuses.rnd.load_state_dict(state["exploration"]["rnd"])
    return agent.eval(), bonuses, state["frames"]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path)
    args = parser.parse_args(argv)
    agent, bonuses, frames = load_run(args.run_dir)
    result = probe(agent, bonuses)
    ratio = result["ratio"]
    print(f"{args.run_dir} at {frames:,} frames, {len(ratio)} tasks:")
    print(f"  middle-room novelty on the way back to G3, G2 found / not found: median {np.median(ratio):.2f} "
          f"(quartiles {np.percentile(ratio, 25):.2f}, {np.percentile(ratio, 75):.2f}); above 1 on "
          f"{np.mean(ratio > 1):.0%} of tasks")
    print(f"  novelty standing on G2: {result['on_g2'].mean():,.0f}; walking back from it: "
          f"{result['walking_back'].mean():,.0f} (ratio {np.mean(result['walking_back'] / result['on_g2']):.2f})")


if __name__ == "__main__":
    main()
