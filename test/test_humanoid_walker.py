"""HumanoidDir and WalkerRandParams (thesis figure 6.5's other two MuJoCo distributions): their
rewards from the simulator's state, the physics randomisation element by element, and episodes
that end early: in the BAMDP, in the sim and policy nodes over DDS, and refused by the methods
that cannot train on them (``test_early_ends.py`` trains on them)."""
from __future__ import annotations

import numpy as np
import pytest
from rclpy.parameter import Parameter

from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
from fastadapt_ros.policy_node import PolicyNode
from probe import Probe
from ros_harness import wait_for
from sim_bridge.bamdp import MultiEpisodeEnv
from sim_bridge.humanoid import HumanoidDir
from sim_bridge.registry import make_env
from sim_bridge.sim_node import SimNode, describe_task
from sim_bridge.walker import WalkerRandParams
from training import evaluate, meta_train, sweep


def centre_of_mass_x(env) -> float:
    return float(np.average(env.data.xipos[:, 0], weights=env.model.body_mass))


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_humanoid_reward_is_the_benchmarks_from_the_state(direction):
    env = HumanoidDir()
    env.set_task([direction])
    env.reset(seed=0)
    for _ in range(10):  # until the feet are on the floor: contact forces, and so an impact cost
        env.step(np.zeros(17))
    action = np.random.default_rng(0).uniform(-1, 1, env.action_spec.size)
    before = centre_of_mass_x(env)
    obs, reward, terminated, truncated, info = env.step(action)
    after = centre_of_mass_x(env)
    np.testing.assert_allclose(env.data.ctrl, 0.4 * action)  # [-1, 1] scaled to the actuators' range
    velocity = 0.25 * direction * (after - before) / 0.003  # the benchmark's: per physics timestep
    impact = min(5e-7 * float(np.square(env.data.cfrc_ext).sum()), 10.0)
    expected = velocity - 0.1 * float(np.square(0.4 * action).sum()) - impact + 5.0
    assert reward == pytest.approx(expected, rel=1e-12, abs=1e-12) and abs(velocity) > 1e-3
    assert info["reward_velocity"] == pytest.approx(velocity)
    assert obs.shape == (376,) and env.observation_spec.size == 376 and env.dt == pytest.approx(0.015)
    data = env.data
    parts = (data.qpos[2:], data.qvel, data.cinert.ravel(), data.cvel.ravel(), data.qfrc_actuator,
             data.cfrc_ext.ravel())
    np.testing.assert_array_equal(obs, np.concatenate(parts))
    assert [len(p) for p in parts] == [22, 23, 140, 84, 23, 84] and impact > 0
    names = env.observation_spec.names
    assert names[21].startswith("qpos/") and names[22].startswith("qvel/") and names[45].startswith("cinert/")
    assert not terminated and not truncated


def test_humanoid_terminates_when_the_torso_leaves_1_to_2_m():
    env = HumanoidDir()
    env.reset(seed=0)
    for height, ends in ((0.9, True), (1.4, False), (2.1, True)):
        qpos = env.init_qpos.copy()
        qpos[2] = height
        env.set_state(qpos, np.zeros(env.model.nv))
        assert env.step(np.zeros(17))[2] == ends, height


def test_walker_scales_every_named_element_of_the_model_and_nothing_else():
    env = WalkerRandParams()
    default = {f: getattr(env.model, f).copy() for f in ("body_mass", "body_inertia", "dof_damping", "geom_friction")}
    names = env.task_names
    # 7 bodies (the world's mass and inertia are 0), 6 joint dampings (the root joints have none),
    # 8 geoms x 3 friction elements.
    assert len(names) == 7 + 21 + 6 + 24
    assert names[0] == "body_mass/torso" and "dof_damping/foot_left_joint" in names
    assert "geom_friction/floor/sliding" in names and "body_mass/world" not in names
    task = env.sample_task(np.random.default_rng(0))
    assert len(set(task.tolist())) == len(task)  # a draw per element
    env.set_task(task)
    scale = dict(zip(names, task))
    for b in range(1, env.model.nbody):
        body = env.model.body(b).name
        assert env.model.body_mass[b] == pytest.approx(default["body_mass"][b] * scale[f"body_mass/{body}"])
        for i, axis in enumerate("xyz"):
            assert env.model.body_inertia[b, i] == pytest.approx(
                default["body_inertia"][b, i] * scale[f"body_inertia/{body}/{axis}"])
    for g in range(env.model.ngeom):
        for i, kind in enumerate(("sliding", "torsional", "rolling")):
            assert env.model.geom_friction[g, i] == pytest.approx(
                default["geom_friction"][g, i] * scale[f"geom_friction/{env.model.geom(g).name}/{kind}"])
    dampings = [n for n in names if n.startswith("dof_damping/")]
    np.testing.assert_allclose(env.model.dof_damping[3:], default["dof_damping"][3:] * [scale[n] for n in dampings])
    assert np.all(env.model.dof_damping[:3] == 0) and env.model.body_mass[0] == 0
    # The model's derived constants follow: the world's subtree mass is the walker's new mass.
    assert env.model.body_subtreemass[0] == pytest.approx(env.model.body_mass.sum())
    np.testing.assert_array_equal(env.get_task(), task)


