"""The Bayes-optimal return on the Gridworld task distribution, computed exactly.

    python -m training.gridworld_bayes_optimal [--episodes 4]

Until the goal is found every step pays -0.1 and says only "not here", so the Bayes-optimal
agent follows one open-loop search plan (the same for every goal) and, once it finds the goal,
stays there and walks straight back to it in later episodes. Its value is a dynamic programme
over (episode, step, position, cells not yet searched), maximised over moves. Standing still
before the goal is found is never needed (deferring a wait to the episode's end never loses),
so only moves are searched. The plan is then replayed for every goal to split the return by
episode.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from sim_bridge.gridworld import GOAL_CELLS, GOAL_REWARD, SIZE, START, STEP_REWARD, Gridworld

H = Gridworld.horizon
_CELL_BIT = {cell: 1 << i for i, cell in enumerate(GOAL_CELLS)}


def _neighbours(x: int, y: int):
    for dx, dy in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        if 0 <= x + dx < SIZE and 0 <= y + dy < SIZE:
            yield x + dx, y + dy


NEIGHBOURS = {(x, y): tuple(_neighbours(x, y)) for x in range(SIZE) for y in range(SIZE)}


def return_once_found(cell, step: int) -> float:
    """Return of the rest of an episode after reaching the goal at step ``step`` (1-based)."""
    return GOAL_REWARD * (H - step + 1)


def direct_return(cell) -> float:
    """Episode return when the goal is known: walk the shortest path to it, then stay."""
    distance = abs(cell[0] - START[0]) + abs(cell[1] - START[1])
    return STEP_REWARD * (distance - 1) + return_once_found(cell, distance)


class BayesOptimalPlanner:
    def __init__(self, episodes: int):
        self.episodes = episodes
        self.memo: dict = {}

    def value(self, episode: int, t: int, pos, unsearched: int) -> float:
        """Sum over the goals in ``unsearched`` of their return from step t on, under the best plan."""
        if unsearched == 0:
            return 0.0
        if t == H:
            return self.value(episode + 1, 0, START, unsearched) if episode + 1 < self.episodes else 0.0
        key = (episode, t, pos, unsearched)
        if key in self.memo:
            return self.memo[key]
        best = max(self._move_value(episode, t, nxt, unsearched) for nxt in NEIGHBOURS[pos])
        self.memo[key] = best
        return best

    def _move_value(self, episode: int, t: int, nxt, unsearched: int) -> float:
        bit = _CELL_BIT.get(nxt, 0)
        remaining = bin(unsearched).count("1")
        if unsearched & bit:  # the goal is here for one of the remaining goals
            later = (self.episodes - 1 - episode) * direct_return(nxt)
            found = return_once_found(nxt, t + 1) + later
            return found + STEP_REWARD * (remaining - 1) + self.value(episode, t + 1, nxt, unsearched & ~bit)
        return STEP_REWARD * remaining + self.value(episode, t + 1, nxt, unsearched)

    def plan(self) -> list[list[tuple[int, int]]]:
        """The optimal search plan: the positions visited in each episode until all cells are searched."""
        unsearched = (1 << len(GOAL_CELLS)) - 1
        plan = []
        for episode in range(self.episodes):
            pos, path = START, []
            for t in range(H):
                if not unsearched:
                    break
                pos = max(NEIGHBOURS[pos], key=lambda n: self._move_value(episode, t, n, unsearched))
                unsearched &= ~_CELL_BIT.get(pos, 0)
                path.append(pos)
            plan.append(path)
        return plan


def episode_returns_of_plan(plan, episodes: int) -> np.ndarray:
    """[goals, episodes] returns of following ``plan`` for each goal (then exploiting)."""
    returns = np.zeros((len(GOAL_CELLS), episodes))
    for g, goal in enumerate(GOAL_CELLS):
        found = False
        for episode in range(episodes):
            if found:
                returns[g, episode] = direct_return(goal)
                continue
            path = plan[episode]
            step = next((i + 1 for i, p in enumerate(path) if p == goal), None)
            if step is None:
                returns[g, episode] = STEP_REWARD * H
            else:
                returns[g, episode] = STEP_REWARD * (step - 1) + return_once_found(goal, step)
                found = True
    return returns


def bayes_optimal_returns(episodes: int = 4) -> tuple[float, np.ndarray]:
    """(expected return over ``episodes``, expected return of each episode)."""
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10 * H * episodes))
    planner = BayesOptimalPlanner(episodes)
    total = planner.value(0, 0, START, (1 << len(GOAL_CELLS)) - 1) / len(GOAL_CELLS)
    per_episode = episode_returns_of_plan(planner.plan(), episodes).mean(0)
    assert np.isclose(per_episode.sum(), total), "the replayed plan must reach the programme's value"
    return total, per_episode


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4)
    args = parser.parse_args(argv)
    total, per_episode = bayes_optimal_returns(args.episodes)
    print(f"Gridworld Bayes-optimal expected return over {args.episodes} episode(s): {total:.4f}")
    for k, value in enumerate(per_episode):
        print(f"  episode {k + 1}: {value:.4f}")


if __name__ == "__main__":
    main()
