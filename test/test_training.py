"""Training pieces on tiny known cases, and short runs that write checkpoints the node runs."""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.distributions import Normal, kl_divergence

from fastadapt_ros.checkpoint import CheckpointError, load_checkpoint
from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
from training.config import TrainConfig, apply_overrides, default_config
from training.meta_train import RunSetupError, Trainer, train
from training.plots import main as plots_main
from training.ppo import PPO, compute_gae, ppo_loss
from training.vae import elbo_loss, gaussian_kl


def test_kl_of_identical_gaussians_is_zero_and_matches_torch():
    mean, logvar = torch.randn(4, 5), torch.randn(4, 5)
    assert torch.allclose(gaussian_kl(mean, logvar, mean, logvar), torch.zeros(4), atol=1e-6)
    m2, lv2 = torch.randn(4, 5), torch.randn(4, 5)
    expected = kl_divergence(Normal(mean, (0.5 * logvar).exp()), Normal(m2, (0.5 * lv2).exp())).sum(-1)
    assert torch.allclose(gaussian_kl(mean, logvar, m2, lv2), expected, atol=1e-5)


def tiny_vae(env_id="HalfCheetahDir", **vae):
    from fastadapt_ros.agent import Agent
    from sim_bridge.registry import make_env

    config = default_config(env_id)
    config = replace(config, vae=replace(config.vae, subsample_elbos=0, subsample_decodes=0, **vae))
    env = make_env(env_id)
    torch.manual_seed(0)
    agent = Agent(config.architecture, env.observation_spec, env.action_spec)
    decoder = agent.reward_decoder
    steps, batch = 7, 3
    data = {"prev_obs": torch.randn(steps, batch, 20), "actions": torch.rand(steps, batch, 6) * 2 - 1,
            "rewards": torch.randn(steps, batch), "next_obs": torch.randn(steps, batch, 20)}
    return config, agent, decoder, data


def test_elbo_is_the_filtering_kl_chain_plus_whole_trajectory_reconstruction():
    config, agent, decoder, data = tiny_vae()
    loss, stats = elbo_loss(agent, config.vae, data, torch.Generator().manual_seed(5))

    # By hand: posteriors q_0 (prior) .. q_T; every q_t decodes all T rewards.
    steps, batch = data["rewards"].shape
    beliefs = agent.encoder.sequence(agent.prior(batch), data["actions"], data["rewards"][..., None], data["next_obs"])
    means = [agent.prior(batch).mean] + [b.mean for b in beliefs]
    logvars = [agent.prior(batch).logvar] + [b.logvar for b in beliefs]
    kl = sum(gaussian_kl(means[t], logvars[t], means[t - 1], logvars[t - 1]) for t in range(1, steps + 1)).mean()
    noise = torch.randn((steps + 1, batch, 5), generator=torch.Generator().manual_seed(5))
    rec = 0
    for t in range(steps + 1):
        z = means[t] + (0.5 * logvars[t]).exp() * noise[t]
        for j in range(steps):
            prediction = decoder(z, data["prev_obs"][j], data["actions"][j], data["next_obs"][j])
            rec = rec + (prediction - data["rewards"][j]) ** 2
    rec = rec.mean()
    assert stats["vae/kl"] == pytest.approx(kl.item(), rel=1e-5)
    assert stats["vae/reward_reconstruction"] == pytest.approx(rec.item(), rel=1e-5)
    assert loss.item() == pytest.approx(rec.item() + config.vae.kl_weight * kl.item(), rel=1e-5)


def test_kl_gradient_reaches_the_encoder_through_both_posteriors():
    config, agent, decoder, data = tiny_vae(rew_loss_coef=0.0)
    loss, _ = elbo_loss(agent, config.vae, data)
    loss.backward()
    assert agent.encoder.gru.weight_ih_l0.grad.abs().sum() > 0
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in decoder.parameters())


