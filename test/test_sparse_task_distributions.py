"""HyperX's sparse task distributions (thesis appendix D.3): rewards and observations by the spec."""
from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.multi_stage_gridworld import FLOOR, TASKS, MultiStageGridworld
from sim_bridge.registry import make_env
from sim_bridge.treasure_mountain import TreasureMountain, treasure_mountain_reward

UP, RIGHT, DOWN, LEFT, STAY = 1, 2, 3, 4, 0


@pytest.mark.parametrize("position,treasure,expected", [
    ((0.6, 0.75), (0.6, 0.8), 10.0),  # within 0.1 of the treasure
    ((0.0, 0.0), (1.0, 0.0), -5.5),  # the mountain top: the climb's worst penalty
    ((0.4, 0.0), (1.0, 0.0), -5.1),  # on the mountain, radius 0.4
    ((0.0, -1.0), (1.0, 0.0), -5.0),  # on the circle, no treasure: the time penalty
    ((1.3, 0.0), (0.0, 1.0), -5.3),  # outside the circle: more the further out
])
def test_treasure_mountain_rewards(position, treasure, expected):
    assert treasure_mountain_reward(np.array(position), np.array(treasure)) == pytest.approx(expected)


def test_treasure_mountain_start_moves_walls_and_the_hint_on_the_top():
    env = TreasureMountain()
    env.set_task([0.0, 1.0])
    obs, _ = env.reset(seed=0)
    assert obs.tolist() == [0.0, -1.0, 0.0, 0.0] and env.horizon == 100 and env.default_episodes_per_task == 1
    for _ in range(8):
        obs, reward, *_ = env.step([0.0, 0.5])  # clipped to 0.1 per step
    assert obs[:2] == pytest.approx([0.0, -0.2], abs=1e-6) and obs[2:].tolist() == [0.0, 0.0]
    assert reward == pytest.approx(-5.5 + 0.2)
    obs, *_ = env.step([0.0, 0.1])
    obs, *_ = env.step([0.0, 0.1])
    assert obs[:2] == pytest.approx([0.0, 0.0], abs=1e-6) and obs[2:].tolist() == [0.0, 1.0]  # the hint
    for _ in range(10):
        obs, reward, *_ = env.step([0.0, 0.1])
    assert obs[:2] == pytest.approx([0.0, 1.0]) and obs[2:].tolist() == [0.0, 0.0] and reward == 10.0
    for _ in range(20):
        obs, *_ = env.step([0.1, 0.1])
    assert obs[:2].tolist() == [1.5, 1.5]  # the walls


def test_treasure_mountain_tasks_lie_on_the_circle():
    env = TreasureMountain()
    rng = np.random.default_rng(0)
    treasures = np.array([env.sample_task(rng) for _ in range(2000)])
    assert np.linalg.norm(treasures, axis=1) == pytest.approx(np.ones(2000))
    assert np.mean(treasures[:, 1] > 0) == pytest.approx(0.5, abs=0.04)  # the whole circle
    with pytest.raises(ValueError):
        env.set_task([0.5, 0.0])


def test_multi_stage_gridworld_layout_and_tasks():
    assert len(FLOOR) == 3 * 9 + 2 * 3
    assert len(TASKS) == 48
    for task in TASKS:
        g1, g2, g3 = (task[i:i + 2] for i in (0, 2, 4))
        assert 6 <= g1[0] <= 8 and 6 <= g3[0] <= 8 and g3 != g1  # the middle room
        assert (g2[0] <= 2) == (g1[0] == 6) and (g2[0] >= 12) == (g1[0] == 8)  # G1's side
        assert all(c in ((6, 0), (6, 2), (8, 0), (8, 2), (0, 0), (0, 2), (2, 0), (2, 2),
                         (12, 0), (12, 2), (14, 0), (14, 2)) for c in (g1, g2, g3))
    env = MultiStageGridworld()
    obs, _ = env.reset(seed=0)
    assert obs.tolist() == [7.0, 1.0] and env.horizon == 50
    for action in (UP, UP):  # the room's top wall
        obs, *_ = env.step(action)
    assert obs.tolist() == [7.0, 2.0]
    for action in (LEFT, LEFT):  # the room's left wall off the corridor row
        obs, *_ = env.step(action)
    assert obs.tolist() == [6.0, 2.0]


def walk(env, actions):
    return [env.step(a)[:2] for a in actions]


