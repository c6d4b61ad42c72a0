"""Meta-World ML1 through the benchmark's own API: its goal sets, its episodes, its success flag."""
from __future__ import annotations

import json
import pickle

import metaworld
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from experiments.belief_probe import rollout_transitions
from experiments.ml1_reach.object_position_probe import objects_swapped
from experiments.ml1_reach.reach_miss_report import FINGERTIP_BELOW_HAND, x_sweep
from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
from fastadapt_ros.checkpoint import load_checkpoint
from sim_bridge.bamdp import MultiEpisodeEnv
from sim_bridge.meta_world import BENCHMARK_SEED, benchmark_goals, object_quaternion
from sim_bridge.registry import make_env
from training import evaluate

BENCHMARKS = {"ML1Reach": "reach-v3", "ML1Push": "push-v3", "ML1PickPlace": "pick-place-v3"}
#: The same tasks with the reward of Meta-World v1 (the thesis's), as the v3 environments compute it.
V1_REWARD = {"ML1ReachRewardV1": "reach-v3", "ML1PushRewardV1": "push-v3", "ML1PickPlaceRewardV1": "pick-place-v3",
             "ML1ReachRewardV1FreshGoals": "reach-v3", "ML1ReachRewardV1Horizon150": "reach-v3",
             "ML1ReachRewardV1Horizon150FixedObject": "reach-v3", "ML1PushRewardV1Horizon150FixedObject": "push-v3"}
#: Variants cut to the 150-step episodes of Meta-World v1 (the benchmark's are 500).
HORIZON_150 = {"ML1ReachRewardV1Horizon150": "reach-v3", "ML1ReachHorizon150FreshGoals": "reach-v3",
               "ML1ReachRewardV1Horizon150FixedObject": "reach-v3", "ML1PushRewardV1Horizon150FixedObject": "push-v3"}
#: Variants that hold the object at the environment's start position, as v1's ML1 did.
FIXED_OBJECT = {"ML1ReachRewardV1Horizon150FixedObject": "reach-v3", "ML1PushRewardV1Horizon150FixedObject": "push-v3"}


@pytest.fixture(scope="module")
def benchmarks():
    return {name: metaworld.ML1(name, seed=BENCHMARK_SEED) for name in BENCHMARKS.values()}


def goals(tasks) -> set[tuple]:
    # Meta-World's tasks are pickles it made in this process.
    return {tuple(pickle.loads(task.data)["rand_vec"]) for task in tasks}


def with_object_at(task, position):
    """A benchmark task with its object moved (its data is a pickle Meta-World made in this process)."""
    data = pickle.loads(task.data)
    data["rand_vec"] = np.concatenate((position, data["rand_vec"][3:]))
    return metaworld.Task(env_name=task.env_name, data=pickle.dumps(data))


def scripted_reach(bamdp, steps):
    """Start a task and move the hand straight to its goal: (rewards, successes) of each step."""
    result, rewards, successes = bamdp.start_task(), [], []
    goal = bamdp.task[3:]
    for _ in range(steps):
        action = np.append(np.clip(20 * (goal - result.obs[:3]), -1, 1), 0.0)
        result = bamdp.step(action)
        rewards.append(result.reward)
        successes.append(result.info["success"])
    return rewards, successes


@pytest.mark.parametrize("env_id", list(BENCHMARKS))
def test_training_samples_the_train_goals_and_evaluation_the_disjoint_test_goals(benchmarks, env_id):
    benchmark = benchmarks[BENCHMARKS[env_id]]
    train, test = goals(benchmark.train_tasks), goals(benchmark.test_tasks)
    assert len(train) == len(test) == 50 and not train & test
    env, rng = make_env(env_id), np.random.default_rng(0)
    sampled = {tuple(env.sample_task(rng)) for _ in range(300)}
    assert sampled <= train and len(sampled) > 40
    env.use_held_out_tasks()
    held_out = {tuple(env.sample_task(rng)) for _ in range(300)}
    assert held_out <= test and len(held_out) > 40
    with pytest.raises(ValueError, match="not one of the benchmark's"):
        env.set_task(np.mean(list(train), axis=0))


