"""The exact Bayes-optimal Gridworld reference, on horizons small enough for a test."""
from __future__ import annotations

import numpy as np
import pytest

from training.gridworld_bayes_optimal import (
    BayesOptimalPlanner, GOAL_CELLS, START, direct_return, episode_returns_of_plan,
)


def test_direct_return_walks_the_shortest_path_then_stays():
    assert direct_return((2, 0)) == pytest.approx(-0.1 + 14)  # 2 steps: one -0.1, then 14 x +1
    assert direct_return((4, 4)) == pytest.approx(-0.7 + 8)


def test_one_episode_value_and_its_plan():
    planner = BayesOptimalPlanner(1)
    value = planner.value(0, 0, START, (1 << len(GOAL_CELLS)) - 1) / len(GOAL_CELLS)
    assert value == pytest.approx(4.0)
    plan = planner.plan()
    searched = [cell for cell, _ in plan[0]]
    assert len(set(searched)) == len(searched) <= 15  # every searched cell is new
    steps = [step for _, step in plan[0]]
    assert steps == sorted(steps) and steps[-1] <= 15
    assert episode_returns_of_plan(plan, 1).mean() == pytest.approx(value)


def test_bounds_bracket_a_longer_search():
    everything = (1 << len(GOAL_CELLS)) - 1
    lower = BayesOptimalPlanner(2, search_episodes=1).value(0, 0, START, everything)
    upper = BayesOptimalPlanner(2, search_episodes=1, leftover_known=True).value(0, 0, START, everything)
    assert lower < upper
    # Any one-episode search followed by exploitation is a plan; its value is the lower bound.
    plan = BayesOptimalPlanner(2, search_episodes=1).plan()
    assert episode_returns_of_plan(plan + [[]], 2).sum(1).mean() == pytest.approx(lower / len(GOAL_CELLS))
    assert np.isfinite(upper)