def test_walker_draws_each_scale_within_its_bases_range_and_refuses_others():
    env = WalkerRandParams()
    draws = np.stack([env.sample_task(np.random.default_rng(seed)) for seed in range(200)])
    bases = np.array([1.3 if n.startswith("dof_damping/") else 1.5 for n in env.task_names])
    exponents = np.log(draws) / np.log(bases)
    assert np.all(np.abs(exponents) <= 3) and exponents.min() < -2.9 and exponents.max() > 2.9
    task = np.ones(len(env.task_names))
    task[env.task_names.index("dof_damping/thigh_joint")] = 1.3 ** 3.5
    with pytest.raises(ValueError, match=r"dof_damping/thigh_joint = 2.5\d* lies outside \[1.3\^-3, 1.3\^3\]"):
        env.set_task(task)
    env.set_task(task, check_support=False)  # off the distribution, when asked


def test_walker_physics_follow_the_task():
    def rollout(task):
        env = WalkerRandParams()
        env.set_task(task)
        env.reset(seed=0)
        return [env.step(np.full(6, 0.5))[0] for _ in range(20)]

    light, heavy = np.ones(58), np.ones(58)
    heavy[0] = 1.5 ** 3  # the torso
    assert np.array_equal(rollout(light)[-1], rollout(light)[-1])  # deterministic: the difference below is the task's
    assert not np.allclose(rollout(light)[-1], rollout(heavy)[-1])


def test_walker_set_task_leaves_the_robot_where_it_is():
    env = WalkerRandParams()
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.full(6, 0.5))
    qpos, qvel = env.data.qpos.copy(), env.data.qvel.copy()
    task = env.sample_task(np.random.default_rng(1))
    env.set_task(task)
    np.testing.assert_array_equal(env.data.qpos, qpos)
    np.testing.assert_array_equal(env.data.qvel, qvel)
    task[0] = 1.0  # the caller's array is the caller's
    assert env.get_task()[0] != 1.0


def test_walker_reward_and_fall():
    env = WalkerRandParams()
    assert env.dt == pytest.approx(0.016)  # the benchmark's control period
    env.reset(seed=0)
    action = np.full(6, 0.3)
    x = float(env.data.qpos[0])
    _, reward, terminated, _, info = env.step(action)
    velocity = (float(env.data.qpos[0]) - x) / env.dt
    assert reward == pytest.approx(velocity + 1.0 - 1e-3 * float(action @ action)) and not terminated
    for height, angle, falls in ((0.5, 0.0, True), (2.5, 0.0, True), (1.25, 1.2, True), (1.25, -1.2, True),
                                 (1.25, 0.3, False)):
        qpos = env.init_qpos.copy()
        qpos[1:3] = height, angle  # the torso's height and angle
        env.set_state(qpos, np.zeros(env.model.nv))
        assert env.step(np.zeros(6))[2] == falls, (height, angle)