def test_the_object_quaternion_is_scipys_bit_for_bit():
    # Random rotations, and the ties between the trace and a diagonal entry (identity, half turns).
    matrices = [*Rotation.random(3000, random_state=0).as_matrix(), np.eye(3), np.diag([1.0, -1.0, -1.0]),
                np.diag([-1.0, 1.0, -1.0]), Rotation.from_euler("z", 120, degrees=True).as_matrix()]
    for m in matrices:
        np.testing.assert_array_equal(object_quaternion(m.reshape(-1)), Rotation.from_matrix(m).as_quat())
    # The observation names the components in that (scalar-last) order: the cube starts upright.
    env = make_env("ML1Push")
    obs, _ = env.reset(seed=0)
    names = env.observation_spec.names
    assert [obs[names.index(f"object/{q}")] for q in ("qx", "qy", "qz", "qw")] == pytest.approx([0, 0, 0, 1], abs=1e-3)


@pytest.mark.parametrize("env_id", list(BENCHMARKS) + list({**V1_REWARD, **HORIZON_150}))
def test_an_episode_is_the_benchmarks_own(benchmarks, env_id):
    """Same task, same actions: the same observations, dense rewards and success flags as the
    benchmark's own environment, for the whole episode (its 500 steps, or v1's 150 where cut)."""
    name = {**BENCHMARKS, **V1_REWARD, **HORIZON_150}[env_id]
    benchmark = benchmarks[name]
    task = benchmark.test_tasks[7]
    reference = benchmark.test_classes[name](reward_function_version="v1" if env_id in V1_REWARD else "v2")
    if env_id in FIXED_OBJECT:
        task = with_object_at(task, reference.init_config["obj_init_pos"])
    reference.set_task(task)
    ours = make_env(env_id)
    rand_vec = pickle.loads(task.data)["rand_vec"]
    ours.set_task(rand_vec)
    assert reference.max_path_length == 500 and ours.horizon == (150 if env_id in HORIZON_150 else 500)
    rng = np.random.default_rng(1)
    goal = rand_vec[3:]
    successes = 0
    for episode in range(2):  # and again after a reset
        expected, _ = reference.reset()
        obs, _ = ours.reset()
        np.testing.assert_array_equal(obs, expected)
        assert np.all(obs[-3:] == 0)  # the goal is hidden, as ML1 defines
        for t in range(ours.horizon):
            action = rng.uniform(-1, 1, 4).astype(np.float32)
            if t >= ours.horizon // 2:
                action[:3] = np.clip(20 * (goal - obs[:3]), -1, 1)
            expected, expected_reward, _, expected_truncated, expected_info = reference.step(action)
            obs, reward, terminated, truncated, info = ours.step(action)
            np.testing.assert_array_equal(obs, expected)
            assert reward == expected_reward and info == {**expected_info, "success": bool(expected_info["success"])}
            assert not terminated and truncated == (t == ours.horizon - 1) and expected_truncated == (t == 499)
            successes += info["success"]
    assert successes > 0 or "Push" in env_id or "PickPlace" in env_id  # reach's goal was reached


@pytest.mark.parametrize("env_id", list(HORIZON_150))
def test_a_bamdp_of_150_step_episodes_starts_its_second_after_150_steps_on_the_same_goal(env_id):
    bamdp = MultiEpisodeEnv(make_env(env_id), 2, seed=0)
    bamdp.start_task()
    task = bamdp.task
    for _ in range(150):
        result = bamdp.step(np.zeros(4))
    assert result.truncated and result.t == 150
    result = bamdp.next_episode()
    assert result.episode_start and not result.new_task and result.episode == 1
    np.testing.assert_array_equal(bamdp.task, task)


