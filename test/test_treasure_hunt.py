"""Treasure Hunt (thesis section 7.4.2): its rules and its three partners, step by step."""
from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.registry import make_env
from sim_bridge.treasure_hunt import BANKS, BLUE, COLLISION, PICK_UP, RED, RIGHT_BANK, WRONG_BANK, TreasureHunt

NOOP, LEFT, RIGHT, UP, DOWN = range(5)
RED_PARTNER, BLUE_PARTNER, ALTERNATING = range(3)


def game(partner: int, agent_cell=(0, 0), partner_cell=(9, 0), red=(6, 0), blue=(9, 4), seed=0):
    """A game against ``partner`` with the agents and the coins where a test needs them."""
    env = TreasureHunt()
    env.set_task([partner])
    env.reset(seed=seed)
    env._cells, env._coins = [agent_cell, partner_cell], [red, blue]
    return env


def observed(env) -> dict[str, float]:
    return dict(zip(env.observation_spec.names, env._observation()))


def manhattan(a, b) -> int:
    return abs(a[0] - b[0]) + abs(a[1] - b[1])


def test_the_registry_makes_it_and_it_starts_as_documented():
    env = make_env("TreasureHunt")
    env.set_task([ALTERNATING])
    obs, _ = env.reset(seed=3)
    values = observed(env)
    assert obs.shape == env.observation_space.shape and np.all((0 <= obs) & (obs <= 1))
    assert (values["agent_x"], values["agent_y"], values["partner_x"], values["partner_y"]) == (0, 0, 1, 0)
    assert values["agent_carries_nothing"] == values["partner_carries_nothing"] == 1 and values["time"] == 0
    assert values["red_coin_0_on_grid"] == values["blue_coin_0_on_grid"] == 1
    assert len(set(env._coins)) == 2 and not set(env._coins) & {*BANKS, (0, 0), (9, 0)}
    assert env.other_agent_actions == 5
    with pytest.raises(ValueError, match=r"0 \(red\), 1 \(blue\) or 2"):
        env.set_task([3])
    with pytest.raises(ValueError, match="action must be 0-4"):
        env.step(5)


def test_picking_up_and_banking_at_the_right_and_the_wrong_bank():
    env = game(BLUE_PARTNER, agent_cell=(0, 7), red=(0, 8))
    _, reward, *_ = env.step(UP)  # onto the red coin
    assert reward == pytest.approx(PICK_UP) and env._carrying[0] == RED and env._coins[RED] is None
    values = observed(env)
    assert values["agent_carries_red"] == 1 and values["red_coin_0_on_grid"] == 0
    assert (values["red_coin_0_x"], values["red_coin_0_y"]) == (0, 8 / 9)  # in the agent's hands
    _, reward, *_ = env.step(UP)  # onto the red bank: the coin comes back at a free cell
    assert reward == pytest.approx(RIGHT_BANK) and env._carrying[0] == -1
    assert env._coins[RED] is not None and env._coins[RED] not in {*BANKS, *env._cells, env._coins[BLUE]}
    # A blue coin banked at the red bank costs 1.
    env = game(RED_PARTNER, agent_cell=(1, 9), blue=None)
    env._carrying[0] = BLUE
    _, reward, *_ = env.step(LEFT)
    assert reward == pytest.approx(WRONG_BANK) and env._coins[BLUE] is not None