def test_gae_against_hand_computed_values():
    rewards = torch.tensor([[1.0], [2.0], [3.0]])
    values = torch.tensor([[0.5], [1.0], [1.5]])
    last = torch.tensor([2.0])
    ones = torch.ones(3, 1)
    gamma, lam = 0.9, 0.8
    d2 = 3 + 0.9 * 2.0 - 1.5
    d1 = 2 + 0.9 * 1.5 - 1.0
    d0 = 1 + 0.9 * 1.0 - 0.5
    a2, a1 = d2, d1 + 0.72 * d2
    a0 = d0 + 0.72 * a1
    returns = compute_gae(rewards, values, last, ones, ones, gamma, lam, use_proper_time_limits=True)
    assert returns[:, 0].tolist() == pytest.approx([a0 + 0.5, a1 + 1.0, a2 + 1.5])
    # The episode ends after step 1 (mask 0): no bootstrapping from step 2's value.
    masks = torch.tensor([[1.0], [0.0], [1.0]])
    returns = compute_gae(rewards, values, last, masks, ones, gamma, lam, use_proper_time_limits=False)
    e1 = 2 - 1.0
    assert returns[:, 0].tolist() == pytest.approx([d0 + 0.72 * e1 + 0.5, e1 + 1.0, d2 + 1.5])
    # Ended by the time limit, with proper time limits: that step learns nothing (target = value).
    returns = compute_gae(rewards, values, last, masks, masks, gamma, lam, use_proper_time_limits=True)
    assert returns[:, 0].tolist() == pytest.approx([d0 + 0.5, 1.0, d2 + 1.5])


class FixedPolicy(torch.nn.Module):
    """A policy whose distribution and values the test sets."""

    def __init__(self, mean, values):
        super().__init__()
        self.mean, self.values = mean, values

    def forward(self, obs, beliefs):
        return Normal(self.mean, torch.ones_like(self.mean)), self.values


def test_ppo_loss_against_hand_computed_values():
    config = default_config("HalfCheetahDir").ppo
    actions = torch.tensor([0.0, 0.0])
    policy = FixedPolicy(torch.tensor([0.0, 1.0]), torch.tensor([1.0, 2.0]))
    new_log_probs = Normal(policy.mean, 1.0).log_prob(actions)
    old_log_probs = new_log_probs - torch.log(torch.tensor([1.5, 0.5]))  # ratios 1.5 and 0.5
    advantages, returns = torch.tensor([1.0, -2.0]), torch.tensor([2.0, 2.0])
    loss, stats = ppo_loss(policy, None, None, actions, old_log_probs, policy.values, returns, advantages, config)
    # clip 0.1: min(1.5 * 1, 1.1 * 1) = 1.1 and min(0.5 * -2, 0.9 * -2) = -1.8
    policy_loss = -(1.1 - 1.8) / 2
    value_loss = 0.5 * ((2 - 1) ** 2 + 0) / 2
    entropy = Normal(0.0, 1.0).entropy().item()
    assert stats["ppo/policy_loss"] == pytest.approx(policy_loss)
    assert stats["ppo/value_loss"] == pytest.approx(value_loss)
    assert loss.item() == pytest.approx(policy_loss + 0.5 * value_loss - config.entropy_coef * entropy)
    assert stats["ppo/clip_fraction"] == 1.0


def test_huber_value_loss_clipped_near_the_rollouts_values():
    config = replace(default_config("Gridworld").ppo, entropy_coef=0.0)
    assert (config.value_loss, config.clip_value_loss, config.clip) == ("huber", True, 0.05)
    actions = torch.zeros(3)
    policy = FixedPolicy(torch.zeros(3), torch.tensor([1.0, 2.0, 0.0]))
    log_probs = Normal(policy.mean, 1.0).log_prob(actions)
    old_values = torch.tensor([0.0, 2.02, -0.5])
    returns = torch.tensor([3.0, 2.5, 0.2])
    _, stats = ppo_loss(policy, None, None, actions, log_probs, old_values, returns, torch.zeros(3), config)
    # Huber (smooth L1, beta 1): |e| - 0.5 beyond 1, e^2 / 2 within. Clipped predictions 0.05, 2.0 (within
    # 0.05 of 2.02), -0.45.
    unclipped = [3 - 1 - 0.5, 0.5 * 0.5 ** 2, 0.5 * 0.2 ** 2]
    clipped = [2.95 - 0.5, 0.5 * 0.5 ** 2, 0.5 * 0.65 ** 2]
    assert stats["ppo/value_loss"] == pytest.approx(sum(0.5 * max(u, c) for u, c in zip(unclipped, clipped)) / 3)
    # Unclipped, the Huber loss is linear past 1 where the squared error is not.
    for value_loss, expected in (("huber", unclipped), ("mse", [0.5 * 2 ** 2, 0.5 * 0.5 ** 2, 0.5 * 0.2 ** 2])):
        plain = replace(config, value_loss=value_loss, clip_value_loss=False)
        _, stats = ppo_loss(policy, None, None, actions, log_probs, old_values, returns, torch.zeros(3), plain)
        assert stats["ppo/value_loss"] == pytest.approx(sum(expected) / 3)