def test_multi_stage_goals_pay_only_in_order_and_keep_paying():
    env = MultiStageGridworld()
    env.set_task([6, 0, 0, 2, 8, 2])  # G1 bottom-left of the middle room, G2 in the left room
    env.reset(seed=0)
    # To G2 first: locked, so the step reward.
    steps = walk(env, [LEFT] * 7 + [UP])
    assert steps[-1][0].tolist() == [0.0, 2.0] and steps[-1][1] == pytest.approx(-0.1)
    assert env.goals_reached == 0
    # Back to G1: it pays and stays paying; G2 is open from now on.
    steps = walk(env, [DOWN] + [RIGHT] * 6 + [DOWN, STAY])
    assert steps[-3][0].tolist() == [6.0, 1.0] and [r for _, r in steps[-2:]] == [1.0, 1.0]
    assert env.goals_reached == 1
    # G3 before G2: locked.
    steps = walk(env, [RIGHT, RIGHT, UP, UP])
    assert steps[-1][0].tolist() == [8.0, 2.0] and steps[-1][1] == pytest.approx(-0.1)
    steps = walk(env, [DOWN] + [LEFT] * 8 + [UP])
    assert steps[-1][0].tolist() == [0.0, 2.0] and steps[-1][1] == 10.0 and env.goals_reached == 2
    steps = walk(env, [DOWN] + [RIGHT] * 8 + [UP, STAY])
    assert steps[-2][0].tolist() == [8.0, 2.0] and [r for _, r in steps[-2:]] == [100.0, 100.0]
    obs, _ = env.reset()
    assert env.goals_reached == 0 and obs.tolist() == [7.0, 1.0]  # a new episode locks them again


def test_sparse_half_cheetah_dir_pays_only_outside_the_interval():
    env = make_env("SparseHalfCheetahDir")
    assert env.default_episodes_per_task == 1 and env.horizon == 200
    env.set_task([1.0])
    assert env.task_reward(2.0, 4.9) == 0.0 and env.task_reward(2.0, 5.1) == 2.0
    env.set_task([-1.0])
    assert env.task_reward(-3.0, -7.0) == 3.0 and env.task_reward(-3.0, -4.0) == 0.0
    env.reset(seed=0)
    for a in np.random.default_rng(0).uniform(-1, 1, size=(20, 6)):
        _, reward, _, _, info = env.step(a)
        assert abs(info["x_position"]) <= 5.0 and reward == pytest.approx(-0.05 * np.sum(a**2))


@pytest.mark.parametrize("direction,posterior", [(1.0, [0.0, 1.0]), (-1.0, [1.0, 0.0])])
def test_sparse_half_cheetah_dirs_exact_belief_is_the_prior_until_a_dense_reward(direction, posterior):
    env = make_env("SparseHalfCheetahDir")
    env.set_task([direction])
    env.reset(seed=0)
    for a in np.random.default_rng(0).uniform(-1, 1, size=(10, 6)):
        env.step(a)
        assert env.exact_belief().tolist() == [0.5, 0.5]
    env.data.qpos[0] = 5.5 * direction  # carried beyond the sparse interval: the next reward tells
    env.step(np.zeros(6))
    assert env.exact_belief().tolist() == posterior
    env.data.qpos[0] = 0.0
    env.step(np.zeros(6))
    assert env.exact_belief().tolist() == posterior  # what was learned stays learned in the task
    env.set_task([direction])
    assert env.exact_belief().tolist() == [0.5, 0.5]  # a new task starts from the prior
    with pytest.raises(NotImplementedError):
        make_env("HalfCheetahDir").exact_belief()


def test_sparse_ant_goal_pays_only_near_the_goal():
    env = make_env("SparseAntGoal")
    env.set_task([1.0, 1.0])
    assert env.task_reward(None, np.array([1.0, 1.5])) == pytest.approx(0.5)
    assert env.task_reward(None, np.array([1.0, 2.5])) == -1.0
    env.reset(seed=2)
    for a in np.random.default_rng(0).uniform(-1, 1, size=(10, 8)):
        _, reward, *_ = env.step(a)
        xy = env.data.body("torso").xpos[:2]
        costs = 0.5 * np.sum(a**2) + 5e-4 * np.sum(np.clip(env.data.cfrc_ext[1:], -1, 1) ** 2)
        distance = np.linalg.norm(xy - [1.0, 1.0])
        assert reward == pytest.approx((1 - distance if distance <= 1 else -1.0) - costs)
    assert "qpos/root/x" in env.observation_spec.names