@pytest.mark.parametrize("env_id", list(FIXED_OBJECT))
def test_fixed_object_variants_keep_the_benchmarks_goals_and_start_every_object_in_one_place(benchmarks, env_id):
    env, rng = make_env(env_id), np.random.default_rng(0)
    benchmark = benchmarks[FIXED_OBJECT[env_id]]
    start = env._env.init_config["obj_init_pos"]
    for held_out, tasks in ((False, benchmark.train_tasks), (True, benchmark.test_tasks)):
        if held_out:
            env.use_held_out_tasks()
        sampled = np.array([env.sample_task(rng) for _ in range(200)])
        assert np.all(sampled[:, :3] == start)
        assert {tuple(t) for t in sampled[:, 3:]} <= {g[3:] for g in goals(tasks)}
        assert len({tuple(t) for t in sampled}) > 40
        env.set_task(sampled[0])
        obs, _ = env.reset()
        np.testing.assert_allclose(obs[4:6], start[:2], atol=1e-3)  # the object is where the task says
    with pytest.raises(ValueError, match="not one of the benchmark's"):
        env.set_task(np.array(next(iter(goals(benchmark.train_tasks)))))  # the benchmark's own object position


def test_the_object_probe_moves_each_object_to_another_goals_and_rolls_out_those_tasks(tmp_path):
    train, _ = make_env("ML1Reach").goal_sets()
    swapped = objects_swapped(train)
    np.testing.assert_array_equal(swapped[:, 3:], train[:, 3:])
    assert all(not np.array_equal(s[:3], t[:3]) and any(np.array_equal(s[:3], o) for o in train[:, :3])
               for s, t in zip(swapped, train))
    assert np.all(np.linalg.norm(swapped[:, :2] - swapped[:, 3:5], axis=1) >= 0.15)
    agent, _ = load_checkpoint(make_untrained_checkpoint("ML1Reach", tmp_path / "reach.safetensors", seed=0))
    rollout = evaluate.test_rollout(agent, "ML1Reach", 3, 1, seed=0, deterministic=True, train_tasks=True,
                                    fixed_tasks=swapped[:3])
    np.testing.assert_allclose(rollout.tasks, swapped[:3], rtol=1e-6)
    # Each BAMDP started with its own task's object where the swap put it.
    np.testing.assert_allclose(rollout.obs[0, :, 4:6], swapped[:3, :2], atol=1e-3)
    with pytest.raises(ValueError, match="2 fixed tasks for 3"):
        evaluate.test_rollout(agent, "ML1Reach", 3, 1, seed=0, deterministic=True, fixed_tasks=swapped[:2])


def test_sparse_reward_is_the_success_flag():
    rewards, successes = scripted_reach(MultiEpisodeEnv(make_env("SparseML1Reach"), 1, seed=3), 150)
    assert rewards == [float(s) for s in successes]
    assert 0 < sum(successes) < len(successes)  # reached after a while, then held


def test_a_goal_outside_the_benchmark_only_when_allowed_and_then_used():
    goal = np.array([0.0, 0.6, 0.02, 0.1, 0.8, 0.2])
    bamdp = MultiEpisodeEnv(make_env("SparseML1Reach"), 1, fixed_task=goal, outside_support=True)
    _, successes = scripted_reach(bamdp, 150)
    assert any(successes)
    with pytest.raises(ValueError):
        MultiEpisodeEnv(make_env("SparseML1Reach"), 1, fixed_task=goal)


@pytest.mark.parametrize("env_id", ["ML1ReachFreshGoals", "ML1PushFreshGoals", "ML1ReachRewardV1FreshGoals"])
def test_fresh_goal_variants_train_on_new_draws_of_the_benchmarks_distribution(benchmarks, env_id):
    env, rng = make_env(env_id), np.random.default_rng(0)
    benchmark = benchmarks[{**BENCHMARKS, **V1_REWARD}[env_id.replace("FreshGoals", "")]]
    train, test = goals(benchmark.train_tasks), goals(benchmark.test_tasks)
    space = env._env._random_reset_space
    # The rule the draws follow is the one the benchmark's own 100 goals were made by.
    for vec in map(np.array, train | test):
        assert np.all(vec >= space.low) and np.all(vec <= space.high)
        assert np.linalg.norm(vec[:2] - vec[3:5]) >= 0.15
    drawn = np.array([env.sample_task(rng) for _ in range(300)])
    assert len({tuple(v) for v in drawn}) == 300 and not {tuple(v) for v in drawn} & (train | test)
    assert np.all(drawn >= space.low) and np.all(drawn <= space.high)
    assert np.all(np.linalg.norm(drawn[:, :2] - drawn[:, 3:5], axis=1) >= 0.15)
    # They cover the space as the benchmark's goals do (uniform: the means within a few std errors).
    mean, spread = np.mean(list(train | test), axis=0), np.std(list(train | test), axis=0)
    assert np.all(np.abs(drawn.mean(0) - mean) <= 4 * spread / np.sqrt(100) + 1e-9)
    env.set_task(drawn[0])
    assert np.array_equal(env.get_task(), drawn[0])
    too_close = drawn[0].copy()
    too_close[:2] = too_close[3:5]
    with pytest.raises(ValueError, match="nor in its goal distribution"):
        env.set_task(too_close)
    env.use_held_out_tasks()
    assert {tuple(env.sample_task(rng)) for _ in range(100)} <= test