def test_an_unknown_value_loss_is_refused_in_one_line():
    with pytest.raises(ValueError, match="ppo.value_loss must be one of mse, huber, got 'l1'"):
        PPO(FixedPolicy(torch.zeros(1), torch.zeros(1)), replace(default_config("Gridworld").ppo, value_loss="l1"))


@pytest.mark.parametrize("env_id,algorithm", [("Gridworld", "varibad"), ("HalfCheetahDir", "varibad"),
                                              ("HalfCheetahDir", "oracle"), ("Gridworld", "rl2"),
                                              ("TreasureMountain", "hyperx"), ("ML1Reach", "hyperx"),
                                              ("GameOfChicken", "varibad"), ("GameOfChicken", "rl2"),
                                              ("GameOfChicken", "meliba"), ("GameOfChicken", "average")])
def test_a_short_run_logs_and_writes_a_checkpoint(tmp_path, env_id, algorithm):
    small = ["ppo.num_processes=2", "log_interval=1", "save_period_s=0", "vae.precollect_len=0", "vae.pretrain_len=0",
             "ppo.epochs=1", "vae.batch_num_trajs=2", "vae.buffer_size=10", "eval_tasks=4", "snapshot_interval=2"]
    # Whole BAMDPs: every row logs their returns.
    steps = {"Gridworld": 60, "ML1Reach": 1000, "GameOfChicken": 130}.get(env_id, 400)
    config = apply_overrides(default_config(env_id, algorithm),
                             small + [f"ppo.num_steps={steps}", f"num_frames={3 * 2 * steps}"])
    trainer = train(config, tmp_path, log=lambda line: None)
    assert trainer.frames == 3 * 2 * steps and trainer.iteration == 3
    rows = list(csv.DictReader(open(tmp_path / "progress.csv")))
    assert [int(r["frames"]) for r in rows] == [2 * steps, 4 * steps, 6 * steps]
    k = config.episodes_per_task
    assert all(r[f"return/episode_{k}"] and r["ppo/value_loss"] for r in rows)
    learns_beliefs = algorithm in ("varibad", "hyperx", "meliba")
    assert all((float(r["vae/loss"]) > 0) if learns_beliefs else r["vae/loss"] == "" for r in rows)
    # HyperX logs its bonuses, their annealed weights and the novelty predictor's loss.
    assert all((float(r["bonus/hyperstate"]) > 0 and float(r["bonus/rnd_loss"]) > 0) if algorithm == "hyperx"
               else "bonus/hyperstate" not in r for r in rows)
    if algorithm == "hyperx":
        assert [float(r["bonus/hyperstate_weight"]) for r in rows] == pytest.approx([2 / 3, 1 / 3, 0.0])
    # The policy node runs what every algorithm but the oracle trains.
    if algorithm != "oracle":
        from fastadapt_ros.policy_node import LoadedModel

        assert LoadedModel.load(str(tmp_path / "agent.safetensors")).info.algorithm == algorithm
    assert rows[-1]["eval/episode_1"] and rows[-1][f"eval/episode_{k + 1}"]  # more episodes than trained
    # Success rates per episode where the benchmark defines success (Meta-World), else no column.
    assert (0 <= float(rows[-1]["eval/success_1"]) <= 1) if "ML1" in env_id else "eval/success_1" not in rows[-1]
    assert json.loads((tmp_path / "config.json").read_text())["env_id"] == env_id
    agent, info = load_checkpoint(tmp_path / "agent.safetensors")
    assert info.algorithm == algorithm and info.frames == trainer.frames
    assert agent.is_oracle == (algorithm == "oracle")
    assert TrainConfig.from_dict(info.training_config) == config
    plots = {"learning_curve.png", "episode_returns.png"} | (
        set() if algorithm in ("oracle", "average") else {"belief_rollout.png"})
    if env_id == "Gridworld" and algorithm == "varibad":  # the decoder's belief per cell
        plots.add("gridworld_belief.png")
    if algorithm == "meliba":  # the belief over the other driver, per type (thesis figure 7.2b)
        plots.add("other_agent_belief.png")
    assert plots <= {p.name for p in tmp_path.iterdir()}
    assert any((tmp_path / "tensorboard").iterdir())
    # The checkpoint holds the trained weights.
    assert torch.equal(agent.encoder.gru.weight_hh_l0, trainer.agent.encoder.gru.weight_hh_l0)
    # A snapshot every second iteration: the agent as it was then.
    assert [p.name for p in (tmp_path / "snapshots").iterdir()] == [f"agent-{4 * steps}.safetensors"]
    snapshot, snapshot_info = load_checkpoint(tmp_path / "snapshots" / f"agent-{4 * steps}.safetensors")
    assert snapshot_info.frames == 4 * steps and snapshot_info.algorithm == algorithm
    final = agent.state_dict()
    assert any(not torch.equal(v, final[k]) for k, v in snapshot.state_dict().items())  # trained on since
    if env_id == "Gridworld" and algorithm == "varibad":  # the shipped agent can be a snapshot: its own plots
        drawn = {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir() if p.suffix == ".png"}
        plots_main([str(tmp_path), "--agent", str(tmp_path / "snapshots" / f"agent-{4 * steps}.safetensors")])
        assert {p.name for p in (tmp_path / "snapshots" / f"agent-{4 * steps}").iterdir()} == plots
        assert {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir() if p.suffix == ".png"} == drawn
        (tmp_path / "not-an-agent.safetensors").write_bytes(b"junk")
        other_env = make_untrained_checkpoint("GameOfChicken", tmp_path / "chicken.safetensors")
        for run, agent in ((tmp_path, tmp_path / "not-an-agent.safetensors"), (tmp_path, other_env),
                           (tmp_path / "snapshots", tmp_path / "snapshots" / f"agent-{4 * steps}.safetensors")):
            with pytest.raises(SystemExit):  # one line each: not a checkpoint, another env's, not a run
                plots_main([str(run), "--agent", str(agent)])
        assert not (tmp_path / "chicken").exists()


