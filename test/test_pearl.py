"""PEARL (``fastadapt_ros.pearl``, ``training.pearl``): its posterior is the closed-form product
of Gaussians, its squashed policy's density the change of variables, its encoder learns from the
critics alone, and a short run trains, saves, resumes and is evaluated through the CLIs."""
from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from fastadapt_ros.checkpoint import CheckpointError, load_checkpoint, load_deployable, load_pearl_agent
from fastadapt_ros.pearl import PearlAgent, PearlArchitecture, product_of_gaussians
from sim_bridge.registry import make_env
from training import evaluate, meta_train
from training.config import apply_overrides
from training.pearl import PearlTrainer, actor_losses, critic_losses, default_pearl_config

#: A run small enough for a test: 4 tasks, 20 gradient steps an iteration on small batches.
TINY = ["num_train_tasks=4", "meta_batch=2", "num_initial_steps=200", "num_tasks_sample=2", "num_steps_prior=100",
        "num_extra_rl_steps_posterior=100", "num_train_steps_per_itr=20", "batch_size=32", "embedding_batch_size=16",
        "eval_interval=1", "eval_tasks=3", "num_threads=1", "buffer_size=5000"]


def test_the_posterior_is_the_normalised_product_of_the_factors_in_any_order():
    means, variances = torch.tensor([[[1.0], [3.0], [-2.0]]]), torch.tensor([[[2.0], [0.5], [4.0]]])
    mean, variance = product_of_gaussians(means, variances)
    # Two at a time, as a textbook writes the product of two Gaussian densities.
    m, v = 1.0, 2.0
    for mi, vi in ((3.0, 0.5), (-2.0, 4.0)):
        m, v = (m * vi + mi * v) / (v + vi), v * vi / (v + vi)
    assert mean.item() == pytest.approx(m) and variance.item() == pytest.approx(v)
    order = torch.tensor([2, 0, 1])
    shuffled = product_of_gaussians(means[:, order], variances[:, order])
    torch.testing.assert_close(shuffled, (mean, variance))
    # A masked factor does not count; no factor at all is the prior N(0, 1).
    masked = product_of_gaussians(means, variances, torch.tensor([[1.0, 1.0, 0.0]]))
    torch.testing.assert_close(masked, product_of_gaussians(means[:, :2], variances[:, :2]))
    empty = product_of_gaussians(means, variances, torch.zeros(1, 3))
    torch.testing.assert_close(empty, (torch.zeros(1, 1), torch.ones(1, 1)))


def tiny_agent(env_id="HalfCheetahVel") -> PearlAgent:
    env = make_env(env_id)
    return PearlAgent(PearlArchitecture(layers=(16, 16), encoder_layers=(16,)), env.observation_spec, env.action_spec)


def test_the_squashed_policys_log_probability_is_the_change_of_variables():
    agent, generator = tiny_agent(), torch.Generator().manual_seed(0)
    obs, z = torch.randn(64, agent.observation_spec.size, generator=generator), torch.randn(64, 5, generator=generator)
    action, log_prob = agent.sample_action(obs, z, generator)
    mean, std = agent.policy_distribution(obs, z)
    expected = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, std), torch.distributions.TanhTransform()).log_prob(
        action.clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1)
    torch.testing.assert_close(log_prob, expected, rtol=1e-3, atol=1e-3)
    assert (agent.applied_action(torch.ones(1, 6)) == agent.action_high).all()


def test_the_encoder_learns_from_the_critics_and_the_bottleneck_but_not_the_actor():
    config = apply_overrides(default_pearl_config("HalfCheetahVel"), TINY)
    trainer = PearlTrainer(config)
    trainer.collect_iteration()
    tasks = np.array([0, 1])
    batch = trainer.rl_buffers.sample(tasks, 8, trainer.rng)
    losses, z, obs = critic_losses(trainer.agent, trainer.critics, config, trainer.context_sample(tasks), batch)
    actor = actor_losses(trainer.agent, trainer.critics, config, obs, z)
    encoder = list(trainer.agent.encoder.parameters())
    assert all(g is None for g in torch.autograd.grad(actor["value"] + actor["policy"], encoder, allow_unused=True))
    assert all(g is not None and g.abs().sum() > 0 for g in torch.autograd.grad(losses["q"], encoder,
                                                                               retain_graph=True))
    assert all(g is not None for g in torch.autograd.grad(losses["kl"], encoder))


