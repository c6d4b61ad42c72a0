"""CAVIA and MAML in RL: the linear baseline, the inner policy-gradient step, TRPO's trust region,
the outer gradient through the inner step, and a short run through ``training.meta_train``."""
from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from fastadapt_ros import linear_baseline
from fastadapt_ros.checkpoint import CheckpointError, load_checkpoint, load_context_policy
from fastadapt_ros.context_policy import ContextPolicy, ContextPolicyArchitecture, Episodes
from training.gradient_meta_rl import (
    GradientMetaConfig, GradientMetaTrainer, default_gradient_config, evaluation_trainer,
)
from training.trpo import TRPOConfig, conjugate_gradient, kl_hessian_vector_product, mean_kl, trpo_step


def random_episodes(tasks=2, rollouts=3, steps=5, obs_size=2, action_size=2, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return Episodes(torch.randn(tasks, rollouts, steps, obs_size, generator=g, dtype=dtype),
                    torch.randn(tasks, rollouts, steps, action_size, generator=g, dtype=dtype),
                    torch.randn(tasks, rollouts, steps, generator=g, dtype=dtype))


def tiny_policy(method: str, context: int, **changes) -> ContextPolicy:
    torch.manual_seed(0)
    arch = ContextPolicyArchitecture(method=method, context_size=context, hidden=(8,), inner_lr=0.5, **changes)
    return ContextPolicy(arch, 2, 2).double()


def test_the_baseline_is_each_tasks_least_squares_fit_of_its_returns():
    episodes = random_episodes(steps=7)
    values = linear_baseline.fitted_values(episodes.obs, episodes.rewards, 0.9)
    for task in range(2):
        phi = linear_baseline.features(episodes.obs[task]).reshape(-1, 8).numpy()
        returns = linear_baseline.discounted_returns(episodes.rewards[task], 0.9).reshape(-1).numpy()
        coefficients = np.linalg.solve(phi.T @ phi + 1e-5 * np.eye(8), phi.T @ returns)
        np.testing.assert_allclose(values[task].reshape(-1).numpy(), phi @ coefficients, rtol=1e-6, atol=1e-8)
    # Fitted to other episodes of each task (the outer loss's baseline is the inner step's), evaluated on these.
    other = random_episodes(steps=7, seed=9)
    values = linear_baseline.fitted_values(episodes.obs, episodes.rewards, 0.9, (other.obs, other.rewards))
    for task in range(2):
        phi = linear_baseline.features(other.obs[task]).reshape(-1, 8).numpy()
        returns = linear_baseline.discounted_returns(other.rewards[task], 0.9).reshape(-1).numpy()
        coefficients = np.linalg.solve(phi.T @ phi + 1e-5 * np.eye(8), phi.T @ returns)
        on = linear_baseline.features(episodes.obs[task]).reshape(-1, 8).numpy()
        np.testing.assert_allclose(values[task].reshape(-1).numpy(), on @ coefficients, rtol=1e-6, atol=1e-8)
    rewards = torch.tensor([1.0, 2.0, 3.0])
    assert linear_baseline.discounted_returns(rewards, 0.5).tolist() == [1 + 0.5 * 2 + 0.25 * 3, 2 + 1.5, 3]
    values = torch.tensor([0.5, 1.0, 2.0])
    # λ = 1: the advantage is the return minus the value; λ = 0: the one-step TD error.
    assert linear_baseline.gae(rewards, values, 0.5, 1.0).tolist() == pytest.approx([2.75 - 0.5, 3.5 - 1, 3 - 2])
    assert linear_baseline.gae(rewards, values, 0.5, 0.0).tolist() == pytest.approx([1 + 0.5 - 0.5, 2 + 1 - 1, 1])


@pytest.mark.parametrize("method,context", [("cavia", 3), ("maml", 1)])
def test_the_inner_step_follows_the_finite_difference_gradient_of_the_policy_gradient_loss(method, context):
    policy = tiny_policy(method, context)
    episodes = random_episodes()
    start, start_context = policy.start(2)
    parameters, adapted = policy.adapted_parameters(episodes, start, start_context)
    adapted = adapted.detach()
    losses = policy.task_losses(episodes)
    eps = 1e-6
    base = start_context.detach()
    for task in range(2):
        bump = torch.zeros_like(base)
        bump[task, 0] = eps
        with torch.no_grad():
            slope = (losses(start, base + bump) - losses(start, base - bump))[task] / (2 * eps)
        assert float(adapted[task, 0]) == pytest.approx(float(base[task, 0] - 0.5 * slope), abs=1e-7)
    if method == "cavia":  # the weights and the standard deviation are the policy's own, untouched
        assert all(p is q for p, q in zip(parameters, [*policy.network.weights(), policy.log_std]))
    else:  # every task moved its own copy of every weight, the log standard deviation included
        assert parameters[0].shape == (2, *policy.network.layers[0].weight.shape)
        assert parameters[-1].shape == (2, 2) and not torch.equal(parameters[-1][0], parameters[-1][1])


def test_steps_after_the_first_take_the_later_step_size():
    """MAML's test-time steps after the first take half the step (later_lr_factor), its weights too."""
    policy = tiny_policy("maml", 1, later_lr_factor=0.5)
    episodes = random_episodes()
    start, context = policy.start(2)
    first, first_context = policy.adapted_parameters(episodes, start, context)
    later, later_context = policy.adapted_parameters(episodes, start, context, step=1)
    torch.testing.assert_close(later_context - context, 0.5 * (first_context - context))
    torch.testing.assert_close(later[0] - start[0], 0.5 * (first[0] - start[0]))


def test_the_outer_gradient_goes_through_the_inner_policy_gradient_step():
    policy = tiny_policy("cavia", 2)
    before, after = random_episodes(seed=1), random_episodes(seed=2)

    def outer():
        start, context = policy.start(2)
        parameters, context = policy.adapted_parameters(before, start, context, create_graph=True)
        return policy.distribution(parameters, context, after.obs.flatten(1, 2)).log_prob(
            after.actions.flatten(1, 2)).sum(-1).mean()

    weight = policy.network.layers[0].weight
    column = weight.shape[1] - 1  # a weight from the context into the network
    gradient = torch.autograd.grad(outer(), weight)[0][3, column]
    eps = 1e-6
    with torch.no_grad():
        weight[3, column] += eps
    up = outer().detach()
    with torch.no_grad():
        weight[3, column] -= 2 * eps
    down = outer().detach()
    assert abs(float(gradient)) > 1e-6
    assert float(gradient) == pytest.approx(float((up - down) / (2 * eps)), rel=1e-5)


def test_conjugate_gradient_solves_a_positive_definite_system():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(6, 6, generator=g, dtype=torch.float64)
    matrix = a @ a.T + 0.5 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(6, generator=g, dtype=torch.float64)
    torch.testing.assert_close(conjugate_gradient(lambda v: matrix @ v, b, iterations=6), torch.linalg.solve(matrix, b))


def test_trpo_improves_the_surrogate_within_the_kl_constraint():
    torch.manual_seed(0)
    mean = torch.nn.Parameter(torch.zeros(3, dtype=torch.float64))
    target = torch.tensor([3.0, -2.0, 1.0], dtype=torch.float64)
    old = torch.distributions.Normal(mean.detach().clone(), 1.0)

    def surrogate():
        return ((mean - target) ** 2).sum()

    def distribution():
        return torch.distributions.Normal(mean, torch.ones_like(mean))

    before = float(surrogate().detach())
    config = TRPOConfig(max_kl=0.01)
    step = trpo_step([mean], surrogate, distribution, old, config)
    assert 0 < step.kl <= config.max_kl and step.step_fraction > 0
    assert float(surrogate().detach()) == pytest.approx(before - step.improvement) and step.improvement > 0
    # The full step sits on the trust region's edge: for unit Gaussians the mean KL is |Δμ|² / (2 · 3).
    assert float((mean.detach() ** 2).mean() / 2) == pytest.approx(step.kl)
    assert step.kl == pytest.approx(config.max_kl * step.step_fraction ** 2, rel=1e-3)


@pytest.mark.parametrize("method,context,learn_std", [("cavia", 2, True), ("cavia", 2, False), ("maml", 1, True)])
def test_the_fisher_product_is_the_kl_hessian_through_the_inner_step(method, context, learn_std):
    """At the old policy the Gauss-Newton product equals differentiating the mean KL twice, its
    path through the second-order inner step included."""
    policy = tiny_policy(method, context, learn_std=learn_std)
    with torch.no_grad():
        policy.log_std.uniform_(-0.5, 0.5)  # standard deviations that differ per action dimension
    before, after = random_episodes(seed=1), random_episodes(seed=2)
    obs = after.obs.flatten(1, 2)

    def distribution():
        start, start_context = policy.start(2)
        parameters, adapted = policy.adapted_parameters(before, start, start_context, create_graph=True)
        return policy.distribution(parameters, adapted, obs)

    current = distribution()
    old = torch.distributions.Normal(current.mean.detach(), current.scale.detach())
    parameters = list(policy.parameters())
    kl_gradient = torch.nn.utils.parameters_to_vector(
        torch.autograd.grad(mean_kl(distribution(), old), parameters, create_graph=True))
    product = kl_hessian_vector_product(parameters, distribution, old)
    g = torch.Generator().manual_seed(3)
    for _ in range(3):
        vector = torch.randn(kl_gradient.shape, generator=g, dtype=torch.float64)
        exact = torch.nn.utils.parameters_to_vector(torch.autograd.grad(kl_gradient @ vector, parameters,
                                                                        retain_graph=True))
        assert float(exact.norm()) > 1e-3
        torch.testing.assert_close(product(vector), exact, rtol=1e-8, atol=1e-10)


def test_the_thesis_settings():
    nav = default_gradient_config("Navigation2D", "cavia")
    assert (nav.tasks_per_batch, nav.policy.rollouts_per_step, nav.policy.context_size, nav.policy.hidden,
            nav.policy.inner_lr, nav.iterations) == (20, 20, 5, (100, 100), 1.0, 500)
    cheetah = default_gradient_config("HalfCheetahVel", "cavia")
    assert (cheetah.tasks_per_batch, cheetah.policy.context_size, cheetah.policy.inner_lr) == (40, 50, 10.0)
    maml = default_gradient_config("HalfCheetahDir", "maml")
    assert (maml.policy.method, maml.policy.context_size, maml.policy.inner_lr, maml.policy.later_lr_factor) == (
        "maml", 0, 0.1, 0.5)
    assert nav.policy.later_lr_factor == cheetah.policy.later_lr_factor == 0.5
    assert GradientMetaConfig.from_dict(json.loads(nav.to_json())) == nav
    with pytest.raises(ValueError, match="unknown env"):
        default_gradient_config("Nowhere", "cavia")


def small(config: GradientMetaConfig, **changes) -> GradientMetaConfig:
    return replace(config, tasks_per_batch=3, eval_tasks=3, eval_steps=2, eval_interval=2, num_threads=1,
                   policy=replace(config.policy, rollouts_per_step=4, hidden=(16,)), **changes)


def test_the_layers_start_as_pytorch_or_as_the_thesis_code_initialises_them():
    config = default_gradient_config("Navigation2D", "cavia")
    xavier = GradientMetaTrainer(small(config, weight_init="xavier")).policy.network.layers
    for layer in xavier:  # Xavier-uniform weights, zero biases
        fan_out, fan_in = layer.weight.shape
        bound = math.sqrt(6 / (fan_in + fan_out))
        assert not layer.bias.any() and 0.8 * bound < float(layer.weight.detach().abs().max()) <= bound
    pytorch = GradientMetaTrainer(small(config, weight_init="pytorch")).policy.network.layers
    assert all(layer.bias.any() for layer in pytorch)
    with pytest.raises(ValueError, match="weight_init must be pytorch or xavier"):
        GradientMetaTrainer(small(config, weight_init="he"))


def test_a_linear_context_network_is_affine_and_its_checkpoint_says_so(tmp_path):
    from fastadapt_ros.checkpoint import save_checkpoint

    config = small(default_gradient_config("HalfCheetahDir", "cavia"))
    config = replace(config, policy=replace(config.policy, activation="identity", hidden=(16, 16)))
    x = torch.randn(1, 3, 20)

    def curvature(network):  # f(2x) - 2 f(x) + f(0): zero for an affine network
        weights, context = network.start(1)
        return network.apply(weights, 2 * x, context) - 2 * network.apply(weights, x, context) + \
            network.apply(weights, 0 * x, context)

    trainer = GradientMetaTrainer(config)
    assert curvature(trainer.policy.network).abs().max() < 1e-5
    relu = GradientMetaTrainer(replace(config, policy=replace(config.policy, activation="relu")))
    assert curvature(relu.policy.network).abs().max() > 1e-3
    path = save_checkpoint(tmp_path / "linear.safetensors", trainer.policy, trainer.checkpoint_info(best=False))
    policy, info = load_context_policy(path)
    assert info.architecture.activation == "identity" and curvature(policy.network).abs().max() < 1e-5
    with pytest.raises(ValueError, match="activation must be one of relu, tanh, identity, got 'sigmoid'"):
        GradientMetaTrainer(replace(config, policy=replace(config.policy, activation="sigmoid")))


def test_a_short_cavia_run_through_meta_train_keeps_its_best_agent_and_resumes(tmp_path, capsys):
    from training.meta_train import main

    run = tmp_path / "run"
    sets = ["tasks_per_batch=3", "eval_tasks=3", "eval_steps=2", "eval_interval=2", "num_threads=1",
            "policy.rollouts_per_step=4", "policy.hidden=[16]", "save_period_s=0", "snapshot_interval=2"]
    main(["--env", "Navigation2D", "--algorithm", "cavia", "--out", str(run), "--set", "iterations=4",
          *sum((["--set", s] for s in sets), [])])
    rows = [row.split(",") for row in (run / "progress.csv").read_text().splitlines()]
    assert len(rows) == 5 and "eval/after_2_steps" in rows[0]
    policy, info = load_context_policy(run / "agent.safetensors")
    assert info.algorithm == "cavia" and info.architecture.rollouts_per_step == 4
    per_iteration = 2 * 3 * 4 * 100  # before and after, 3 tasks, 4 rollouts, 100 steps
    # Kept: the evaluated iteration (2 or 4) whose return after its one trained inner step was best.
    after_one_step = rows[0].index("eval/after_1_steps")
    best = max((2, 4), key=lambda i: float(rows[i][after_one_step]))
    assert rows[1][after_one_step] == "" and info.frames == best * per_iteration
    assert info.extra["best_adapted_eval_return"] == pytest.approx(float(rows[best][after_one_step]))
    last, last_info = load_context_policy(run / "last.safetensors")
    assert last_info.frames == 4 * per_iteration
    # Snapshots of the agent as it was every snapshot_interval iterations, the latest the last one.
    assert sorted(p.name for p in (run / "snapshots").iterdir()) == [
        f"agent-{2 * per_iteration}.safetensors", f"agent-{4 * per_iteration}.safetensors"]
    snapshot, snapshot_info = load_context_policy(run / "snapshots" / f"agent-{4 * per_iteration}.safetensors")
    assert snapshot_info.frames == 4 * per_iteration
    assert all(torch.equal(a, b) for a, b in zip(snapshot.state_dict().values(), last.state_dict().values()))
    # Before any evaluation (a save on a signal) the agent kept is the latest, and says so.
    trainer = GradientMetaTrainer(GradientMetaConfig.from_dict(info.training_config))
    trainer.iterate()
    assert trainer.checkpoint_info(best=True).frames == per_iteration
    assert trainer.checkpoint_info(best=True).extra == {}
    # training.evaluate reports on other new tasks than those that chose the kept agent.
    chose = GradientMetaTrainer(GradientMetaConfig.from_dict(info.training_config)).test_tasks
    assert not np.isin(evaluation_trainer(info, 3, 1, 0).test_tasks, chose).any()
    with pytest.raises(CheckpointError, match="a cavia checkpoint, which adapts by gradient steps"):
        load_checkpoint(run / "agent.safetensors")
    from training.evaluate import main as evaluate

    evaluate([str(run / "agent.safetensors"), "--tasks", "2", "--steps", "1"])
    out = capsys.readouterr().out
    assert "2 new tasks, 4 episodes" in out and "after 1 step(s): return" in out
    assert "lr 1 (0.5 after the first)" in out
    # A test-time choice of the later steps' size, said in the report; the default is the checkpoint's.
    evaluate([str(run / "agent.safetensors"), "--tasks", "2", "--steps", "2", "--later-lr-factor", "1"])
    assert "lr 1 (1 after the first)" in capsys.readouterr().out
    from training.carry_run import carry_run

    carry_run(run, tmp_path / "carried")  # to another machine: carried whole, it has no buffers
    run = tmp_path / "carried"
    main(["--resume", str(run), "--set", "iterations=5"])
    rows = (run / "progress.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3", "4", "5"]
    assert "resuming" in capsys.readouterr().out
    for argv, message in ((["--env", "Navigation2D", "--algorithm", "maml", "--table", "b4"], "--table is for"),
                          (["--env", "Navigation2D", "--algorithm", "cavia", "--set", "policy.width=3"],
                           "unknown config field")):
        with pytest.raises(SystemExit) as stop:
            main(argv + ["--out", str(tmp_path / "other")])
        assert stop.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.parametrize("method", ["cavia", "maml"])
def test_the_trainers_outer_step_is_second_order_unless_asked_otherwise(method):
    """One iteration from the same seed moves the policy differently at first and second order:
    the surrogate and KL the trainer hands TRPO go through the inner step."""
    config = small(default_gradient_config("Navigation2D", method), iterations=1)
    moved = {}
    for first_order in (False, True):
        trainer = GradientMetaTrainer(replace(config, first_order=first_order))
        start = [p.detach().clone() for p in trainer.policy.parameters()]
        stats = trainer.iterate()
        assert stats["trpo/step_fraction"] > 0
        moved[first_order] = torch.cat([(p.detach() - s).flatten() for p, s in zip(trainer.policy.parameters(), start)])
    assert not torch.allclose(moved[False], moved[True])
    returns = trainer.evaluate(steps=2)
    assert returns.shape == (3, 3) and np.isfinite(returns).all()


def test_meta_training_makes_the_inner_step_pay_more():
    """After a few iterations on 2D navigation the inner step on the test tasks gains more return
    than the same step gains for the untrained policy."""
    config = small(default_gradient_config("Navigation2D", "cavia"), iterations=6)
    config = replace(config, policy=replace(config.policy, rollouts_per_step=10), tasks_per_batch=10, eval_tasks=10)
    trainer = GradientMetaTrainer(config)
    untrained = trainer.evaluate(steps=1)
    for _ in range(config.iterations):
        trainer.iterate()
    trained = trainer.evaluate(steps=1)
    assert trained[1].mean() - trained[0].mean() > untrained[1].mean() - untrained[0].mean()
    assert trained[1].mean() > untrained[1].mean()


@pytest.mark.parametrize("method", ["cavia", "maml"])
def test_the_deployed_adaptation_takes_the_trainers_step_on_the_same_episodes(method):
    """Fed one step at a time, as a policy node feeds it, each task's episodes give the context
    (and MAML's weights) that the trainer's batched inner step gives."""
    from fastadapt_ros.context_adaptation import ContextAdaptation

    config = small(default_gradient_config("Navigation2D", method))
    config = replace(config, policy=replace(config.policy, inner_steps=1, context_size=2))
    trainer = GradientMetaTrainer(config)
    policy, sampler = trainer.policy, trainer.sampler
    start, context = policy.start(config.tasks_per_batch)
    tasks = trainer.test_tasks[:config.tasks_per_batch]
    episodes = sampler.sample(policy, tasks, start, context, torch.Generator().manual_seed(5))
    batched, batched_context = policy.adapted_parameters(episodes, start, context)
    for task in range(config.tasks_per_batch):
        deployed = ContextAdaptation(policy, deterministic_after_adapting=True)
        deployed.record(episodes.obs[task, 0, 0].numpy(), episodes.actions[task, 0, 0].numpy(), 0.0)
        assert deployed.end_episode() is None  # an episode joined mid-way is dropped, not learnt from
        updates = []
        for rollout in range(config.policy.rollouts_per_step):
            if rollout == 1:  # one of another length than the batch's first is dropped too
                deployed.begin_episode()
                deployed.record(episodes.obs[task, 0, 0].numpy(), episodes.actions[task, 0, 0].numpy(), 0.0)
                assert deployed.end_episode() is None
            deployed.begin_episode()
            for t in range(sampler.horizon):
                deployed.record(episodes.obs[task, rollout, t].numpy(), episodes.actions[task, rollout, t].numpy(),
                                float(episodes.rewards[task, rollout, t]))
            updates.append(deployed.end_episode())
        assert updates[:-1] == [None] * (config.policy.rollouts_per_step - 1)
        update = updates[-1]
        np.testing.assert_allclose(update.context, batched_context[task].detach().numpy(), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(update.returns_before, episodes.rewards[task].sum(-1).numpy(), rtol=1e-6)
        if method == "maml":
            for mine, theirs in zip(deployed.parameters, batched):
                np.testing.assert_allclose(mine[0].numpy(), theirs[task].detach().numpy(), rtol=1e-5, atol=1e-6)
            assert update.weight_change > 0
        else:
            assert update.weight_change == 0.0
        assert deployed.done_adapting
        obs = episodes.obs[task, 0, 3].numpy()
        mean = policy.distribution(deployed.parameters, deployed.context, torch.as_tensor(obs)[None, None]).mean
        np.testing.assert_array_equal(deployed.act(obs), mean.detach().reshape(-1).numpy())
        deployed.begin_episode()
        for t in range(sampler.horizon):  # after the last inner step nothing more is collected
            deployed.record(obs, np.zeros(2), 0.0)
        assert deployed.end_episode() is None and deployed.steps_taken == 1 and deployed.dropped_episodes == 2
        deployed.new_task()
        assert deployed.steps_taken == 0 and not deployed.context.any()


def stream_of(env, tasks: int, episodes: int, act):
    """Run ``act(label, data) -> applied action`` on a Navigation2D BAMDP as a sim node would:
    the wire messages, each with the action applied before it (None at an episode start)."""
    from sim_bridge.bamdp import MultiEpisodeEnv
    from fastadapt_ros.wire_format import Transition, encode_transition, transition_label

    bamdp, label = MultiEpisodeEnv(env, episodes, seed=3), transition_label(env.observation_spec.names)
    messages, step = [], 0
    result = bamdp.start_task()
    for _ in range(tasks * episodes):
        prev = None
        while True:
            tr = Transition(step, result.task_index, result.episode, result.t, result.reward, result.terminated,
                            result.truncated, result.episode_start, result.new_task, result.obs, stream=7)
            data = encode_transition(tr)
            messages.append((data, prev))
            action = act(label, data, prev)
            step += 1
            if result.done:
                break
            result, prev = bamdp.step(action), action
        result = bamdp.next_episode()
    return label, messages


def context_agent(method: str, seed: int = 4):
    from fastadapt_ros.online_agent import ContextOnlineAgent
    from sim_bridge.registry import make_env

    env = make_env("Navigation2D")
    torch.manual_seed(0)
    arch = ContextPolicyArchitecture(method=method, context_size=2 if method == "cavia" else 1, hidden=(16,),
                                     inner_lr=0.5, rollouts_per_step=3)
    policy = ContextPolicy(arch, 2, 2)
    return env, ContextOnlineAgent(policy, env.observation_spec, env.action_spec, deterministic=True, seed=seed)


@pytest.mark.parametrize("method", ["cavia", "maml"])
def test_a_context_agent_on_a_stream_takes_the_trainers_inner_step_on_its_episodes(method):
    """Fed wire transitions and the actions applied before them (a behaviour not its own), the
    agent takes, at the end of each task's third episode, the inner step the trainer takes on
    those episodes; it starts each task from the initial context and acts adapted after."""
    env, online = context_agent(method)
    rng = np.random.default_rng(0)
    taken, outputs, episodes = [], [], {}

    def act(label, data, prev):
        out = online.step(label, data, prev_action=prev)
        update = online.finish_step()
        outputs.append((out, update))
        tr = out.transition
        if not tr.episode_start and tr.episode < 3:
            episodes.setdefault((tr.task, tr.episode), []).append((last_obs[0], prev, tr.reward))
        last_obs[0] = tr.obs.astype(np.float32)
        action = rng.uniform(-0.1, 0.1, size=2).astype(np.float32)
        taken.append(action)
        return action

    last_obs = [None]
    stream_of(env, tasks=2, episodes=4, act=act)
    policy = online.policy
    updates = [(out.transition, update) for out, update in outputs if update is not None]
    assert [(tr.task, tr.episode, tr.truncated) for tr, _ in updates] == [(0, 2, True), (1, 2, True)]
    starts = [out for out, _ in outputs if out.transition.new_task]
    assert len(starts) == 2 and all(out.context is not None and not out.context.any() for out in starts)
    adapted = {}
    for task, (tr, update) in enumerate(updates):
        batch = [episodes[(task, e)] for e in range(3)]
        recorded = Episodes(*(torch.as_tensor(np.array([[[step[i] for step in episode] for episode in batch]]),
                                              dtype=torch.float32) for i in range(3)))
        start, context = policy.start(1)
        expected, expected_context = policy.adapted_parameters(recorded, start, context)
        np.testing.assert_allclose(update.context, expected_context[0].detach().numpy(), rtol=1e-5, atol=1e-6)
        assert (update.weight_change > 0) == (method == "maml")
        np.testing.assert_allclose(update.returns_before, recorded.rewards.sum(-1)[0].numpy(), rtol=1e-6)
        adapted[task] = (expected, expected_context)
    # After each task's step, its fourth episode acts with the adapted mean (clipped to the box).
    for task in (0, 1):
        after = next(out for out, _ in outputs if out.transition.task == task and out.transition.episode == 3)
        obs = torch.as_tensor(after.transition.obs, dtype=torch.float32)[None, None]
        mean = policy.distribution(*adapted[task], obs).mean.detach().reshape(-1).numpy()
        np.testing.assert_allclose(after.action, np.clip(mean, -0.1, 0.1), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(online.adaptation.act(after.transition.obs), mean, rtol=1e-5, atol=1e-7)


def test_a_context_agents_run_replays_alike_from_its_seed_even_from_a_later_task():
    """The agent acts on its own sampled actions; a fresh agent with the same seed, fed the
    recorded transitions and applied actions (as ``fastadapt_ros.replay`` does), samples the
    same actions and takes the same inner steps, also when it starts at the second task."""
    env, online = context_agent("cavia", seed=11)
    run = []

    def act(label, data, prev):
        out = online.step(label, data)
        run.append((out.action, online.finish_step()))
        return out.action

    label, messages = stream_of(env, tasks=2, episodes=4, act=act)
    assert sum(update is not None for _, update in run) == 2
    for first in (0, next(i for i, (data, _) in enumerate(messages) if data[2] == 1)):  # task 1's start
        _, replayed = context_agent("cavia", seed=11)
        for (data, prev), (action, update) in list(zip(messages, run))[first:]:
            out = replayed.step(label, data, prev_action=prev)
            again = replayed.finish_step()
            np.testing.assert_array_equal(out.action, action)
            assert (again is None) == (update is None)
            if update is not None:
                np.testing.assert_array_equal(again.context, update.context)
    # Joined mid-episode, it drops that episode and learns from the task's next three.
    _, joined = context_agent("cavia", seed=11)
    steps = [(joined.step(label, data, prev_action=prev), joined.finish_step()) for data, prev in messages[50:]]
    updates = [out.transition for out, update in steps if update is not None]
    assert [(tr.task, tr.episode) for tr in updates] == [(0, 3), (1, 2)] and joined.dropped_episodes == 1
    _, other_seed = context_agent("cavia", seed=12)
    assert not np.array_equal(other_seed.step(label, messages[0][0]).action, run[0][0])


def test_a_fixed_standard_deviation_stays_and_is_in_the_checkpoint(tmp_path):
    from fastadapt_ros.checkpoint import save_checkpoint
    from training.meta_train import main

    config = small(default_gradient_config("Navigation2D", "cavia"), iterations=1)
    config = replace(config, policy=replace(config.policy, learn_std=False, initial_log_std=-0.3))
    trainer = GradientMetaTrainer(config)
    weights = [p.detach().clone() for p in trainer.policy.network.parameters()]
    assert trainer.iterate()["trpo/step_fraction"] > 0
    assert torch.equal(trainer.policy.log_std, torch.full((2,), -0.3))
    assert not all(torch.equal(a, b) for a, b in zip(weights, trainer.policy.network.parameters()))
    path = save_checkpoint(tmp_path / "fixed.safetensors", trainer.policy, trainer.checkpoint_info(best=False))
    policy, info = load_context_policy(path)
    assert not info.architecture.learn_std and torch.equal(policy.log_std, trainer.policy.log_std)
    with pytest.raises(SystemExit) as stop:
        main(["--env", "Navigation2D", "--algorithm", "maml", "--set", "policy.learn_std=false",
              "--out", str(tmp_path / "maml")])
    assert "error: learn_std=False is for CAVIA: MAML adapts its standard deviation" in str(stop.value.code)


def test_the_context_probes_r2_is_that_of_the_least_squares_line():
    from experiments.navigation_2d.context_vs_goal import linear_fit_r2

    rng = np.random.default_rng(0)
    context = rng.normal(size=(200, 2))
    noise = rng.normal(size=200)
    goals = np.column_stack((2 * context[:, 0] - context[:, 1] + 0.3, context[:, 0] + noise))
    r2 = linear_fit_r2(context, goals)
    assert r2[0] == pytest.approx(1.0)
    assert r2[1] == pytest.approx(1 / (1 + noise.var() / context[:, 0].var()), abs=0.05)  # half explained