@pytest.mark.parametrize("env_id,algorithm", [("Gridworld", "varibad"), ("HalfCheetahDir", "varibad"),
                                              ("TreasureMountain", "hyperx"), ("GameOfChicken", "meliba")])
def test_a_resumed_run_continues_and_matches_an_uninterrupted_one(tmp_path, env_id, algorithm):
    # Whole BAMDPs: every row logs their returns.
    steps = {"Gridworld": 60, "ML1Reach": 1000, "GameOfChicken": 130}.get(env_id, 400)
    small = ["ppo.num_processes=2", f"ppo.num_steps={steps}", "log_interval=1", "save_period_s=0",
             "eval_interval=1000", "vae.precollect_len=0", "ppo.epochs=2", "vae.batch_num_trajs=2",
             "vae.buffer_size=3", "num_threads=1", "vae.pretrain_len=3"]  # MeLIBA's Chicken pretrains 5,000 updates
    def config(iterations):
        # The same total for both runs: HyperX anneals its weights over it.
        return apply_overrides(default_config(env_id, algorithm), small + [f"num_frames={iterations * 2 * steps}"])

    quiet = dict(log=lambda line: None, plots=False)
    whole = train(config(3), tmp_path / "whole", **quiet)

    class Killed(Exception):
        pass

    def kill_at_the_third_row(line):
        if f" {6 * steps:,}/{6 * steps:,} frames" in line:
            raise Killed

    # Killed after its second save, with the third iteration's row already logged.
    with pytest.raises(Killed):
        train(config(3), tmp_path / "killed", log=kill_at_the_third_row, plots=False)
    assert len(list(csv.DictReader(open(tmp_path / "killed" / "progress.csv")))) == 3
    resumed = train(config(3), tmp_path / "killed", resume=True, **quiet)
    assert resumed.frames == whole.frames == 3 * 2 * steps and resumed.iteration == 3
    for (name, a), b in zip(whole.agent.state_dict().items(), resumed.agent.state_dict().values()):
        assert torch.equal(a, b), f"{name} differs after the resumed update"
    rows = list(csv.DictReader(open(tmp_path / "killed" / "progress.csv")))
    assert [int(r["frames"]) for r in rows] == [2 * steps, 4 * steps, 6 * steps]
    whole_rows = list(csv.DictReader(open(tmp_path / "whole" / "progress.csv")))
    assert rows[-1]["ppo/value_loss"] == whole_rows[-1]["ppo/value_loss"]
    assert rows[-1]["return/bamdp"] == whole_rows[-1]["return/bamdp"]