def test_an_episode_on_a_fresh_goal_rewards_that_goal(benchmarks):
    bamdp = MultiEpisodeEnv(make_env("ML1ReachFreshGoals"), 1, seed=5)
    rewards, successes = scripted_reach(bamdp, 150)
    assert tuple(bamdp.task) not in goals(benchmarks["reach-v3"].train_tasks)
    assert any(successes) and rewards[-1] > rewards[0]


def test_the_miss_report_measures_from_the_fingertip_that_success_is_judged_by():
    env = make_env("ML1Reach")
    env.use_held_out_tasks()
    bamdp = MultiEpisodeEnv(env, 1, seed=2)
    result, goal, rng = bamdp.start_task(), bamdp.task[3:], np.random.default_rng(0)
    seen = set()
    for _ in range(200):
        toward = np.clip(20 * (goal - result.obs[:3] + FINGERTIP_BELOW_HAND), -1, 1)
        result = bamdp.step(np.append(toward + rng.normal(0, 0.5, 3), rng.uniform(-1, 1)))
        distance = np.linalg.norm(result.obs[:3] - FINGERTIP_BELOW_HAND - goal)
        seen.add(result.info["success"])
        assert result.info["success"] == (distance <= 0.05) or abs(distance - 0.05) < 1e-3
    assert seen == {True, False}


def test_a_forced_sweep_moves_the_hand_sideways_from_each_bamdps_own_step(tmp_path):
    agent, _ = load_checkpoint(make_untrained_checkpoint("ML1Reach", tmp_path / "reach.safetensors", seed=0))
    starts, quarter = np.array([5, 20]), 3
    free = evaluate.test_rollout(agent, "ML1Reach", 2, 1, seed=0, deterministic=True)
    sweep = x_sweep(starts, quarter)
    swept = evaluate.test_rollout(agent, "ML1Reach", 2, 1, seed=0, deterministic=True, override=sweep)
    pattern = np.repeat([1.0, -1.0, 1.0], [quarter, 2 * quarter, quarter])
    for i, start in enumerate(starts):
        # Message m + 1 holds the action applied at step m, as the agent was told it.
        during = slice(start + 1, start + 1 + len(pattern))
        np.testing.assert_array_equal(swept.actions[during, i, 0], pattern)
        np.testing.assert_array_equal(swept.actions[:start + 1, i], free.actions[:start + 1, i])
        assert swept.obs[start + 1 + quarter, i, 0] > swept.obs[start + 1, i, 0] + 0.005  # moved right
        assert not np.allclose(swept.means[start + 2, i], free.means[start + 2, i])
    own = torch.zeros(2, 4)
    assert sweep(1, starts[0], own) is own  # episode 2 is the agent's own