def test_the_actors_loss_reaches_the_policy_through_the_critics_but_computes_no_gradient_for_their_weights():
    config = apply_overrides(default_pearl_config("HalfCheetahVel"), TINY)
    trainer = PearlTrainer(config)
    trainer.collect_iteration()
    agent, critics = trainer.agent, trainer.critics
    obs, z = trainer.rl_buffers.sample(np.array([0, 1]), 8, trainer.rng)["obs"].flatten(0, 1), torch.randn(16, 5)
    policy, q_weights = list(agent.policy.parameters()), [*critics.q1.parameters(), *critics.q2.parameters()]
    loss = actor_losses(agent, critics, config, obs, z, torch.Generator().manual_seed(3))["policy"]
    assert all(w.requires_grad for w in q_weights)  # the critics' own loss still trains them
    assert all(g is None for g in torch.autograd.grad(loss, q_weights, retain_graph=True, allow_unused=True))
    # The same loss with the critics' weights left trainable has the same gradient for the policy.
    pre_mean, std = agent.policy_distribution(obs, z)
    actions, log_prob = agent.sample_action(obs, z, torch.Generator().manual_seed(3))
    reference = ((log_prob - torch.min(*critics.q(obs, actions, z))).mean()
                 + config.policy_mean_reg * pre_mean.pow(2).mean() + config.policy_std_reg * std.log().pow(2).mean())
    torch.testing.assert_close(reference, loss)
    for got, want in zip(torch.autograd.grad(loss, policy), torch.autograd.grad(reference, policy)):
        torch.testing.assert_close(got, want)


def test_a_fallen_walker_is_a_terminal_transition_in_the_buffers():
    config = apply_overrides(default_pearl_config("WalkerRandParams"), TINY)
    assert config.architecture.context_next_obs  # its dynamics vary: the context sees s'
    trainer = PearlTrainer(config)
    trainer.collect(0, 200, "prior", context_too=True)
    size = trainer.rl_buffers.size[0]
    terminals = trainer.rl_buffers.data["terminals"][0, :size]
    assert size == 200 and 0 < terminals.sum() < 200  # a random walker falls, and starts again