def test_a_resumed_run_takes_its_learning_rates_from_the_config_and_its_optimiser_moments_from_the_save(tmp_path):
    small = ["ppo.num_processes=2", "ppo.num_steps=60", "log_interval=1", "save_period_s=0", "eval_interval=1000",
             "vae.precollect_len=0", "ppo.epochs=1", "vae.batch_num_trajs=2", "num_threads=1",
             "exploration.rnd_batch_size=8"]
    config = apply_overrides(default_config("Gridworld", "hyperx"), small + ["num_frames=120"])
    quiet = dict(log=lambda line: None, plots=False)
    first = train(config, tmp_path, **quiet)

    def optimisers(trainer):
        return {"ppo": trainer.ppo.optimiser, "vae": trainer.vae_optimiser, "rnd": trainer.exploration.optimiser}

    saved_steps = {name: next(iter(o.state.values()))["step"].item() for name, o in optimisers(first).items()}
    assert all(steps > 0 for steps in saved_steps.values())
    lowered = apply_overrides(config, ["num_frames=240", "ppo.lr=1e-4", "vae.lr=2e-4", "exploration.rnd_lr=3e-5",
                                       "ppo.eps=1e-6"])
    resumed = train(lowered, tmp_path, resume=True, **quiet)
    wanted = {"ppo": (1e-4, 1e-6), "vae": (2e-4, 1e-8), "rnd": (3e-5, 1e-8)}
    for name, optimiser in optimisers(resumed).items():
        assert [(g["lr"], g["eps"]) for g in optimiser.param_groups] == [wanted[name]], name
        # The moments went on from the saved ones: one more iteration's steps, not a fresh start.
        assert next(iter(optimiser.state.values()))["step"].item() == 2 * saved_steps[name], name


@pytest.mark.parametrize("period,saves", [(0, 3), (1e9, 1)])
def test_the_training_state_is_saved_by_wall_time_and_always_at_the_end(tmp_path, monkeypatch, period, saves):
    import training.meta_train as meta_train

    written, real_save = [], meta_train.save_training_state

    def counted_save(path, state):
        written.append(state["frames"])
        return real_save(path, state)

    monkeypatch.setattr(meta_train, "save_training_state", counted_save)
    config = apply_overrides(default_config("Gridworld"), ["ppo.num_processes=2", "num_frames=360", "log_interval=1",
                                                           "eval_interval=1000", f"save_period_s={period}"])
    train(config, tmp_path, log=lambda line: None, plots=False)
    assert written == [120, 240, 360][-saves:]
    assert load_checkpoint(tmp_path / "agent.safetensors")[1].frames == 360


def test_a_run_carried_without_its_buffers_resumes_from_the_same_models(tmp_path):
    from training.carry_run import carry_run
    from training.meta_train import TRAINING_STATE
    from training.training_state import load_training_state

    small = ["ppo.num_processes=2", "ppo.num_steps=100", "log_interval=1", "save_period_s=0", "eval_interval=1000",
             "vae.precollect_len=0", "ppo.epochs=1", "vae.batch_num_trajs=2", "num_threads=1"]
    config = apply_overrides(default_config("TreasureMountain", "hyperx"), small + ["num_frames=400"])
    quiet = dict(log=lambda line: None, plots=False)
    first = train(apply_overrides(config, ["num_frames=200"]), tmp_path / "run", **quiet)
    carry_run(tmp_path / "run", tmp_path / "carried")
    original = load_training_state(tmp_path / "run" / TRAINING_STATE)
    carried = load_training_state(tmp_path / "carried" / TRAINING_STATE)
    assert original["buffer"]["size"] == 2 and len(original["exploration"]["buffer"]["data"]) == 200
    assert carried["buffer"]["size"] == 0 and len(carried["exploration"]["buffer"]["data"]) == 0
    assert carried["carried_at_frames"] == 200
    for name, value in first.agent.state_dict().items():
        assert torch.equal(carried["agent"][name], value), name
    assert (tmp_path / "carried" / TRAINING_STATE).stat().st_size < (tmp_path / "run" / TRAINING_STATE).stat().st_size
    notes = []
    resumed = train(config, tmp_path / "carried", log=notes.append, plots=False, resume=True)
    assert resumed.frames == 400 and resumed.buffer.size == 2 and len(resumed.exploration.buffer.data) == 200
    assert any("carried without its buffers at 200 frames" in line for line in notes)
    assert [int(r["frames"]) for r in csv.DictReader(open(tmp_path / "carried" / "progress.csv"))] == [200, 400]
    with pytest.raises(ValueError, match="another directory"):
        carry_run(tmp_path / "carried", tmp_path / "carried")