def test_scripted_hands_that_know_the_goal_reach_it_and_one_blind_in_x_misses_a_goal_off_centre():
    """The plans that reach_search_value prices: the search finds what the blind approach misses."""
    from experiments.ml1_reach.reach_search_value import run_episode, waypoints

    env = make_env("ML1Reach")
    train, test = benchmark_goals("reach-v3")
    centre = train[:, 3].mean()
    task = test[np.argmax(np.abs(test[:, 3] - centre))]  # the test goal farthest from the centre in x
    env.set_task(task)
    runs = {plan: run_episode(env, waypoints(plan, task[3:6], centre, 0.1, 0))
            for plan in ("x unknown", "search", "goal known")}
    assert [runs[plan][1] for plan in runs] == [False, True, True]  # success
    assert runs["x unknown"][0].sum() < runs["search"][0].sum() < runs["goal known"][0].sum()
    assert runs["x unknown"][2] == runs["search"][2] < 100  # both arrive in the goal region together
    np.testing.assert_array_equal(waypoints("search", task[3:6], centre, 0.1, 1),  # episode 2: straight there
                                  waypoints("goal known", task[3:6], centre, 0.1, 1))


def test_a_rollouts_transitions_for_the_vae_are_those_its_beliefs_were_computed_from(tmp_path):
    """Fed back through the encoder, the batch reproduces every belief of the rollout it came from."""
    agent, _ = load_checkpoint(make_untrained_checkpoint("SparsePointRobot", tmp_path / "point.safetensors"))
    horizon, episodes = make_env("SparsePointRobot").horizon, 2
    rollout = evaluate.test_rollout(agent, "SparsePointRobot", 3, episodes, seed=0, deterministic=False)
    batch = rollout_transitions(agent, rollout, episodes)
    assert batch["rewards"].shape == (episodes * horizon, 3)
    with torch.no_grad():
        beliefs = agent.encoder.sequence(agent.prior(3), batch["actions"], batch["rewards"][..., None],
                                         agent.vae_states(batch["next_obs"]))
    after_transition = np.r_[1:horizon + 1, horizon + 2:2 * horizon + 2]  # messages, less the episode starts
    np.testing.assert_allclose(torch.stack([b.mean for b in beliefs]).numpy(), rollout.means[after_transition],
                               atol=1e-5)
    # Each episode's first transition starts from its start, not from where the last one ended.
    np.testing.assert_array_equal(batch["prev_obs"][horizon].numpy(), rollout.obs[horizon + 1])
    assert not np.allclose(batch["prev_obs"][horizon], batch["next_obs"][horizon - 1])


def test_the_arm_reports_its_joints_and_actions_move_the_hand():
    env = make_env("ML1Reach")
    names, positions, velocities = env.joint_state()
    assert names[:7] == [f"right_j{i}" for i in range(7)] and len(positions) == len(velocities) == len(names)
    assert env.action_spec.names == ("hand/dx", "hand/dy", "hand/dz", "gripper/effort")
    assert env.observation_spec.size == 39 and env.observation_spec.names[:3] == ("hand/x", "hand/y", "hand/z")


@pytest.mark.parametrize("train_tasks", [False, True])
def test_evaluation_reports_success_per_episode_on_the_chosen_goal_set(benchmarks, tmp_path, train_tasks):
    agent, _ = load_checkpoint(make_untrained_checkpoint("ML1Reach", tmp_path / "reach.safetensors", seed=0))
    rollout = evaluate.test_rollout(agent, "ML1Reach", 3, 2, seed=0, deterministic=True, train_tasks=train_tasks)
    benchmark = benchmarks["reach-v3"]
    assert {tuple(task) for task in rollout.tasks.astype(np.float64)} <= {
        tuple(np.float32(goal)) for goal in goals(benchmark.train_tasks if train_tasks else benchmark.test_tasks)}
    assert rollout.successes.shape == (3, 2) and rollout.successes.dtype == bool