def test_a_short_pearl_run_trains_saves_resumes_and_is_evaluated(tmp_path, capsys):
    run = tmp_path / "run"
    argv = ["--env", "HalfCheetahVel", "--algorithm", "pearl", "--out", str(run)]
    for item in TINY + ["iterations=2"]:
        argv += ["--set", item]
    meta_train.main(argv)
    first = load_pearl_agent(run / "agent.safetensors")[0].state_dict()
    meta_train.main(["--resume", str(run), "--set", "iterations=3"])
    with open(run / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    assert int(rows[-1]["frames"]) == 4 * 200 + 3 * 2 * 200  # the initial steps, then each iteration's
    assert all(np.isfinite(float(r["pearl/q_loss"])) for r in rows)
    agent, info = load_pearl_agent(run / "agent.safetensors")
    assert info.algorithm == "pearl" and info.frames == int(rows[-1]["frames"])
    assert any(not torch.equal(first[k], v) for k, v in agent.state_dict().items())  # the resumed run trained
    capsys.readouterr()
    evaluate.main([str(run / "agent.safetensors"), "--tasks", "2", "--episodes", "2"])
    out = capsys.readouterr().out
    assert "episode 2: return" in out and "posterior" in out
    with pytest.raises(CheckpointError, match="PEARL"):  # not a belief agent
        load_checkpoint(run / "agent.safetensors")
    assert isinstance(load_deployable(run / "agent.safetensors")[0], PearlAgent)  # the node's


def test_a_pearl_run_carried_without_its_replay_buffers_refills_them_and_goes_on(tmp_path, capsys):
    from training.carry_run import carry_run
    from training.pearl import TRAINING_STATE
    from training.training_state import load_training_state

    run, carried = tmp_path / "run", tmp_path / "carried"
    argv = ["--env", "HalfCheetahVel", "--algorithm", "pearl", "--out", str(run)]
    for item in TINY + ["iterations=2", "save_period_s=0"]:
        argv += ["--set", item]
    meta_train.main(argv)
    carry_run(run, carried)
    original, state = (load_training_state(d / TRAINING_STATE) for d in (run, carried))
    for buffers in ("rl_buffers", "context_buffers"):
        assert original[buffers]["size"].min() > 0
        assert state[buffers]["size"].max() == 0 and state[buffers]["data"]["obs"].shape[1] == 0
    for name, value in original["critics"].items():
        assert torch.equal(state["critics"][name], value), name
    buffer_bytes = sum(v.nbytes for b in ("rl_buffers", "context_buffers") for v in original[b]["data"].values())
    assert (carried / TRAINING_STATE).stat().st_size < (run / TRAINING_STATE).stat().st_size - buffer_bytes + 1000
    capsys.readouterr()
    meta_train.main(["--resume", str(carried), "--set", "iterations=3"])
    assert "carried without its replay buffers at 1,600 frames" in capsys.readouterr().out
    with open(carried / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    # Every task's 200 initial steps again, then the iteration's own.
    assert [int(r["frames"]) for r in rows] == [1200, 1600, 1600 + 4 * 200 + 2 * 200]
    assert all(np.isfinite(float(r["pearl/q_loss"])) for r in rows)
    resumed = load_training_state(carried / TRAINING_STATE)
    assert resumed["rl_buffers"]["size"].min() >= 200 and "carried_at_frames" not in resumed  # refilled once


def test_evaluating_pearl_takes_the_task_set_options_of_the_other_agents(tmp_path, capsys):
    from fastadapt_ros.make_checkpoint import make_untrained_checkpoint

    path = str(make_untrained_checkpoint("HalfCheetahVel", tmp_path / "pearl.safetensors", algorithm="pearl"))
    evaluate.main([path, "--train-tasks", "--tasks", "2", "--episodes", "2"])
    out = capsys.readouterr().out
    assert "2 training tasks" in out and "episode 2: return" in out and "first 2 episode(s) together" in out
    with pytest.raises(SystemExit) as exit:
        evaluate.main([path, "--each-task"])
    assert exit.value.code == 2 and "no finite task set" in capsys.readouterr().err.splitlines()[-1]


def test_on_the_sparse_point_robot_the_critics_learn_the_dense_reward_and_the_context_sees_the_sparse():
    from sim_bridge.point_robot import dense_goal_reward, sparse_goal_reward

    config = apply_overrides(default_pearl_config("SparsePointRobot"), ["num_train_tasks=2", "num_threads=1"])
    assert config.dense_rl_rewards  # PEARL's sparse-point-robot config: sparse_rewards
    trainer = PearlTrainer(config)
    trainer.collect(0, 150, "prior", context_too=True)
    rl, context = trainer.rl_buffers.data, trainer.context_buffers.data
    goal = trainer.tasks[0]
    np.testing.assert_array_equal(rl["next_obs"][0, :150], context["next_obs"][0, :150])
    np.testing.assert_allclose(rl["rewards"][0, :150], dense_goal_reward(rl["next_obs"][0, :150], goal), rtol=1e-5)
    np.testing.assert_allclose(context["rewards"][0, :150], sparse_goal_reward(context["next_obs"][0, :150], goal),
                               rtol=1e-5, atol=1e-6)
    assert (rl["rewards"][0, :150] < 0).all() and (context["rewards"][0, :150] >= 0).all()
    with pytest.raises(ValueError, match="HalfCheetahVel reports no dense reward"):
        PearlTrainer(apply_overrides(default_pearl_config("HalfCheetahVel"), ["dense_rl_rewards=true"]))


def test_pearl_refuses_no_initial_steps_in_one_line(tmp_path):
    with pytest.raises(SystemExit, match="error: num_initial_steps must be positive, got 0$"):
        meta_train.main(["--env", "HalfCheetahVel", "--algorithm", "pearl", "--out", str(tmp_path / "run"),
                         "--set", "num_initial_steps=0"])
    assert not (tmp_path / "run").exists()


def test_pearl_refuses_discrete_actions_in_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit):
        meta_train.main(["--env", "Gridworld", "--algorithm", "pearl", "--out", str(tmp_path / "run")])
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert "Gridworld has discrete actions" in error and not (tmp_path / "run").exists()


def test_the_evaluation_rollouts_posterior_is_the_product_over_the_tasks_transitions_so_far():
    from training.pearl import posterior_sampling_rollout

    agent = tiny_agent().eval()
    tasks = np.array([[0.5], [2.5]])
    rollout = posterior_sampling_rollout(agent, "HalfCheetahVel", 2, 2, seed=3, fixed_tasks=tasks)
    np.testing.assert_array_equal(rollout.tasks, tasks)
    horizon = 200
    assert rollout.obs.shape[:2] == (2 * (horizon + 1), 2) and rollout.returns.shape == (2, 2)
    second_start = horizon + 1  # the message that starts episode 2 carries no transition
    for episode, first in enumerate((1, second_start + 1)):
        np.testing.assert_allclose(rollout.returns[:, episode], rollout.rewards[first:first + horizon].sum(0),
                                   rtol=1e-5)
    as_tensor = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    transitions = [k for k in range(1, len(rollout.obs)) if k != second_start]
    contexts = agent.context(as_tensor(rollout.obs[[k - 1 for k in transitions]]),
                             as_tensor(rollout.actions[transitions]),  # HalfCheetah's bounds are [-1, 1]
                             as_tensor(rollout.rewards[transitions]), as_tensor(rollout.obs[transitions]))
    np.testing.assert_array_equal(rollout.means[0], 0.0)
    np.testing.assert_array_equal(rollout.logvars[0], 0.0)
    for message in (1, 57, horizon, second_start, 2 * horizon + 1):
        seen = contexts[:sum(k <= message for k in transitions)].transpose(0, 1)  # [tasks, N, C]
        with torch.no_grad():
            mean, variance = agent.posterior(seen)
        np.testing.assert_allclose(rollout.means[message], mean.numpy(), rtol=1e-3, atol=1e-5)
        np.testing.assert_allclose(rollout.logvars[message], variance.log().numpy(), rtol=1e-3, atol=1e-4)
    again = posterior_sampling_rollout(agent, "HalfCheetahVel", 2, 2, seed=3, fixed_tasks=tasks)
    np.testing.assert_array_equal(again.returns, rollout.returns)


def test_the_evaluation_rollouts_posterior_takes_no_factor_while_a_fallen_walker_waits():
    from training.pearl import posterior_sampling_rollout

    rollout = posterior_sampling_rollout(tiny_agent("WalkerRandParams").eval(), "WalkerRandParams", 3, 2, seed=0)
    horizon, fell = 200, 0
    for i in range(3):
        episode_1 = slice(0, horizon + 1)
        obs, rewards, means = rollout.obs[episode_1, i], rollout.rewards[episode_1, i], rollout.means[episode_1, i]
        waits = [k for k in range(2, horizon + 1) if np.array_equal(obs[k], obs[k - 1]) and rewards[k] == 0]
        if not waits:
            continue
        fell += 1
        fall = waits[0] - 1  # the step it fell at still adds its factor
        assert waits == list(range(fall + 1, horizon + 1))
        assert all(not np.array_equal(means[k], means[k - 1]) for k in range(1, fall + 1))
        np.testing.assert_array_equal(means[fall:], np.broadcast_to(means[fall], means[fall:].shape))
        # The next episode starts from that posterior and adds factors again.
        np.testing.assert_array_equal(rollout.means[horizon + 1, i], means[fall])
        assert not np.array_equal(rollout.means[horizon + 2, i], means[fall])
    assert fell > 0  # a fall was seen: the wait was tested


def test_the_node_side_agent_draws_z_per_episode_from_the_posterior_of_the_task_so_far():
    from fastadapt_ros.online_agent import PearlOnlineAgent
    from fastadapt_ros.wire_format import Transition, encode_transition
    from sim_bridge.bamdp import MultiEpisodeEnv

    agent = tiny_agent().eval()
    online = PearlOnlineAgent(agent, deterministic=True, seed=5)
    env = MultiEpisodeEnv(make_env("HalfCheetahVel"), 2, seed=1)
    result, step, seen, zs = env.start_task(), 0, [], []
    previous_obs = previous_action = None  # set at the first step, an episode start
    for _ in range(2 * 200):
        tr = Transition(step, result.task_index, result.episode, result.t, result.reward, result.terminated,
                        result.truncated, result.episode_start, result.new_task, result.obs)
        out = online.step(online.label, encode_transition(tr))
        if result.episode_start:
            zs.append(online._z.clone())
        else:
            seen.append(agent.context(torch.as_tensor(previous_obs, dtype=torch.float32)[None],
                                      torch.as_tensor(previous_action, dtype=torch.float32)[None],
                                      torch.tensor([result.reward], dtype=torch.float32),
                                      torch.as_tensor(result.obs, dtype=torch.float32)[None]))
        # Its published posterior is the batch product over the task's transitions so far.
        expected = agent.posterior(torch.cat(seen)[None]) if seen else agent.prior(1)
        np.testing.assert_allclose(out.belief_mean, expected[0][0].detach().numpy(), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(out.belief_logvar, expected[1][0].log().detach().numpy(), rtol=1e-4, atol=1e-5)
        # One z all episode: the action is the policy's mean at it.
        with torch.no_grad():
            mean_action = agent.act(torch.as_tensor(result.obs, dtype=torch.float32)[None], online._z, True)[0]
        np.testing.assert_allclose(out.action, mean_action.numpy(), rtol=1e-5, atol=1e-6)
        previous_obs, previous_action = result.obs, out.action
        result = env.next_episode() if result.done else env.step(out.action)
        step += 1
    assert len(zs) == 2 and not torch.equal(zs[0], zs[1])
    first_episode = agent.posterior(torch.cat(seen[:199])[None])  # what the second z was drawn from
    assert first_episode[1].mean() < 1.0  # the posterior is narrower than the prior after an episode


def test_sim_and_pearl_policy_nodes_run_over_dds_with_its_posterior_on_belief_and_the_run_replays(
        ros, tmp_path, capsys):
    from rclpy.parameter import Parameter

    from fastadapt_ros import replay
    from fastadapt_ros.checkpoint import CheckpointInfo, save_checkpoint
    from fastadapt_ros.online_agent import follower_for
    from fastadapt_ros.policy_node import PolicyNode
    from fastadapt_ros.recorder_node import KNOWN_TOPICS, RecorderNode
    from fastadapt_ros.recording import Recording
    from probe import Probe
    from ros_harness import wait_for
    from sim_bridge.sim_node import SimNode

    agent = tiny_agent()
    checkpoint = save_checkpoint(tmp_path / "pearl.safetensors", agent, CheckpointInfo(
        "HalfCheetahVel", "pearl", agent.arch, agent.observation_spec, agent.action_spec, 0,
        default_pearl_config("HalfCheetahVel").to_dict(), {"episodes_per_task": 2}))
    recording = tmp_path / "run.mcap"
    recorder = ros.start(RecorderNode, parameter_overrides=[Parameter("output", value=str(recording)),
                                                           Parameter("topics", value=list(KNOWN_TOPICS))])
    probe = ros.start(Probe)
    policy = ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=str(checkpoint)),
                                                       Parameter("seed", value=5)])
    wait_for(lambda: all(p.get_subscription_count() == 2 for p in (policy.action_pub, policy.belief_pub)), 20,
             "the recorder and the probe on the policy's topics")
    sim = ros.start(SimNode, parameter_overrides=[
        Parameter("env", value="HalfCheetahVel"), Parameter("seed", value=2), Parameter("episodes_per_task", value=2),
        Parameter("max_episodes", value=2), Parameter("min_subscribers", value=3)])
    wait_for(sim.finished.is_set, 120, "2 episodes of HalfCheetahVel")
    assert sim.actions_rejected == 0 and policy.transitions_rejected == 0
    wait_for(lambda: len(probe.belief_by_step) == sim.steps_published, 10, "the posteriors at the probe")
    first, last = probe.belief_by_step[0], probe.belief_by_step[sim.steps_published - 1]
    assert np.all(first[0] == 0) and np.all(first[1] == 0)  # the prior, N(0, 1)
    assert np.all(last[1] < 0)  # narrower after 400 transitions
    wait_for(lambda: recorder.writer.message_counts.get("/action", 0) >= sim.steps_published, 20,
             "the recorder to catch up")
    ros.stop(recorder)
    # The recording replays to the same posteriors and actions from the recorded seed, and not from another.
    rec = Recording.load(recording)
    assert rec.models[-1]["seed"] == 5
    model, info = load_deployable(checkpoint)
    result = replay.replay(rec, follower_for(model, info, seed=5))
    assert result.compared_actions == sim.steps_published and result.action_error <= 1e-6
    assert result.belief_error <= 1e-6
    assert replay.replay(Recording.load(recording), follower_for(model, info, seed=6)).action_error > 1e-3
    replay.main([str(recording)])
    assert "reproduced: the recorded beliefs and actions" in capsys.readouterr().out