def test_a_run_started_from_a_snapshot_takes_its_agent_and_nothing_else(tmp_path):
    small = ["ppo.num_processes=2", "ppo.num_steps=60", "log_interval=1", "eval_interval=1000",
             "vae.precollect_len=0", "ppo.epochs=1", "vae.batch_num_trajs=2", "num_threads=1", "snapshot_interval=1"]
    quiet = dict(log=lambda line: None, plots=False)
    hyperx = apply_overrides(default_config("Gridworld", "hyperx"), small + ["num_frames=240"])
    train(hyperx, tmp_path / "hyperx", **quiet)
    snapshot = tmp_path / "hyperx" / "snapshots" / "agent-120.safetensors"
    # Go on from the snapshot's stage as variBAD, without the bonuses, through the command line.
    from training.meta_train import main

    main(["--env", "Gridworld", "--init-from", str(snapshot), "--out", str(tmp_path / "varibad"),
          *[arg for item in small + ["num_frames=120"] for arg in ("--set", item)]])
    config = TrainConfig.from_dict(json.loads((tmp_path / "varibad" / "config.json").read_text()))
    assert config.init_from == str(snapshot) and config.algorithm == "varibad"
    started = Trainer(config)
    started.start_from(snapshot)
    taken = load_checkpoint(snapshot)[0].state_dict()
    assert all(torch.equal(value, taken[name]) for name, value in started.agent.state_dict().items())
    assert started.frames == 0 and started.buffer.size == 0 and started.exploration is None
    # One iteration later it has trained on from there, its normaliser counting the snapshot's
    # observations and its own; its checkpoint counts the run's own frames.
    agent, info = load_checkpoint(tmp_path / "varibad" / "agent.safetensors")
    assert info.frames == 120 and info.algorithm == "varibad"
    assert agent.obs_normaliser.count.item() == pytest.approx(2 * taken["obs_normaliser.count"].item())
    assert any(not torch.equal(value, taken[f"policy.{name}"]) for name, value in agent.policy.state_dict().items())
    flipped = str(not config.architecture.policy.separate_critic).lower()
    kept = str(config.architecture.policy.separate_critic).lower()
    # It names what to --set, and only that: the field that differs, with the checkpoint's value.
    with pytest.raises(ValueError, match=r"architecture differs from the run's \(--set it to the checkpoint's\): "
                                         rf"architecture\.policy\.separate_critic: {kept} \(checkpoint\), "
                                         rf"{flipped} \(run\)$"):
        Trainer(apply_overrides(config, [f"architecture.policy.separate_critic={flipped}"])).start_from(snapshot)
    with pytest.raises(ValueError, match="other observations or actions"):
        Trainer(replace(config, env_id="SparsePointRobot")).start_from(snapshot)
    with pytest.raises(CheckpointError):
        Trainer(config).start_from(tmp_path / "hyperx" / "config.json")


def test_sigterm_stops_a_run_after_its_iteration_saved_and_resume_goes_on_from_there(tmp_path):
    from training.meta_train import TRAINING_STATE, main
    from training.training_state import load_training_state

    run = tmp_path / "run"
    small = ["ppo.num_processes=2", "log_interval=1", "eval_interval=100000", "num_threads=1",
             "save_period_s=1e9"]  # no periodic save: a state on disk is the stop's
    command = [sys.executable, "-m", "training.meta_train", "--env", "Gridworld", "--out", str(run),
               *[arg for item in small + ["num_frames=100000000"] for arg in ("--set", item)]]
    process = subprocess.Popen(command, cwd=Path(__file__).resolve().parents[1], stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    seen = []
    try:
        for line in process.stdout:  # wait for the second logged iteration
            seen.append(line)
            if sum("frames/s" in line for line in seen) == 2:
                break
        assert process.poll() is None, "".join(seen)
        progress = run / "progress.csv"
        assert not (run / TRAINING_STATE).exists()
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=120)
    finally:
        if process.poll() is None:  # a failed check leaves no 1e8-frame run behind
            process.kill()
            process.wait()
    output = "".join(seen) + output
    assert process.returncode == 128 + signal.SIGTERM, output
    assert "stopped by SIGTERM" in output and f"--resume {run}" in output
    rows = list(csv.DictReader(open(progress)))
    frames = int(rows[-1]["frames"])
    assert load_training_state(run / TRAINING_STATE)["frames"] == frames  # saved after the iteration it finished
    assert load_checkpoint(run / "agent.safetensors")[1].frames == frames
    main(["--resume", str(run), "--set", f"num_frames={frames + 240}"])
    assert [int(r["frames"]) for r in csv.DictReader(open(progress))][-3:] == [frames, frames + 120, frames + 240]


