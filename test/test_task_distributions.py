"""Reward functions, task samplers and the BAMDP wrapper against the thesis's specs."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from sim_bridge import gridworld
from sim_bridge.bamdp import MultiEpisodeEnv
from sim_bridge.registry import ENV_IDS, make_env
from training.vec_env import VecBAMDP

MUJOCO = ("HalfCheetahDir", "HalfCheetahVel", "AntDir", "AntGoal", "HumanoidDir", "WalkerRandParams")


@pytest.fixture(scope="module")
def envs():
    return {env_id: make_env(env_id) for env_id in ENV_IDS}


def tasks(env, seed, n=30):
    rng = np.random.default_rng(seed)
    return np.array([env.sample_task(rng) for _ in range(n)])


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_sampling_is_seeded_and_valid(envs, env_id):
    env = envs[env_id]
    assert env.env_id == env_id
    a, b = tasks(env, 0), tasks(env, 1)
    assert np.array_equal(a, tasks(env, 0))
    assert not np.array_equal(a, b)
    for task in a:
        env.set_task(task)
        assert np.array_equal(env.get_task(), task)
    assert a.shape[1] == len(env.task_names)


@pytest.mark.parametrize("env_id,bad", [
    ("Gridworld", [0, 0]), ("Gridworld", [1, 1]), ("Gridworld", [5, 2]), ("Gridworld", [2.5, 3]),
    ("SparsePointRobot", [0, -1]), ("SparsePointRobot", [0.5, 0.5]), ("Navigation2D", [0.2, -0.6]),
    ("HalfCheetahDir", [0.5]), ("HalfCheetahVel", [2.5]), ("HalfCheetahVel", [-0.1]),
    ("AntDir", [0.0]), ("AntGoal", [3.0, 0.5]), ("AntGoal", [1.0]), ("HalfCheetahDir", [float("nan")]),
    ("TreasureMountain", [0.0, 0.5]), ("MultiStageGridworld", [8, 0, 0, 2, 6, 0]),
    ("MultiStageGridworld", [6, 0, 0, 2, 6, 0]), ("SparseAntGoal", [0.0, 3.5]), ("SparseHalfCheetahDir", [2.0]),
])
def test_tasks_outside_the_support_are_refused(envs, env_id, bad):
    env = envs[env_id]
    with pytest.raises(ValueError):
        env.set_task(bad)
    if len(bad) != len(env.task_names) or not np.all(np.isfinite(bad)):
        with pytest.raises(ValueError):  # not a task at all
            env.set_task(bad, check_support=False)
    else:  # outside the training distribution, on request
        env.set_task(bad, check_support=False)
        assert env.get_task().tolist() == list(bad)


def test_gridworld_goal_support_is_the_21_cells_away_from_the_start(envs):
    env = envs["Gridworld"]
    goals = {tuple(int(v) for v in t) for t in tasks(env, 0, n=2000)}
    expected = {(x, y) for x in range(5) for y in range(5)} - {(0, 0), (1, 0), (0, 1), (1, 1)}
    assert goals == expected and len(goals) == 21


def test_gridworld_moves_and_rewards(envs):
    env = envs["Gridworld"]
    env.set_task([2, 0])
    obs, _ = env.reset()
    assert obs.tolist() == [0, 0]
    names = gridworld.ACTION_NAMES
    assert names == ("stay", "up", "right", "down", "left")
    obs, r, *_ = env.step(names.index("left"))  # into the wall: stays
    assert obs.tolist() == [0, 0] and r == pytest.approx(-0.1)
    obs, r, *_ = env.step(names.index("up"))
    assert obs.tolist() == [0, 1] and r == pytest.approx(-0.1)
    env.step(names.index("down"))
    env.step(names.index("right"))
    obs, r, *_ = env.step(names.index("right"))
    assert obs.tolist() == [2, 0] and r == 1.0
    obs, r, *_ = env.step(names.index("stay"))  # the goal pays again while the agent stays
    assert r == 1.0


def test_point_robot_sparse_reward_and_goal_support(envs):
    env = envs["SparsePointRobot"]
    goals = tasks(env, 3, n=500)
    assert np.allclose(np.linalg.norm(goals, axis=1), 1.0) and np.all(goals[:, 1] >= 0)
    assert goals[:, 0].min() < -0.9 and goals[:, 0].max() > 0.9  # the whole semicircle
    env.set_task([0.0, 1.0])
    obs, _ = env.reset()
    assert obs.tolist() == [0, 0]
    obs, r, *_ = env.step([0.5, 0.5])  # clipped to 0.1 per axis
    assert obs == pytest.approx([0.1, 0.1]) and r == 0.0
    for _ in range(8):
        obs, r, *_ = env.step([-0.0125, 0.1])
    assert obs == pytest.approx([0.0, 0.9])
    assert r == pytest.approx(1.0 - 0.1)  # within radius 0.2: 1 - distance
    obs, r, *_ = env.step([0.0, -0.09])
    assert r == pytest.approx(1.0 - 0.19)
    obs, r, *_ = env.step([0.0, -0.02])
    assert r == 0.0  # distance 0.21 > 0.2


def run_actions(env, task, actions, seed=5):
    env.set_task(task)
    env.reset(seed=seed)
    return [env.step(a) for a in actions]


def test_navigation_2d_dense_reward_and_goal_square(envs):
    env = envs["Navigation2D"]
    goals = tasks(env, 3, n=2000)
    assert np.all(np.abs(goals) <= 0.5) and goals.min() < -0.49 and goals.max() > 0.49
    assert abs(goals.mean()) < 0.02  # uniform over the square
    env.set_task([0.3, -0.4])
    obs, _ = env.reset()
    assert obs.tolist() == [0, 0]
    obs, r, terminated, truncated, _ = env.step([0.5, -0.05])  # clipped to 0.1 per axis
    assert obs == pytest.approx([0.1, -0.05]) and r == pytest.approx(-np.hypot(0.2, 0.35))
    for _ in range(3):
        obs, r, terminated, truncated, _ = env.step([0.1, -0.2])
    assert obs == pytest.approx([0.4, -0.35]) and r == pytest.approx(-np.hypot(0.1, 0.05))
    assert not terminated and not truncated  # every episode runs its 100 steps


@pytest.mark.parametrize("env_id", ["HalfCheetahDir", "HalfCheetahVel"])
def test_half_cheetah_rewards(envs, env_id):
    env = envs[env_id]
    actions = np.random.default_rng(0).uniform(-1, 1, size=(20, 6))
    task = [-1.0] if env_id == "HalfCheetahDir" else [1.3]
    x_before = None
    env.set_task(task)
    env.reset(seed=5)
    for a in actions:
        x_before = env.data.qpos[0]
        obs, reward, terminated, truncated, info = env.step(a)
        velocity = (env.data.qpos[0] - x_before) / env.dt
        ctrl = 0.05 * np.sum(a**2)
        expected = -velocity - ctrl if env_id == "HalfCheetahDir" else -abs(velocity - 1.3) - ctrl
        assert reward == pytest.approx(expected)
        assert not terminated and not truncated
        assert obs.shape == (20,) and obs[17] == pytest.approx(env.data.body("torso").xpos[0])
    assert env.observation_spec.names[17] == "torso/x"


def test_cheetah_directions_mirror_the_forward_reward(envs):
    env = envs["HalfCheetahDir"]
    actions = np.random.default_rng(1).uniform(-1, 1, size=(10, 6))
    forward = run_actions(env, [1.0], actions)
    backward = run_actions(env, [-1.0], actions)
    for (_, rf, *_), (_, rb, *_), a in zip(forward, backward, actions):
        assert rf + rb == pytest.approx(-2 * 0.05 * np.sum(a**2))


@pytest.mark.parametrize("env_id", ["AntDir", "AntGoal"])
def test_ant_rewards(envs, env_id):
    env = envs[env_id]
    task = [1.0] if env_id == "AntDir" else [1.0, -2.0]
    env.set_task(task)
    env.reset(seed=2)
    for a in np.random.default_rng(0).uniform(-1, 1, size=(10, 8)):
        xy_before = env.data.body("torso").xpos[:2].copy()
        obs, reward, terminated, _, _ = env.step(a)
        xy = env.data.body("torso").xpos[:2]
        costs = 0.5 * np.sum(a**2) + 5e-4 * np.sum(np.clip(env.data.cfrc_ext[1:], -1, 1) ** 2)
        task_term = ((xy[0] - xy_before[0]) / env.dt + 1.0) if env_id == "AntDir" else -np.abs(xy - task).sum()
        assert reward == pytest.approx(task_term - costs)
        assert not terminated
    assert obs.shape == (env.observation_spec.size,)
    assert ("qpos/root/x" in env.observation_spec.names) == (env_id == "AntGoal")


def test_ant_goal_is_uniform_over_the_disc(envs):
    goals = tasks(envs["AntGoal"], 0, n=8000)
    radii = np.linalg.norm(goals, axis=1)
    assert radii.max() <= 3.0
    assert np.mean(radii < 1.5) == pytest.approx(0.25, abs=0.02)  # area fraction (1.5 / 3)^2
    assert np.mean(goals[:, 0] > 0) == pytest.approx(0.5, abs=0.03)


@pytest.mark.parametrize("env_id", MUJOCO)
def test_mujoco_joint_states_are_every_joint_but_a_free_one_read_by_name(envs, env_id):
    import mujoco

    env = envs[env_id]
    env.reset(seed=3)
    for _ in range(5):
        env.step(env.action_space.sample())
    names, positions, velocities = env.joint_state()
    model, data = env.model, env.data
    free = [model.joint(j).name for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    assert names == [model.joint(j).name for j in range(model.njnt) if model.joint(j).name not in free]
    assert len(names) == len(positions) == len(velocities) > 0 and "root" not in names
    for name, position, velocity in zip(names, positions, velocities):
        assert position == data.joint(name).qpos[0] and velocity == data.joint(name).qvel[0]
    # Every actuated joint is reported: what a joint controller on the robot would command.
    actuated = {model.joint(int(model.actuator_trnid[a, 0])).name for a in range(model.nu)}
    assert actuated <= set(names)


def test_bamdp_keeps_the_task_across_k_episodes_and_resets_between(envs):
    env = envs["Gridworld"]
    bamdp = MultiEpisodeEnv(env, episodes_per_task=4, seed=11)
    seen_tasks = []
    result = bamdp.start_task()
    for task_index in range(6):
        assert result.new_task and result.episode_start and result.task_index == task_index
        task = bamdp.task.copy()
        seen_tasks.append(tuple(task))
        for episode in range(4):
            assert result.episode_start and result.episode == episode and result.t == 0
            assert result.obs.tolist() == [0, 0]  # reset to the start between episodes
            assert result.new_task == (episode == 0)
            for t in range(1, env.horizon + 1):
                result = bamdp.step(2)
                assert result.t == t and not result.episode_start
                assert result.truncated == (t == env.horizon)
                assert np.array_equal(bamdp.task, task)
            result = bamdp.next_episode()
    assert len(set(seen_tasks)) > 1


def test_bamdp_fixed_task_and_restart(envs):
    env = envs["HalfCheetahDir"]
    bamdp = MultiEpisodeEnv(env, episodes_per_task=2, seed=0, fixed_task=[-1.0])
    for _ in range(3):
        bamdp.start_task()
        assert bamdp.task.tolist() == [-1.0]
    bamdp.step(np.zeros(6))
    restarted = bamdp.restart_episode()
    assert restarted.episode_start and not restarted.new_task and restarted.episode == 0
    with pytest.raises(ValueError):
        MultiEpisodeEnv(env, episodes_per_task=2, fixed_task=[0.3])
    with pytest.raises(ValueError):
        MultiEpisodeEnv(env, episodes_per_task=0)


ARRAY_ENVS = ("Gridworld", "MultiStageGridworld", "TreasureMountain", "SparsePointRobot", "Navigation2D")


@pytest.mark.parametrize("env_id", ARRAY_ENVS)
def test_array_dynamics_step_the_batch_as_each_env_alone(env_id):
    """The trainer's batched step against one BAMDP after another, over tasks, episodes and
    (where the distribution has them) goals reached: the same observations, rewards, ends and infos."""
    n, k = 16, 2
    batch = VecBAMDP(env_id, n, k, seed=3)
    assert batch._dynamics is not None
    alone = [MultiEpisodeEnv(make_env(env_id), k, seed=3 * 10_000 + i) for i in range(n)]
    rng = np.random.default_rng(0)
    spec = batch.action_spec
    rewards_seen = set()
    for task in range(3):
        obs, new_task = batch.start_tasks()
        results = [env.start_task() for env in alone]
        for episode in range(k):
            if episode:
                obs, new_task = batch.next_episodes()
                results = [env.next_episode() for env in alone]
            assert np.array_equal(obs.numpy(), np.stack([r.obs for r in results]).astype(np.float32))
            assert new_task.tolist() == [r.new_task for r in results]
            for _ in range(batch.horizon):
                if spec.is_discrete:
                    actions = rng.integers(len(spec.names), size=n)
                else:  # towards the goal with noise, past the clipping bounds at times
                    heading = (batch.tasks() - obs[:, :2]).numpy()
                    heading /= np.linalg.norm(heading, axis=1, keepdims=True) + 1e-9
                    actions = (0.1 * heading + rng.uniform(-0.08, 0.08, size=(n, 2))).astype(np.float32)
                obs, rewards, done = batch.step(torch.as_tensor(actions))
                results = [env.step(a) for env, a in zip(alone, actions)]
                assert np.array_equal(obs.numpy(), np.stack([r.obs for r in results]).astype(np.float32))
                assert np.array_equal(rewards.numpy(), np.array([r.reward for r in results], dtype=np.float32))
                assert done == results[0].done and {r.done for r in results} == {done}
                assert batch.last_infos == [r.info for r in results]
                rewards_seen.update(np.unique(rewards.numpy()).tolist())
    assert len(rewards_seen) >= (2 if spec.is_discrete else 50)  # goals reached, not only steps


@pytest.mark.parametrize("env_id", ["HalfCheetahDir", "TreasureHunt"])
def test_environments_stepped_in_threads_step_as_in_one(env_id):
    one, two = (VecBAMDP(env_id, 5, 2, seed=1, threads=threads) for threads in (1, 2))
    assert two._pool is not None
    rng = np.random.default_rng(0)
    for batch in (one, two):
        batch.start_tasks()
    spec = one.action_spec
    for _ in range(2 * one.horizon):
        actions = torch.as_tensor(rng.integers(spec.n, size=5) if spec.is_discrete
                                  else rng.uniform(-1, 1, size=(5, len(spec.low))).astype(np.float32))
        (obs_1, rewards_1, done_1), (obs_2, rewards_2, done_2) = one.step(actions), two.step(actions)
        assert torch.equal(obs_1, obs_2) and torch.equal(rewards_1, rewards_2) and done_1 == done_2
        assert one.last_infos == two.last_infos
        if done_1:
            assert all(torch.equal(a, b) for a, b in zip(one.next_episodes(), two.next_episodes()))


def test_unknown_env_names_the_choices():
    with pytest.raises(ValueError, match="HalfCheetahDir"):
        make_env("HalfCheetahBackflip")