def test_walls_and_the_other_agent_block_moves_and_collisions_cost():
    env = game(RED_PARTNER)
    _, reward, _, _, info = env.step(LEFT)  # into the wall; the partner heads for the red coin
    assert env._cells == [(0, 0), (8, 0)] and info["other_action"] == LEFT and reward == 0
    # Into the cell the partner is leaving: blocked all the same, a collision.
    env = game(BLUE_PARTNER, agent_cell=(8, 0))
    _, reward, _, _, info = env.step(RIGHT)
    assert info["other_action"] == UP and env._cells == [(8, 0), (9, 1)] and reward == pytest.approx(COLLISION)
    # Both into one free cell: both stay.
    env = game(BLUE_PARTNER, agent_cell=(7, 0), blue=(2, 0), red=(0, 5))
    _, reward, _, _, info = env.step(RIGHT)
    assert info["other_action"] == LEFT and env._cells == [(7, 0), (9, 0)] and reward == pytest.approx(COLLISION)
    # Swapping cells: both blocked.
    env = game(BLUE_PARTNER, agent_cell=(8, 0), blue=(2, 0), red=(0, 5))
    _, reward, *_ = env.step(RIGHT)
    assert env._cells == [(8, 0), (9, 0)] and reward == pytest.approx(COLLISION)


def test_a_partner_takes_its_colour_to_its_bank_and_waits_while_the_agent_holds_it():
    for partner, colour, first in ((RED_PARTNER, RED, LEFT), (BLUE_PARTNER, BLUE, UP), (ALTERNATING, RED, LEFT)):
        env = game(partner)
        coin = env._coins[colour]
        steps = manhattan((9, 0), coin)
        rewards, moves = [], []
        for _ in range(steps):
            _, reward, _, _, info = env.step(NOOP)
            rewards.append(reward)
            moves.append(info["other_action"])
        assert moves[0] == first and env._cells[1] == coin and env._carrying[1] == colour
        assert rewards[-1] == pytest.approx(PICK_UP)
        bank = BANKS[colour]
        for _ in range(manhattan(coin, bank)):  # every step one closer: straight to the bank
            before = manhattan(env._cells[1], bank)
            _, reward, *_ = env.step(NOOP)
            assert manhattan(env._cells[1], bank) == before - 1
        assert env._cells[1] == bank and reward == pytest.approx(RIGHT_BANK) and env._carrying[1] == -1
    # With the coin it wants in the agent's hands, it waits.
    env = game(RED_PARTNER, red=None)
    env._carrying[0] = RED
    *_, info = env.step(NOOP)
    assert info["other_action"] == NOOP and env._cells[1] == (9, 0)


def test_a_partner_that_walks_over_the_other_colour_banks_that_coin_at_its_bank():
    env = game(RED_PARTNER, red=(9, 5), blue=(9, 2))  # blue lies on the way to red
    for _ in range(2):
        env.step(NOOP)
    assert env._carrying[1] == BLUE
    assert env.partner_move("red") == UP  # to the blue bank at (9, 9), not on to the red coin's cell ...
    env._coins[RED] = (5, 2)
    assert env.partner_move("red") == UP  # ... wherever the red coin lies


def test_the_alternating_partner_turns_to_blue_once_it_has_banked_red():
    env = game(ALTERNATING, partner_cell=(1, 9), red=None, blue=(4, 9))
    env._carrying[1] = RED
    _, reward, _, _, info = env.step(NOOP)  # onto the red bank
    assert info["other_action"] == LEFT and reward == pytest.approx(RIGHT_BANK)
    assert env._wanted == {"red": RED, "blue": BLUE, "alternating": BLUE}
    assert env.partner_move("alternating") == RIGHT  # to the blue coin at (4, 9)


@pytest.mark.parametrize("partner", [RED_PARTNER, BLUE_PARTNER, ALTERNATING])
def test_the_exact_belief_keeps_the_types_that_would_have_moved_as_the_partner_did(partner):
    env = game(partner)
    assert env.exact_belief() == pytest.approx([1 / 3] * 3)
    env.step(NOOP)  # blue goes up, red and alternating left (both want red at first)
    first = [0, 1, 0] if partner == BLUE_PARTNER else [0.5, 0, 0.5]
    assert env.exact_belief() == pytest.approx(first)
    for _ in range(60):  # once red is banked, alternating goes for blue
        env.step(NOOP)
    assert env.exact_belief() == pytest.approx(np.eye(3)[partner])
