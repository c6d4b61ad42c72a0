"""The Game of Chicken (thesis 7.4.1): its rules, its tit-for-tat drivers, and the exact
Bayes-optimal return against a search over every history."""
from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.game_of_chicken import PARTNER_TYPES, STRAIGHT, SWERVE, GameOfChicken
from training import chicken_bayes_optimal
from training.chicken_bayes_optimal import bayes_optimal, play

S, G = SWERVE, STRAIGHT  # G: go straight


def moves_against(k, agent_moves):
    """The other driver's moves and the agent's payoffs when the agent plays ``agent_moves`` against T4T-k."""
    env = GameOfChicken()
    env.set_task([k], check_support=False)
    env.reset()
    others, payoffs = [], []
    for move in agent_moves:
        _, reward, terminated, truncated, info = env.step(move)
        assert not terminated and not truncated
        others.append(info["other_action"])
        payoffs.append(reward)
    return others, payoffs


def test_payoffs_follow_figure_7_2a():
    # T4T-0 always swerves: the agent's straight earns 8, its swerve 1. T4T-3 goes straight at first.
    assert moves_against(0, [G, S]) == ([S, S], [8.0, 1.0])
    assert moves_against(3, [G, S]) == ([G, G], [-1.0, 0.0])


@pytest.mark.parametrize("k, agent, other", [
    (1, [S, S, G, G, S, G], [G, S, S, G, G, S]),
    (2, [S, S, S, G, S, S, S], [G, G, S, S, G, G, S]),
    (3, [S, S, S, S, S, G, S], [G, G, G, S, S, S, G]),
    (2, [S, G, S, S, G], [G, G, G, G, S]),  # a straight starts the count again
])
def test_a_tit_for_tat_driver_swerves_once_the_agent_swerved_k_rounds_in_a_row(k, agent, other):
    assert moves_against(k, agent)[0] == other


def test_the_observation_holds_the_last_round_and_the_rounds_played():
    env = GameOfChicken()
    env.set_task([2])
    obs, _ = env.reset()
    assert obs.tolist() == [0, 0, 0, 0, 0]
    obs, *_ = env.step(S)
    assert obs.tolist() == pytest.approx([1, 0, 0, 1, 1 / 13])
    env.step(S)
    obs, *_ = env.step(G)  # T4T-2 swerves in round 3
    assert obs.tolist() == pytest.approx([0, 1, 1, 0, 3 / 13])
    assert env.observation_spec.names[2] == "other_swerved" and env.action_spec.names == ("swerve", "straight")
    obs, _ = env.reset()
    assert obs.tolist() == [0, 0, 0, 0, 0]  # a new game


def test_the_exact_belief_keeps_the_types_that_would_have_moved_as_the_other_did():
    env = GameOfChicken()
    env.set_task([2])
    env.reset()
    assert env.exact_belief() == pytest.approx([1 / 3] * 3)
    env.step(S)
    assert env.exact_belief() == pytest.approx([1 / 3] * 3)  # every type goes straight in round 1
    env.step(S)  # T4T-2 goes straight in round 2: not T4T-1
    assert env.exact_belief() == pytest.approx([0, 0.5, 0.5])
    env.step(S)  # and swerves in round 3: T4T-2
    assert env.exact_belief() == pytest.approx([0, 1, 0])


def test_tasks_are_the_three_types_and_other_types_only_on_request():
    env = GameOfChicken()
    assert env.finite_task_set(held_out=True).tolist() == [[1.0], [2.0], [3.0]]
    with pytest.raises(ValueError, match="T4T-1, -2 or -3"):
        env.set_task([4])
    env.set_task([4], check_support=False)  # an unseen type, to test generalisation
    assert env.get_task().tolist() == [4.0]
    for bad in ([1.5], [-1]):
        with pytest.raises(ValueError, match="whole number"):
            env.set_task(bad, check_support=False)
    env.reset()
    with pytest.raises(ValueError, match="action must be 0"):
        env.step(2)


def best_over_histories(rounds):
    """The Bayes-optimal return by brute force: the best move after every history of the agent's
    and the other's moves, each type's moves replayed in the environment, nothing summarised."""
    def value(agent_moves, other_moves):
        if len(agent_moves) == rounds:
            return 0.0
        consistent = [k for k in PARTNER_TYPES if moves_against(k, agent_moves)[0] == other_moves]
        totals = []
        for move in (S, G):
            total = 0.0
            for k in consistent:
                others, payoffs = moves_against(k, agent_moves + [move])
                total += (payoffs[-1] + value(agent_moves + [move], others)) / len(consistent)
            totals.append(total)
        return max(totals)

    return value([], [])


@pytest.mark.parametrize("rounds", [1, 2, 3, 4, 5, 6])
def test_the_bayes_optimal_program_equals_a_search_over_every_history(rounds):
    value, policy = bayes_optimal(rounds)
    assert value == pytest.approx(best_over_histories(rounds))
    # Its strategy, played in the environment, earns that value on average over the three types.
    returns = []
    for k in PARTNER_TYPES:
        moves, total = play(policy, k, rounds)
        assert sum(moves_against(k, moves)[1]) == pytest.approx(total)
        returns.append(total)
    assert np.mean(returns) == pytest.approx(value)


def test_over_13_rounds_the_bayes_optimal_agent_swerves_until_the_type_shows_then_exploits_it(capsys):
    value, policy = bayes_optimal()
    moves, total = play(policy, 2)
    # Swerve until T4T-2 swerves (round 3), then swerve twice and go straight, again and again.
    assert moves == [S, S, S, G, S, S, G, S, S, G, S, S, G] and total == 33.0
    chicken_bayes_optimal.main([])
    out = capsys.readouterr().out
    assert f"{value:.4f}" in out and "T4T-3" in out