@pytest.mark.parametrize("env_id", ["HumanoidDir", "WalkerRandParams"])
def test_a_terminated_episode_ends_the_episode_but_not_the_task(env_id):
    bamdp = MultiEpisodeEnv(make_env(env_id), episodes_per_task=2, seed=0)
    first = bamdp.start_task()
    task = bamdp.task
    rng = np.random.default_rng(0)
    result = first
    while not result.done:
        result = bamdp.step(rng.uniform(-1, 1, bamdp.env.action_spec.size))
    assert result.terminated and not result.truncated and result.t < bamdp.env.horizon  # a random policy falls
    second = bamdp.next_episode()
    assert second.episode_start and not second.new_task and second.episode == 1
    np.testing.assert_array_equal(bamdp.task, task)


@pytest.mark.parametrize("algorithm", ["hyperx", "cavia", "maml"])
def test_methods_that_cannot_train_on_early_ends_refuse_them_in_one_line(tmp_path, algorithm):
    with pytest.raises(SystemExit) as stopped:
        meta_train.main(["--env", "WalkerRandParams", "--algorithm", algorithm, "--out", str(tmp_path / "run")])
    message = str(stopped.value.code)
    assert "WalkerRandParams ends episodes early" in message and "\n" not in message.strip()
    assert not (tmp_path / "run").exists()


def test_a_sweep_refuses_them_before_ray_starts_and_evaluation_takes_the_rest(tmp_path, capsys):
    with pytest.raises(SystemExit):
        sweep.main([str(tmp_path / "sweep"), "--env", "WalkerRandParams", "--algorithm", "varibad", "hyperx",
                    "--dry-run"])
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert "ends episodes early" in error and "hyperx" in error and "Traceback" not in error
    assert not (tmp_path / "sweep").exists()
    checkpoint = make_untrained_checkpoint("HumanoidDir", tmp_path / "humanoid.safetensors")
    assert evaluate.main([str(checkpoint), "--tasks", "2"]) in (None, 0)
    assert "episode 1" in capsys.readouterr().out


def test_a_long_task_is_logged_by_its_size_not_its_58_values():
    env = WalkerRandParams()
    assert describe_task(env.task_names, env.get_task()) == "58 elements, on task"
    assert describe_task(("goal_x", "goal_y"), [0.5, -1.0]) == "goal_x=+0.5, goal_y=-1"


@pytest.mark.parametrize("env_id", ["WalkerRandParams", "HumanoidDir"])
def test_episodes_that_end_early_run_over_dds_with_the_belief_kept_within_a_task(ros, tmp_path, env_id):
    checkpoint = make_untrained_checkpoint(env_id, tmp_path / "agent.safetensors", seed=3)
    probe = ros.start(Probe)
    policy = ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=str(checkpoint))])
    wait_for(lambda: probe.action_sub.get_publisher_count() == 1 and probe.belief_sub.get_publisher_count() == 1
             and policy.action_pub.get_subscription_count() == 1
             and policy.belief_pub.get_subscription_count() == 1, 20, "probe matched to policy_node")
    sim = ros.start(SimNode, parameter_overrides=[
        Parameter("env", value=env_id), Parameter("seed", value=7),
        Parameter("episodes_per_task", value=2), Parameter("max_episodes", value=4)])
    wait_for(sim.finished.is_set, 120, f"4 episodes of {env_id}")
    assert sim.actions_rejected == 0 and policy.transitions_rejected == 0
    wait_for(lambda: len(probe.belief_by_step) >= sim.steps_published - 5, 10, "the beliefs at the probe")
    # The probe may have matched the sim a few steps late: it checks the steps it saw.
    steps = sorted(probe.transitions)
    ends = [s for s in steps if probe.transitions[s].done]
    assert len(ends) >= 3 and any(probe.transitions[s].terminated and probe.transitions[s].t < 200 for s in ends)
    starts = [s for s in steps if probe.transitions[s].episode_start]
    assert len(starts) >= 3 and all(s - 1 in ends for s in starts if s - 1 in probe.transitions)
    for s in starts:  # the episode after a fall is the task's next, and the belief goes on from before it
        tr = probe.transitions[s]
        assert tr.new_task == (tr.episode == 0)
        mean, _ = probe.belief_by_step[s]
        if tr.new_task:
            assert np.all(mean == 0)  # the prior
        elif s - 1 in probe.belief_by_step:
            assert np.array_equal(mean, probe.belief_by_step[s - 1][0]) and np.any(mean != 0)
    assert any(not probe.transitions[s].new_task and s - 1 in probe.belief_by_step for s in starts)
