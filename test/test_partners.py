"""The partners a partner node plays move exactly as the envs' built-in partners of their type."""
from __future__ import annotations

import numpy as np
import pytest

from fastadapt_ros.wire_format import Transition
from sim_bridge.bamdp import MultiEpisodeEnv
from sim_bridge.partners import PartnerFollower, make_partner
from sim_bridge.registry import make_env


def transition(step, obs, episode_start=False, stream=1):
    return Transition(step, 0, 0, 0, 0.0, False, False, episode_start, episode_start, obs, stream)


@pytest.mark.parametrize("env_id,strategy,task", [
    ("GameOfChicken", "t4t-1", 1), ("GameOfChicken", "t4t-2", 2), ("GameOfChicken", "t4t-3", 3),
    ("TreasureHunt", "red", 0), ("TreasureHunt", "blue", 1), ("TreasureHunt", "alternating", 2)])
def test_a_partner_from_its_own_view_moves_as_the_built_in_one(env_id, strategy, task):
    built_in, external = (MultiEpisodeEnv(make_env(env_id), 2, seed=5, fixed_task=[task]) for _ in range(2))
    follower = PartnerFollower(make_partner(env_id, strategy))
    rng = np.random.default_rng(0)
    step = 0
    for episode in range(2):  # the second episode restarts the partner
        a, b = built_in.start_task() if episode == 0 else built_in.next_episode(), \
            external.start_task() if episode == 0 else external.next_episode()
        partner_obs, start = external.env.other_observation(), True
        while not a.done:
            move = follower.answer(transition(step, partner_obs, start))
            assert follower.answer(transition(step, partner_obs, start)) == move  # a re-sent step: the same
            action = int(rng.integers(built_in.env.action_spec.n))
            a, b = built_in.step(action), external.step(action, move)
            assert b.info["other_action"] == a.info["other_action"] == move
            np.testing.assert_array_equal(a.obs, b.obs)
            assert a.reward == b.reward
            partner_obs, start, step = external.env.other_observation(), False, step + 1


def test_an_unknown_strategy_or_env_is_named_with_the_choices():
    with pytest.raises(ValueError, match="choose one of t4t-1, t4t-2, t4t-3"):
        make_partner("GameOfChicken", "red")
    with pytest.raises(ValueError, match="Gridworld has no other agent; partners play in GameOfChicken, TreasureHunt"):
        make_partner("Gridworld", "t4t-1")


def test_an_external_move_outside_the_other_agents_moves_is_refused():
    env = make_env("GameOfChicken")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="other agent moves 0-1, got 2"):
        env.step(0, 2)


def test_the_follower_keeps_to_one_stream_in_order_and_joins_only_at_an_episode_start():
    follower = PartnerFollower(make_partner("GameOfChicken", "t4t-1"))
    swerved = np.array([0, 1, 1, 0, 1 / 13])  # its own straight, the other's swerve, after round 1
    with pytest.raises(ValueError, match="mid-episode: waiting for an episode start"):
        follower.answer(transition(5, swerved, stream=1))
    follower.answer(transition(0, np.zeros(5), episode_start=True, stream=1))
    assert follower.answer(transition(1, swerved, stream=1)) == 0  # T4T-1 swerves after one swerve
    with pytest.raises(ValueError, match="out of order"):
        follower.answer(transition(3, swerved, stream=1))
    with pytest.raises(ValueError, match="mid-episode, while following stream 1"):
        follower.answer(transition(2, swerved, stream=2))
    assert follower.answer(transition(1, swerved, stream=1)) == 0  # a re-send: the same move
    # A new sim's episode start takes over, from a fresh memory.
    assert follower.answer(transition(0, np.zeros(5), episode_start=True, stream=2)) == 1