@pytest.mark.parametrize("train_tasks", [False, True])
def test_each_task_evaluation_runs_every_goal_of_the_set_once_in_its_order(benchmarks, tmp_path, monkeypatch,
                                                                           train_tasks):
    benchmark = benchmarks["reach-v3"]
    full = evaluate.task_set("ML1Reach", train_tasks)
    assert len(full) == 50 and {tuple(task) for task in full} == goals(
        benchmark.train_tasks if train_tasks else benchmark.test_tasks)
    # Fifty Meta-World BAMDPs take half a minute; three of the set show the same wiring.
    asked = []
    monkeypatch.setattr(evaluate, "task_set", lambda env_id, train: asked.append(train) or full[[7, 3, 41]])
    agent, _ = load_checkpoint(make_untrained_checkpoint("ML1Reach", tmp_path / "reach.safetensors", seed=0))
    rollout = evaluate.test_rollout(agent, "ML1Reach", None, 1, seed=0, deterministic=True, train_tasks=train_tasks)
    assert asked == [train_tasks]
    np.testing.assert_array_equal(rollout.tasks, full[[7, 3, 41]].astype(np.float32))
    np.testing.assert_allclose(rollout.obs[0, :, 4:6], full[[7, 3, 41], :2], atol=1e-3)  # each object where asked
    with pytest.raises(ValueError, match="leave num_tasks"):
        evaluate.test_rollout(agent, "ML1Reach", None, 1, seed=0, deterministic=True, fixed_tasks=full[:3])


def test_each_task_evaluation_without_a_benchmark_task_set_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(evaluate.NoTaskSet, match="SparsePointRobot has no finite task set"):
        evaluate.task_set("SparsePointRobot", train_tasks=False)
    path = make_untrained_checkpoint("SparsePointRobot", tmp_path / "point.safetensors", seed=0)
    with pytest.raises(SystemExit):
        evaluate.main([str(path), "--each-task"])
    assert "no finite task set" in capsys.readouterr().err


def test_sim_node_serves_the_test_goals_when_asked(ros, benchmarks, capfd):
    from rclpy.parameter import Parameter

    from sim_bridge.sim_node import SimNode

    test = goals(benchmarks["reach-v3"].test_tasks)
    sim = ros.start(SimNode, parameter_overrides=[Parameter("env", value="ML1Reach"),
                                                  Parameter("held_out_tasks", value=True)])
    assert tuple(sim.bamdp.task) in test
    assert "task sampled from the held-out tasks;" in capfd.readouterr().err  # and it says so


def test_sim_node_reports_which_episodes_succeeded(ros):
    """Over DDS: the hand driven to the goal in episode 1 succeeds, left still in episode 2 it does not."""
    from rclpy.parameter import Parameter

    from probe import FakePolicy
    from ros_harness import wait_for
    from sim_bridge.sim_node import SimNode

    class ScriptedReach(FakePolicy):
        def _on_transition(self, msg):
            super()._on_transition(msg)
            with self.lock:
                if not self.task_msgs:
                    return  # the goal comes on its own topic; act on the sim's re-send
                step = max(self.transitions)
                obs, episode, goal = self.transitions[step].obs, self.transitions[step].episode, self.task_msgs[-1][3:]
            move = np.clip(20 * (goal - obs[:3]), -1, 1) if episode == 0 else np.zeros(3)
            self.act(np.append(move, 0.0), step=step)

    driver = ros.start(ScriptedReach)
    sim = ros.start(SimNode, parameter_overrides=[Parameter("env", value="ML1Reach"),
                                                  Parameter("max_episodes", value=2),
                                                  Parameter("min_subscribers", value=1)])
    wait_for(sim.finished.is_set, 60, "two episodes")
    assert sim.episode_successes == [True, False] and len(sim.episode_returns) == 2
    assert driver.task_msgs


@pytest.mark.parametrize("env_id", ["ML1Push", "ML1PickPlace"])
def test_the_pad_contact_check_is_the_benchmarks_own(env_id):
    """Hand onto the object with the gripper closing, then pressed on the table beside it: our
    touching_object answers as the benchmark's loop over MjContact views at every step, through
    grasps and through pad contacts with other geoms."""
    env = make_env(env_id)
    env.set_task(env.sample_task(np.random.default_rng(3)))
    env.reset()
    bench = env._env
    object_id = bench._get_id_main_object()
    pads = {bench.data.geom(name).id for name in ("leftpad_geom", "rightpad_geom")}
    answers, pad_on_other = [], False
    for t in range(240):
        obs = bench._get_obs()
        target = obs[4:7] + (np.array([0.08, 0.0, -0.1]) if t >= 120 else 0.0)  # then beside it, low
        offset = target - obs[0:3]
        move = np.clip(10 * offset, -1, 1)
        if np.linalg.norm(offset[:2]) > 0.01:
            move[2] = max(move[2], 0.0)  # over the target before going down
        grip = 1.0 if 60 < t < 120 or t > 180 else -1.0
        env.step(np.r_[move, grip].astype(np.float32))
        ours = bench.touching_object(object_id)
        assert ours == type(bench).touching_object(bench, object_id)
        answers.append(ours)
        contact = bench.data.contact
        pad_on_other |= any((g1 in pads) != (g2 in pads) and object_id not in (g1, g2)
                            for g1, g2 in zip(contact.geom1, contact.geom2))
    assert any(answers) and not all(answers) and pad_on_other


