"""The agent runtime without ROS: belief filtering, policy heads, the step function."""
from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch

from fastadapt_ros import fast_tanh
from fastadapt_ros.agent import Agent
from fastadapt_ros.architecture import StateDecoderArchitecture, default_architecture
from fastadapt_ros.running_normaliser import RunningNormaliser
from fastadapt_ros.spaces import SpaceSpec
from fastadapt_ros.numpy_step import NumpyRewardPrediction, NumpyStep
from sim_bridge.registry import make_env


def make_agent(env_id, seed=0, **architecture):
    env = make_env(env_id)
    torch.manual_seed(seed)
    return Agent(replace(default_architecture(env_id), **architecture), env.observation_spec, env.action_spec), env


def test_with_vae_normalised_states_the_encoder_and_decoders_see_states_as_the_policy_does():
    from training.config import VAEConfig
    from training.vae import elbo_loss

    arch = replace(default_architecture("HalfCheetahDir"), state_decoder=StateDecoderArchitecture())
    env = make_env("HalfCheetahDir")
    normalised, raw = (Agent(replace(arch, vae_normalised_states=flag), env.observation_spec, env.action_spec)
                       for flag in (True, False))
    raw.load_state_dict(normalised.state_dict())
    with torch.no_grad():
        normalised.obs_normaliser.update(torch.randn(200, env.observation_spec.size) * 5 + 2)
    scaled = normalised.obs_normaliser
    obs, actions, rewards = random_transitions(normalised, 3, 6, seed=2)
    batch = {"prev_obs": torch.roll(obs, 1, 0), "actions": actions, "rewards": rewards, "next_obs": obs}
    same = {**batch, "prev_obs": scaled(batch["prev_obs"]), "next_obs": scaled(obs)}
    config = VAEConfig(subsample_elbos=0, subsample_decodes=0)
    loss, _ = elbo_loss(normalised, config, batch, torch.Generator().manual_seed(0))
    expected, _ = elbo_loss(raw, config, same, torch.Generator().manual_seed(0))
    torch.testing.assert_close(loss, expected)
    assert not torch.isclose(loss, elbo_loss(raw, config, batch, torch.Generator().manual_seed(0))[0])
    with torch.no_grad():  # the deployed step's belief, from raw observations, is the same
        stepped = normalised.update_belief(normalised.prior(3), actions[0], rewards[0], obs[0])
        torch.testing.assert_close(stepped.mean, raw.update_belief(raw.prior(3), actions[0], rewards[0],
                                                                   scaled(obs[0])).mean)


