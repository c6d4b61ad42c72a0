"""The Bayes-optimal return on the Gridworld task distribution, computed exactly.

    python -m training.gridworld_bayes_optimal [--episodes 4]

Until the goal is found every step pays -0.1 and says only "not here", so the Bayes-optimal
agent follows one open-loop search plan (the same for every goal) and, once it finds the goal,
stays there and walks straight back to it in later episodes. Its value is a dynamic programme
over (episode, step, position, cells not yet searched), maximised over plans (see
``BayesOptimalPlanner``); the plan is then replayed for every goal to split the return by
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
    """Maximises the summed return over the goals not yet searched, as a search over plans.

    Between two discoveries an optimal plan walks over searched cells only (an unsearched cell
    on the way would be the next discovery), so it may as well take the shortest such walk:
    reaching the same cell sooner, with the same cells searched, never loses (any spare step
    can be spent waiting). The search therefore branches on the next cell to search, reached
    by a shortest walk over searched cells, or on idling to the episode's end.
    """

    def __init__(self, episodes: int, search_episodes: int | None = None, leftover_known: bool = False):
        """Plans search for ``search_episodes`` (default all) of the ``episodes``.

        Cells still unsearched after them are then never found (a lower bound on the optimum)
        or, with ``leftover_known``, known for free (an upper bound): when both bounds meet,
        the value is exact with a search of that length.
        """
        self.episodes = episodes
        self.search_episodes = episodes if search_episodes is None else search_episodes
        self.leftover_known = leftover_known
        self.memo: dict = {}

    def value(self, episode: int, t: int, pos, unsearched: int) -> float:
        """Sum over the goals in ``unsearched`` of their return from step t on, under the best plan."""
        return self._best(episode, t, pos, unsearched)[0]

    def _best(self, episode: int, t: int, pos, unsearched: int):
        """(value, next cell to search or None to idle to the episode's end, its distance)."""
        if unsearched == 0:
            return 0.0, None, 0
        key = (episode, t, pos, unsearched)
        if key in self.memo:
            return self.memo[key]
        remaining = bin(unsearched).count("1")
        best = (self._idle_value(episode, t, unsearched, remaining), None, 0)
        for cell, distance in self._next_cells(pos, unsearched, H - t):
            bit = _CELL_BIT[cell]
            step = t + distance  # the step (1-based) at which ``cell`` is searched
            later = (self.episodes - 1 - episode) * direct_return(cell)
            value = (return_once_found(cell, step) + later + STEP_REWARD * (distance - 1)  # the goal is here
                     + STEP_REWARD * distance * (remaining - 1)  # for the other goals: searching
                     + self._continue(episode, step, cell, unsearched & ~bit))
            if value > best[0]:
                best = (value, cell, distance)
        self.memo[key] = best
        return best

    def _continue(self, episode: int, t: int, pos, unsearched: int) -> float:
        if t < H:
            return self.value(episode, t, pos, unsearched)
        if episode + 1 < self.search_episodes:
            return self.value(episode + 1, 0, START, unsearched)
        left = self.episodes - 1 - episode  # episodes after the search
        cells = [c for c in GOAL_CELLS if unsearched & _CELL_BIT[c]]
        if self.leftover_known:
            return left * sum(direct_return(c) for c in cells)
        return left * STEP_REWARD * H * len(cells)

    def _idle_value(self, episode: int, t: int, unsearched: int, remaining: int) -> float:
        return STEP_REWARD * (H - t) * remaining + self._continue(episode, H, START, unsearched)

    @staticmethod
    def _next_cells(pos, unsearched: int, budget: int):
        """Unsearched cells reachable within ``budget`` steps over searched cells, with distances."""
        frontier, seen, found = [pos], {pos}, []
        for distance in range(1, budget + 1):
            following = []
            for p in frontier:
                for n in NEIGHBOURS[p]:
                    if n in seen:
                        continue
                    seen.add(n)
                    if unsearched & _CELL_BIT.get(n, 0):
                        found.append((n, distance))
                    else:
                        following.append(n)
            frontier = following
        return found

    def plan(self) -> list[list[tuple[int, int]]]:
        """The optimal search plan: the cells searched in each episode, in order, with their steps."""
        unsearched = (1 << len(GOAL_CELLS)) - 1
        plan = []
        for episode in range(self.search_episodes):
            pos, t, searched = START, 0, []
            while unsearched:
                _, cell, distance = self._best(episode, t, pos, unsearched)
                if cell is None:
                    break
                t += distance
                searched.append((cell, t))
                pos, unsearched = cell, unsearched & ~_CELL_BIT[cell]
                if t == H:
                    break
            plan.append(searched)
        return plan


def episode_returns_of_plan(plan, episodes: int) -> np.ndarray:
    """[goals, episodes] returns of following ``plan`` for each goal (then exploiting)."""
    searched_at = {cell: (episode, step) for episode, cells in enumerate(plan) for cell, step in cells}
    returns = np.zeros((len(GOAL_CELLS), episodes))
    for g, goal in enumerate(GOAL_CELLS):
        found_episode, step = searched_at.get(goal, (episodes, 0))
        for episode in range(episodes):
            if episode < found_episode:
                returns[g, episode] = STEP_REWARD * H
            elif episode == found_episode:
                returns[g, episode] = STEP_REWARD * (step - 1) + return_once_found(goal, step)
            else:
                returns[g, episode] = direct_return(goal)
    return returns


def bayes_optimal_returns(episodes: int = 4, search_episodes: int = 2) -> tuple[float, np.ndarray, float]:
    """(expected return over ``episodes``, per episode, upper bound) of the best plan that
    searches in the first ``search_episodes``; it is the Bayes-optimal value when it meets the
    upper bound (no plan can then gain by searching longer)."""
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10 * H * episodes))
    search = min(search_episodes, episodes)
    everything = (1 << len(GOAL_CELLS)) - 1
    planner = BayesOptimalPlanner(episodes, search)
    total = planner.value(0, 0, START, everything) / len(GOAL_CELLS)
    upper = BayesOptimalPlanner(episodes, search, leftover_known=True).value(0, 0, START, everything) / len(GOAL_CELLS)
    per_episode = episode_returns_of_plan(planner.plan(), episodes).mean(0)
    assert np.isclose(per_episode.sum(), total), "the replayed plan must reach the programme's value"
    return total, per_episode, upper


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.gridworld_bayes_optimal",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--search-episodes", type=int, default=2,
                        help="episodes the plan may search in (more is exact but slow)")
    args = parser.parse_args(argv)
    total, per_episode, upper = bayes_optimal_returns(args.episodes, args.search_episodes)
    exact = "exact" if np.isclose(total, upper) else f"upper bound {upper:.4f}"
    print(f"Gridworld Bayes-optimal expected return over {args.episodes} episode(s): {total:.4f} ({exact})")
    for k, value in enumerate(per_episode):
        print(f"  episode {k + 1}: {value:.4f}")


if __name__ == "__main__":
    main()