def test_the_v1_reward_is_meta_world_v1s_and_peaks_at_the_goal():
    """reach: 1000 (max distance - d) + 1000 (exp(-d²/0.01) + exp(-d²/0.001)), d the fingers' distance to
    the goal; far above the v2 reward's 10 at the goal, and the two differ on the same steps."""
    v1, v2 = (MultiEpisodeEnv(make_env(env_id), 1, seed=3) for env_id in ("ML1ReachRewardV1", "ML1Reach"))
    (v1_rewards, v1_successes), (v2_rewards, v2_successes) = scripted_reach(v1, 150), scripted_reach(v2, 150)
    assert v1_successes == v2_successes and any(v1_successes)
    assert max(v2_rewards) == pytest.approx(10.0) and max(v1_rewards) > 1500
    env = v1.env._env
    fingers = (env._get_site_pos("rightEndEffector") + env._get_site_pos("leftEndEffector")) / 2
    d = np.linalg.norm(fingers - env._target_pos)
    expected = 1000 * (env.maxReachDist - d) + 1000 * (np.exp(-d**2 / 0.01) + np.exp(-d**2 / 0.001))
    assert v1_rewards[-1] == pytest.approx(max(expected, 0.0))


def test_table_b4_gives_variBADs_own_ml1_settings_and_a_run_trains_on_them(tmp_path):
    from training.config import default_config
    from training.meta_train import main

    b4, hyperx_table = default_config("ML1Reach", table="b4"), default_config("ML1Reach")
    point_robot = default_config("SparsePointRobot")  # table B.4's ML1-Push column is its PointRobot column
    assert b4.ppo == point_robot.ppo and b4.episodes_per_task == point_robot.episodes_per_task == 3
    assert (b4.ppo.num_processes, b4.ppo.num_steps, b4.ppo.gamma) == (16, 200, 0.99)
    assert (b4.vae.num_updates, b4.vae.batch_num_trajs, b4.vae.encoder_max_grad_norm) == (3, 15, 0.0)
    assert b4.architecture.policy == point_robot.architecture.policy and b4.architecture.policy.layers == (128,) * 3
    decoder = b4.architecture.reward_decoder
    assert not decoder.input_prev_state and not decoder.input_action and decoder.normalise_targets
    # The default stays the HyperX table's ML1 column.
    assert (hyperx_table.episodes_per_task, hyperx_table.ppo.num_processes, hyperx_table.ppo.num_steps) == (2, 8, 600)
    for env_id in ("ML1PickPlace", "HalfCheetahDir"):  # no B.4 column, or no second table
        with pytest.raises(ValueError):
            default_config(env_id, table="b4")

    bamdp = 3 * 150
    main(["--env", "ML1ReachRewardV1Horizon150", "--table", "b4", "--out", str(tmp_path)]
         + [f"--set={item}" for item in (f"num_frames={bamdp}", "ppo.num_processes=1", f"ppo.num_steps={bamdp}",
                                         "vae.precollect_len=0", "vae.batch_num_trajs=1", "eval_tasks=1",
                                         "save_period_s=0", "log_interval=1")])
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["episodes_per_task"] == 3 and saved["vae"]["num_updates"] == 3
    assert saved["architecture"]["reward_decoder"]["input_prev_state"] is False
    agent, info = load_checkpoint(tmp_path / "agent.safetensors")
    assert info.frames == bamdp and agent.reward_decoder is not None
    with pytest.raises(SystemExit):  # a resumed run keeps its own settings
        main(["--resume", str(tmp_path), "--table", "b4"])