def test_a_signal_the_process_ignores_stays_ignored_and_handlers_come_back_after_training(tmp_path):
    config = apply_overrides(default_config("Gridworld"), ["ppo.num_processes=2", "num_frames=240", "log_interval=1",
                                                           "eval_interval=1000"])
    seen = []
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        term = signal.getsignal(signal.SIGTERM)
        train(config, tmp_path, log=lambda line: seen.append((signal.getsignal(signal.SIGINT),
                                                              signal.getsignal(signal.SIGTERM))), plots=False)
        assert seen and all(sigint is signal.SIG_IGN and sigterm is not term for sigint, sigterm in seen)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN and signal.getsignal(signal.SIGTERM) is term
    finally:
        signal.signal(signal.SIGINT, before)


def test_resume_refuses_a_damaged_training_state(tmp_path):
    config = apply_overrides(default_config("Gridworld"), ["ppo.num_processes=2", "num_frames=120", "log_interval=1",
                                                           "eval_interval=1000"])
    train(config, tmp_path, log=lambda line: None, plots=False)
    state = tmp_path / "training_state.safetensors"
    state.write_bytes(state.read_bytes()[:1000])
    with pytest.raises(RunSetupError, match="not a readable training state"):
        train(config, tmp_path, log=lambda line: None, plots=False, resume=True)


def test_resume_with_another_architecture_names_the_field_that_differs(tmp_path):
    config = apply_overrides(default_config("Gridworld"), ["ppo.num_processes=2", "num_frames=120", "log_interval=1",
                                                           "eval_interval=1000"])
    train(config, tmp_path, log=lambda line: None, plots=False)
    wider = apply_overrides(config, ["num_frames=240", "architecture.encoder.gru_hidden_size=7"])
    before = {path: path.read_bytes() for path in tmp_path.rglob("*") if path.is_file()}
    with pytest.raises(RunSetupError, match=r"saved architecture differs from the config's: "
                                            r"architecture\.encoder\.gru_hidden_size: \d+ \(saved\), 7 \(now\)$"):
        train(wider, tmp_path, log=lambda line: None, plots=False, resume=True)
    assert {path: path.read_bytes() for path in tmp_path.rglob("*") if path.is_file()} == before


@pytest.mark.parametrize("env_id,algorithm", [("Gridworld", "varibad"), ("HalfCheetahDir", "varibad"),
                                              ("GameOfChicken", "rl2"), ("GameOfChicken", "liom"),
                                              ("TreasureHunt", "meliba"), ("TreasureMountain", "hyperx")])
def test_the_numpy_rollout_step_gives_pytorchs_rollout(env_id, algorithm):
    """Two rollouts from one seed, the agent stepped in PyTorch and in NumPy, after the same
    update (so that the normalisers and weights have moved): the same trajectories, to float32."""
    steps = {"Gridworld": 120, "GameOfChicken": 26, "TreasureHunt": 100}.get(env_id, 400)
    config = apply_overrides(default_config(env_id, algorithm), [
        "ppo.num_processes=3", f"ppo.num_steps={steps}", "vae.precollect_len=0", "vae.pretrain_len=0",
        "vae.batch_num_trajs=2", "ppo.epochs=1", "num_threads=1"])
    rollouts = []
    for numpy_step in (False, True):
        trainer = Trainer(config)
        assert trainer.use_numpy_step
        trainer.use_numpy_step = False
        trainer.iterate()
        trainer.use_numpy_step = numpy_step
        rollouts.append(trainer.collect())
    # The cheetah's dynamics amplify float32 rounding (1e-9 in the first action, 1e-7 by step 25,
    # 1e-2 by step 75): its first 25 steps; every step of the others.
    compared = slice(0, 25 if env_id == "HalfCheetahDir" else None)
    torch_rollout, numpy_rollout = rollouts
    if torch_rollout.actions.dtype == torch.long:
        assert torch.equal(torch_rollout.actions, numpy_rollout.actions)
    for name in ("actions", "obs", "beliefs", "log_probs", "values", "rewards"):
        torch.testing.assert_close(getattr(numpy_rollout, name)[compared].float(),
                                   getattr(torch_rollout, name)[compared].float(), rtol=1e-4, atol=1e-4, msg=name)