def random_transitions(agent, batch, steps, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(steps, batch, agent.observation_space.size, generator=g)
    rewards = torch.randn(steps, batch, generator=g)
    if agent.action_space.is_discrete:
        actions = torch.randint(agent.action_space.n, (steps, batch), generator=g)
    else:
        actions = torch.rand(steps, batch, agent.action_space.size, generator=g) * 2 - 1
    return obs, actions, rewards


def test_prior_is_standard_normal_with_zero_hidden_state():
    agent, _ = make_agent("HalfCheetahDir")
    prior = agent.prior(3)
    assert prior.mean.shape == (3, 5) and prior.hidden.shape == (3, 128)
    assert torch.all(prior.mean == 0) and torch.all(prior.logvar == 0) and torch.all(prior.hidden == 0)


def test_a_learned_prior_is_the_heads_at_the_zero_hidden_state_and_the_elbo_pulls_it_to_the_standard_normal():
    from training.config import VAEConfig
    from training.vae import elbo_loss, gaussian_kl

    arch = default_architecture("Gridworld")
    agent, _ = make_agent("Gridworld", encoder=replace(arch.encoder, learned_prior=True))
    with torch.no_grad():  # somewhere else than N(0, I), as training moves it
        agent.encoder.mean_head.bias.add_(0.3)
        agent.encoder.logvar_head.bias.sub_(0.2)
    prior = agent.prior(2)
    # Gridworld's heads sit on the GRU directly, so at the zero hidden state they give their biases.
    assert torch.all(prior.hidden == 0) and arch.encoder.layers_after_gru == ()
    torch.testing.assert_close(prior.mean, agent.encoder.mean_head.bias.expand(2, -1))
    torch.testing.assert_close(prior.logvar, agent.encoder.logvar_head.bias.expand(2, -1))
    # A new task starts from it on the deployed path too.
    obs, actions, rewards = random_transitions(agent, 2, 3, seed=1)
    with torch.no_grad():
        started, _ = agent.step(agent.prior(2), obs[0], actions[0], rewards[0], torch.zeros(2, dtype=torch.bool),
                                torch.ones(2, dtype=torch.bool), deterministic=True)
    torch.testing.assert_close(started.mean, prior.mean.detach())
    # The ELBO adds KL(prior || N(0, I)) per trajectory, times kl_weight, over a fixed prior's loss.
    batch = {"prev_obs": torch.roll(obs, 1, 0), "actions": actions, "rewards": rewards, "next_obs": obs}
    config = VAEConfig(subsample_elbos=0, subsample_decodes=0, kl_weight=0.5)
    fixed = Agent(arch, agent.observation_space, agent.action_space)
    fixed.load_state_dict(agent.state_dict())
    learned_loss, _ = elbo_loss(agent, config, batch, torch.Generator().manual_seed(0))
    with torch.no_grad():
        zero = torch.zeros_like(prior.mean[:1])
        prior_kl = gaussian_kl(prior.mean[:1], prior.logvar[:1], zero, zero)[0]
        # The fixed-prior agent's ELBO with its beliefs started from the learned prior instead.
        fixed.encoder.prior = lambda n: agent.encoder.prior(n)
        fixed_loss, _ = elbo_loss(fixed, config, batch, torch.Generator().manual_seed(0))
    torch.testing.assert_close(learned_loss.detach(), fixed_loss + 0.5 * prior_kl)
    learned_loss.backward()
    assert agent.encoder.mean_head.bias.grad.abs().sum() > 0


@pytest.mark.parametrize("env_id", ["HalfCheetahDir", "Gridworld"])
def test_stepwise_filtering_equals_the_sequence_pass(env_id):
    agent, _ = make_agent(env_id)
    obs, actions, rewards = random_transitions(agent, batch=4, steps=12)
    with torch.no_grad():
        encoded = torch.stack([agent.encoder_action(a) for a in actions])
        seq = agent.encoder.sequence(agent.prior(4), encoded, rewards[..., None], obs)
        belief = agent.prior(4)
        for t in range(12):
            belief = agent.update_belief(belief, actions[t], rewards[t], obs[t])
            torch.testing.assert_close(belief.mean, seq[t].mean)
            torch.testing.assert_close(belief.logvar, seq[t].logvar)
    assert not torch.allclose(seq[0].mean, seq[-1].mean)


def test_step_masks_reset_keep_and_update_per_environment():
    agent, _ = make_agent("HalfCheetahDir")
    obs, actions, rewards = random_transitions(agent, batch=3, steps=3)
    with torch.no_grad():
        belief = agent.prior(3)
        for t in range(2):
            belief, _ = agent.step(belief, obs[t], actions[t], rewards[t], torch.ones(3, dtype=torch.bool),
                                   torch.zeros(3, dtype=torch.bool), True)
        is_transition = torch.tensor([True, False, False])
        new_task = torch.tensor([False, False, True])
        after, out = agent.step(belief, obs[2], actions[2], rewards[2], is_transition, new_task, True)
        updated = agent.update_belief(belief, actions[2], rewards[2], obs[2])
    torch.testing.assert_close(after.mean[0], updated.mean[0])  # transition: filtered
    torch.testing.assert_close(after.mean[1], belief.mean[1])  # episode start: kept
    assert torch.all(after.mean[2] == 0) and torch.all(after.hidden[2] == 0)  # new task: prior
    assert out.action.shape == (3, 6) and out.value.shape == (3,) and out.log_prob.shape == (3,)


def test_policy_heads_deterministic_and_sampled():
    cheetah, _ = make_agent("HalfCheetahDir")
    grid, _ = make_agent("Gridworld")
    with torch.no_grad():
        obs = torch.randn(5, 20)
        a1 = cheetah.act(obs, cheetah.prior(5), deterministic=True).action
        a2 = cheetah.act(obs, cheetah.prior(5), deterministic=True).action
        s = cheetah.act(obs, cheetah.prior(5), deterministic=False).action
        assert torch.equal(a1, a2) and not torch.equal(a1, s)
        assert torch.all(a1.abs() <= 1)  # squashed mean (thesis: norm_actions_pre_sampling)
        out = grid.act(torch.randn(5, 2), grid.prior(5), deterministic=False)
        assert out.action.dtype == torch.long and out.action.shape == (5,)
        assert torch.all((out.action >= 0) & (out.action < 5))
        assert torch.all(out.log_prob <= 0)


@pytest.mark.parametrize("separate", [False, True])
def test_with_a_separate_critic_the_value_loss_leaves_the_actor_alone(separate):
    arch = default_architecture("TreasureMountain")
    agent, env = make_agent("TreasureMountain", policy=replace(arch.policy, separate_critic=separate))
    obs, features = torch.randn(8, env.observation_spec.size), torch.randn(8, agent.arch.policy_condition_size)
    _, value = agent.policy(obs, features)
    value.pow(2).mean().backward()
    actor_grads = [p.grad for p in agent.policy.trunk.parameters()]
    if separate:  # the embeddings are shared, as in the thesis's code; the actor's layers are not
        assert all(g is None for g in actor_grads)
        assert all(p.grad.abs().sum() > 0 for p in agent.policy.critic_trunk.parameters())
    else:
        assert agent.policy.critic_trunk is None and all(g.abs().sum() > 0 for g in actor_grads)


def test_the_policys_tanh_is_tanh_with_tanhs_gradients():
    x = torch.linspace(-20.0, 20.0, 40_001, requires_grad=True)
    y = fast_tanh.tanh(x)
    assert (y - torch.tanh(x)).abs().max() < 3e-7
    grad = torch.randn(x.shape, generator=torch.Generator().manual_seed(0))
    (ours,) = torch.autograd.grad(y, x, grad)
    (theirs,) = torch.autograd.grad(torch.tanh(x), x, grad)
    assert torch.allclose(ours, theirs, atol=2e-6)
    wide = torch.randn(4, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradgradcheck(fast_tanh.tanh, wide)
    policy = make_agent("HalfCheetahDir")[0].policy
    assert any(isinstance(m, fast_tanh.Tanh) for m in policy.modules())


def test_running_normaliser_matches_numpy_statistics():
    norm = RunningNormaliser(3)
    data = np.random.default_rng(0).normal(loc=[1, -2, 5], scale=[0.5, 3, 1], size=(1000, 3))
    for chunk in np.split(data, 10):
        norm.update(torch.as_tensor(chunk))
    assert norm.mean.numpy() == pytest.approx(data.mean(0), rel=1e-6)
    assert norm.var.numpy() == pytest.approx(data.var(0), rel=1e-6)
    z = norm(torch.as_tensor(data[:5], dtype=torch.float32)).numpy()
    assert z == pytest.approx((data[:5] - data.mean(0)) / data.std(0), abs=1e-4)


def test_space_spec_round_trip_and_mismatch_reasons():
    spec = SpaceSpec.box(["a", "b"], [-1, -np.inf], [1, np.inf])
    assert SpaceSpec.from_dict(spec.to_dict()) == spec
    other = SpaceSpec.box(["a", "c"], -1, 1)
    assert spec.mismatches(other, "observation") == [
        "observation element names differ: expected 2, got 2; first difference at element 1: expected 'b', got 'c'"]
    assert SpaceSpec.discrete(["x", "y"]).mismatches(spec, "action") == ["action space is box, expected discrete"]
    with pytest.raises(ValueError):
        SpaceSpec.box(["a", "a"], 0, 1)


def test_normalised_actions_map_minus_one_to_one_onto_the_action_box():
    env = make_env("TreasureMountain")  # steps of at most 0.1 per axis
    arch = default_architecture("TreasureMountain")
    normalised, raw = (Agent(replace(arch, policy=replace(arch.policy, normalised_actions=flag)), env.observation_spec,
                             env.action_spec) for flag in (True, False))
    policy_output = torch.tensor([[-2.0, 0.5], [1.0, -0.05]])
    torch.testing.assert_close(normalised.applied_action(policy_output), torch.tensor([[-0.1, 0.05], [0.1, -0.005]]))
    torch.testing.assert_close(raw.applied_action(policy_output), torch.tensor([[-0.1, 0.1], [0.1, -0.05]]))
    unbounded = SpaceSpec.box(["a"], -np.inf, np.inf)
    with pytest.raises(ValueError, match="finite bounds"):
        Agent(replace(arch, policy=replace(arch.policy, normalised_actions=True)), env.observation_spec, unbounded)


@pytest.mark.parametrize("env_id, variant", [
    ("Gridworld", None), ("HalfCheetahDir", None), ("SparsePointRobot", None), ("MultiStageGridworld", None),
    ("HalfCheetahDir", "vae_normalised_states"), ("SparsePointRobot", "normalised_actions"),
    ("TreasureMountain", "separate_critic"), ("Gridworld", "learned_prior"), ("GameOfChicken", "meliba"),
    ("GameOfChicken", "liom"), ("GameOfChicken", "average"), ("Gridworld", "three_gru_layers")])
def test_the_numpy_deployment_step_equals_the_pytorch_one(env_id, variant):
    from training.config import default_config

    arch = default_architecture(env_id)
    meliba = default_config(env_id, variant).architecture if variant in ("meliba", "liom", "average") else None
    options = {"vae_normalised_states": {"vae_normalised_states": True},
               "normalised_actions": {"policy": replace(arch.policy, normalised_actions=True)},
               "separate_critic": {"policy": replace(arch.policy, separate_critic=True)},
               "learned_prior": {"encoder": replace(arch.encoder, learned_prior=True)},
               "three_gru_layers": {"encoder": replace(arch.encoder, gru_layers=3)},
               **{name: {"encoder": meliba.encoder, "reward_decoder": None, "action_decoder": meliba.action_decoder,
                         "belief_input": meliba.belief_input}
                  for name in ("meliba", "liom", "average") if meliba}}.get(variant, {})
    agent, _ = make_agent(env_id, seed=4, **options)
    with torch.no_grad():  # non-trivial normaliser statistics, so that they are part of the check
        agent.obs_normaliser.update(torch.randn(50, agent.observation_space.size) * 3 + 1)
        if agent.arch.policy_condition_size:  # the average policy has no belief input
            agent.belief_normaliser.update(torch.randn(50, agent.arch.policy_condition_size) * 2)
    step = NumpyStep(agent)
    predict_reward = None if agent.reward_decoder is None else NumpyRewardPrediction(agent, step)
    obs, actions, rewards = random_transitions(agent, 1, 12, seed=3)
    with torch.no_grad():
        belief, numpy_belief = agent.prior(1), step.prior
    for t in range(12):
        is_transition, new_task = t % 4 != 0, t == 8  # updates, keeps, a new task
        previous_mean = belief.mean
        with torch.no_grad():
            belief, out = agent.step(belief, obs[t], actions[t], rewards[t], torch.tensor([is_transition]),
                                     torch.tensor([new_task]), True)
        *numpy_belief, action = step(tuple(numpy_belief), obs[t, 0].numpy(), actions[t].numpy().reshape(-1),
                                     float(rewards[t, 0]), is_transition, new_task)
        expected = agent.applied_action(out.action).numpy().reshape(-1)
        assert action.dtype == expected.dtype
        np.testing.assert_allclose(action, expected, rtol=0, atol=1e-5)
        for torch_part, numpy_part in zip((belief.hidden, belief.mean, belief.logvar), numpy_belief):
            assert numpy_part.dtype == np.float32
            np.testing.assert_allclose(numpy_part, torch_part[0].numpy(), rtol=0, atol=1e-5)
        if predict_reward is None:  # MeLIBA's: its decoder predicts the other agent, in training only
            continue
        with torch.no_grad():
            reward = agent.reward_decoder(previous_mean, agent.vae_states(obs[t - 1]), agent.encoder_action(actions[t]),
                                          agent.vae_states(obs[t]))
        numpy_reward = predict_reward(previous_mean[0].numpy(), obs[t - 1, 0].numpy(),
                                      actions[t].numpy().reshape(-1), obs[t, 0].numpy())
        assert numpy_reward == pytest.approx(float(reward[0]), abs=1e-5)


def test_the_numpy_step_saturates_its_gates_without_overflow():
    agent, _ = make_agent("MultiStageGridworld", seed=4)
    with torch.no_grad():
        agent.encoder.gru.weight_ih_l0.mul_(1e3)  # every gate far into its flat ends
    step = NumpyStep(agent)
    obs, actions, _ = random_transitions(agent, 1, 2, seed=3)
    reward = torch.full((1,), 100.0)  # G3's reward
    with torch.no_grad():
        belief, _ = agent.step(agent.prior(1), obs[1], actions[1], reward, torch.tensor([True]),
                               torch.tensor([False]), True)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        *numpy_belief, _ = step(tuple(step.prior), obs[1, 0].numpy(), actions[1].numpy().reshape(-1), 100.0,
                                True, False)
    for torch_part, numpy_part in zip((belief.hidden, belief.mean, belief.logvar), numpy_belief):
        np.testing.assert_allclose(numpy_part, torch_part[0].numpy(), rtol=0, atol=1e-5)


def test_the_numpy_step_refuses_what_it_cannot_run():
    agent, env = make_agent("HalfCheetahDir")
    oracle = Agent(replace(default_architecture("HalfCheetahDir"), oracle_task_dim=1), env.observation_spec,
                   env.action_spec)
    with pytest.raises(ValueError, match="oracle"):
        NumpyStep(oracle)
    agent.policy.trunk[1] = torch.nn.ELU()
    with pytest.raises(TypeError, match="ELU"):
        NumpyStep(agent)


@pytest.mark.parametrize("env_id", ["Gridworld", "HalfCheetahDir"])
def test_the_online_agent_samples_in_pytorch_on_the_same_belief(env_id):
    """Sampled acting (PyTorch) and deterministic acting (NumPy) filter the same belief when fed the
    same applied actions; only the actions differ."""
    from fastadapt_ros.online_agent import OnlineAgent
    from fastadapt_ros.wire_format import Transition, encode_transition, transition_label

    agent, env = make_agent(env_id, seed=2)
    label = transition_label(env.observation_spec.names)
    sampled, mean_acting = OnlineAgent(agent, deterministic=False), OnlineAgent(agent)
    obs, actions, rewards = random_transitions(agent, 1, 10, seed=5)
    differ = 0
    for t in range(10):
        data = encode_transition(Transition(t, 0, 0, t, float(rewards[t, 0]), False, False, t == 0, t == 0,
                                            obs[t, 0].numpy()))
        prev = None if t == 0 else actions[t - 1].numpy()
        a, b = sampled.step(label, data, prev), mean_acting.step(label, data, prev)
        np.testing.assert_allclose(a.belief_mean, b.belief_mean, rtol=0, atol=1e-5)
        np.testing.assert_allclose(a.belief_logvar, b.belief_logvar, rtol=0, atol=1e-5)
        np.testing.assert_allclose(sampled.belief.hidden.numpy(), mean_acting.belief.hidden.numpy(), rtol=0, atol=1e-5)
        assert a.action.dtype == np.float64 and a.action.shape == b.action.shape
        if not env.action_spec.is_discrete:
            assert np.all(a.action >= env.action_spec.low) and np.all(a.action <= env.action_spec.high)
        differ += not np.array_equal(a.action, b.action)
    assert differ >= 5