def test_an_oracle_steps_in_pytorch():
    assert not Trainer(apply_overrides(default_config("Gridworld", "oracle"), ["num_threads=1"])).use_numpy_step


def test_rl2_recomputes_the_beliefs_it_acted_on_and_trains_the_encoder_by_rl():
    config = apply_overrides(default_config("Gridworld", "rl2"), ["ppo.num_processes=4", "ppo.num_steps=120"])
    trainer = Trainer(config)
    rollout = trainer.collect()
    with torch.no_grad():
        recomputed = trainer.recompute_beliefs(rollout, torch.arange(4))
    torch.testing.assert_close(recomputed, rollout.beliefs)  # two whole BAMDPs, prior at each start
    before = trainer.agent.encoder.gru.weight_hh_l0.clone()
    trainer.update_policy(rollout)
    assert not torch.equal(before, trainer.agent.encoder.gru.weight_hh_l0)
    assert trainer.update_vae() == {}  # no decoder, no KL


def test_optional_state_decoder_and_vae_pretraining():
    from fastadapt_ros.architecture import StateDecoderArchitecture

    config = apply_overrides(default_config("HalfCheetahDir"), [
        "ppo.num_processes=2", "ppo.num_steps=400", "vae.precollect_len=0", "vae.pretrain_len=3",
        "vae.batch_num_trajs=2", "vae.buffer_size=4"])
    config = replace(config, architecture=replace(config.architecture, state_decoder=StateDecoderArchitecture()))
    trainer = Trainer(config)
    trainer.collect()
    calls = []
    original = trainer.vae_optimiser.step
    trainer.vae_optimiser.step = lambda: (calls.append(1), original())
    stats = trainer.update_vae()
    assert len(calls) == 3  # the pre-training, once
    assert stats["vae/state_reconstruction"] > 0
    assert stats["vae/loss"] == pytest.approx(stats["vae/reward_reconstruction"] + stats["vae/state_reconstruction"]
                                              + config.vae.kl_weight * stats["vae/kl"], rel=1e-5)
    trainer.update_vae()
    assert len(calls) == 4  # then num_updates (1) per iteration
    assert trainer.agent.state_decoder.head.weight.grad is not None


def test_a_test_rollout_records_the_actions_that_replay_it(tmp_path):
    import numpy as np

    from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
    from training.evaluate import HELD_OUT_SEED_OFFSET, test_rollout
    from training.vec_env import VecBAMDP

    agent, _ = load_checkpoint(make_untrained_checkpoint("TreasureMountain", tmp_path / "tm.safetensors", seed=1))
    rollout = test_rollout(agent, "TreasureMountain", 2, 2, seed=3, deterministic=False)
    envs = VecBAMDP("TreasureMountain", 2, 2, 3 + HELD_OUT_SEED_OFFSET, held_out=True)
    observations, rewards = [envs.start_tasks()[0]], [torch.zeros(2)]
    for episode in range(2):
        if episode:
            observations.append(envs.next_episodes()[0])
            rewards.append(torch.zeros(2))
            assert not rollout.actions[len(observations) - 1].any()  # the null action at an episode start
        for _ in range(envs.horizon):
            obs, reward, _ = envs.step(torch.as_tensor(rollout.actions[len(observations)]))
            observations.append(obs)
            rewards.append(reward)
    assert rollout.actions.shape == (len(rollout.obs), 2, 2) and np.abs(rollout.actions).max() > 0
    np.testing.assert_allclose(torch.stack(observations).numpy(), rollout.obs, rtol=0, atol=1e-6)
    np.testing.assert_allclose(torch.stack(rewards).numpy(), rollout.rewards, rtol=0, atol=1e-6)


def test_a_sampled_test_rollout_is_the_same_for_the_same_seed():
    from training.evaluate import test_rollout

    agent, _ = load_checkpoint(Path(__file__).resolve().parents[1] / "checkpoints" / "GameOfChicken-meliba.safetensors")
    torch.manual_seed(0)
    first = test_rollout(agent, "GameOfChicken", 12, 1, seed=3, deterministic=False)
    torch.manual_seed(1)  # whatever the global generator holds
    again = test_rollout(agent, "GameOfChicken", 12, 1, seed=3, deterministic=False)
    other = test_rollout(agent, "GameOfChicken", 12, 1, seed=4, deterministic=False)
    np.testing.assert_array_equal(first.actions, again.actions)
    assert not np.array_equal(first.actions, other.actions)
