"""MeLIBA (thesis chapter 7): its hierarchical belief, its model of the other agent, its training."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from fastadapt_ros.agent import Agent
from sim_bridge.game_of_chicken import ROUNDS, STRAIGHT, SWERVE, GameOfChicken
from training.config import default_config
from training.meliba import other_action_elbo_loss
from training.meta_train import Trainer
from training.vae import gaussian_kl


def chicken_agent(algorithm="meliba", seed=0):
    config = default_config("GameOfChicken", algorithm)
    env = GameOfChicken()
    torch.manual_seed(seed)
    return config, Agent(config.architecture, env.observation_spec, env.action_spec)


def chicken_games(n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """[13, n] games of random moves against T4T-1/2/3 in turn, as the VAE's buffer holds them."""
    rng = np.random.default_rng(seed)
    keys = ("prev_obs", "actions", "rewards", "next_obs", "other_actions")
    games = {key: [] for key in keys}
    for i in range(n):
        env = GameOfChicken()
        env.set_task([1 + i % 3])
        obs, _ = env.reset()
        steps = {key: [] for key in keys}
        for _ in range(ROUNDS):
            move = SWERVE if rng.random() < 0.7 else STRAIGHT  # mostly swerve: the partners' types show
            next_obs, reward, _, _, info = env.step(move)
            for key, value in zip(keys, (obs, np.eye(2)[move], reward, next_obs, info["other_action"])):
                steps[key].append(value)
            obs = next_obs
        for key in keys:
            games[key].append(np.stack(steps[key]))
    data = {key: torch.as_tensor(np.stack(v, axis=1)) for key, v in games.items()}
    return {key: v.long() if key == "other_actions" else v.float() for key, v in data.items()}


def test_the_belief_is_m_then_m_t_with_m_t_from_deeper_layers():
    config, agent = chicken_agent()
    encoder = agent.encoder
    assert encoder.arch.latent_dim == 2 and encoder.arch.temporal_latent_dim == 2
    data = chicken_games(3)
    beliefs = encoder.sequence(agent.prior(3), data["actions"], data["rewards"][..., None], data["next_obs"])
    assert beliefs[-1].mean.shape == (3, 4)
    # m comes from the GRU's output, m_t from two more layers on top: changing those layers
    # moves m_t and leaves m alone.
    with torch.no_grad():
        encoder.temporal_layers[0].weight.add_(1.0)
    moved = encoder.sequence(agent.prior(3), data["actions"], data["rewards"][..., None], data["next_obs"])
    torch.testing.assert_close(moved[-1].mean[:, :2], beliefs[-1].mean[:, :2])
    assert not torch.allclose(moved[-1].mean[:, 2:], beliefs[-1].mean[:, 2:])
    assert agent.arch.policy_condition_size == 8  # the policy sees both means and log-variances


@pytest.mark.parametrize("subsampled", [0, 4])
def test_elbo_decodes_each_beliefs_future_moves_and_chains_the_kl(subsampled):
    config, agent = chicken_agent()
    vae = replace(config.vae, subsample_elbos=subsampled)
    data = chicken_games(4)
    loss, stats = other_action_elbo_loss(agent, vae, data, torch.Generator().manual_seed(3))

    # By hand: q_t (t = 0..T-1, or the sampled t) decodes the other driver's moves at steps
    # t..T-1, one at a time through the decoder's GRU from the states s_t, s_t+1, ...
    steps, batch = data["rewards"].shape
    generator = torch.Generator().manual_seed(3)
    starts = torch.randperm(steps, generator=generator)[:subsampled].sort().values if subsampled else range(steps)
    beliefs = agent.encoder.sequence(agent.prior(batch), data["actions"], data["rewards"][..., None],
                                     data["next_obs"])
    means = [agent.prior(batch).mean] + [b.mean for b in beliefs]
    logvars = [agent.prior(batch).logvar] + [b.logvar for b in beliefs]
    noise = torch.randn((len(starts), batch, 4), generator=generator)
    decoder, rec, kl = agent.action_decoder, 0.0, 0.0
    for i, t in enumerate(int(t) for t in starts):
        z = means[t] + (0.5 * logvars[t]).exp() * noise[i]
        logits = decoder(z, data["prev_obs"][t:])
        rec = rec + torch.nn.functional.cross_entropy(logits.reshape(-1, 2), data["other_actions"][t:].reshape(-1),
                                                      reduction="sum") / batch
        if t > 0:
            kl = kl + gaussian_kl(means[t], logvars[t], means[t - 1], logvars[t - 1]).mean()
    assert stats["vae/action_reconstruction"] == pytest.approx(rec.item(), rel=1e-5)
    assert stats["vae/kl"] == pytest.approx(kl.item(), rel=1e-5)
    assert loss.item() == pytest.approx(rec.item() + vae.kl_weight * kl.item(), rel=1e-5)


def test_the_recurrent_decoder_reads_the_states_before_a_step_and_meliba_ms_does_not():
    data = chicken_games(2)
    for algorithm, recurrent in (("meliba", True), ("meliba_m", False)):
        _, agent = chicken_agent(algorithm)
        latent = torch.randn(2, agent.arch.encoder.belief_size)
        states = data["prev_obs"]
        changed = states.clone()
        changed[0] = 1.0 - changed[0]  # another first state; the later states as they were
        logits, other = agent.action_decoder(latent, states), agent.action_decoder(latent, changed)
        assert not torch.allclose(logits[0], other[0])
        assert (not torch.allclose(logits[1:], other[1:])) == recurrent


def test_action_prediction_loss_falls_on_a_tiny_fixed_dataset():
    config, agent = chicken_agent()
    vae = replace(config.vae, subsample_elbos=0)
    data = chicken_games(12)
    parameters = [*agent.encoder.parameters(), *agent.action_decoder.parameters()]
    optimiser = torch.optim.Adam(parameters, lr=vae.lr)
    generator = torch.Generator().manual_seed(0)
    first = other_action_elbo_loss(agent, vae, data, generator)[1]["vae/action_reconstruction"]
    for _ in range(300):
        loss, stats = other_action_elbo_loss(agent, vae, data, generator)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    # From chance (log 2 for each of the 91 future moves) to well below it.
    assert first == pytest.approx(91 * np.log(2), rel=0.1)
    assert stats["vae/action_reconstruction"] < 0.5 * first


def test_the_vae_trains_once_precollect_frames_are_in_though_its_buffer_holds_fewer():
    # Table C.2's Game of Chicken pretrains after 208,000 frames with a buffer of 2,500 games
    # (32,500 frames): the frames collected count, not the buffer's content.
    config = default_config("GameOfChicken", "meliba")
    config = replace(config, num_threads=1, ppo=replace(config.ppo, num_processes=4, num_steps=13),
                     vae=replace(config.vae, buffer_size=2, precollect_len=100, pretrain_len=2))
    trainer = Trainer(config)
    assert trainer.iterate().get("vae/loss") is None  # 52 frames in
    assert trainer.iterate().get("vae/loss") is not None  # 104 frames in, of which the buffer holds 26
    assert trainer.buffer.size == 2


@pytest.mark.parametrize("algorithm", ["meliba", "liom"])
def test_ppo_sees_again_what_the_policy_acted_on(algorithm):
    # LIOM's policy acts on a fresh sample of the belief each step: the rollout must keep that
    # sample, not the belief's mean, or PPO's probability ratios start away from 1.
    config = default_config("GameOfChicken", algorithm)
    config = replace(config, num_threads=1, ppo=replace(config.ppo, num_processes=3, num_steps=26))
    trainer = Trainer(config)
    rollout = trainer.collect()
    agent = trainer.agent
    with torch.no_grad():
        dist, _ = agent.policy(agent.obs_normaliser(rollout.obs), agent.belief_normaliser(rollout.beliefs))
        torch.testing.assert_close(dist.log_prob(rollout.actions), rollout.log_probs)
    sampled = agent.arch.belief_input == "sample"
    assert rollout.beliefs.shape[-1] == (2 if sampled else 8)  # a sample of m; mean and log-variance of (m, m_t)


def test_liom_acts_on_a_sample_of_the_belief_and_deterministically_on_its_mean():
    _, agent = chicken_agent("liom")
    belief = agent.prior(4)
    belief.logvar = torch.zeros(4, 2)  # N(0, I): samples differ from the mean
    obs = torch.zeros(4, 5)
    sampled = agent.act(obs, belief, deterministic=False).condition
    assert sampled.shape == (4, 2) and not torch.allclose(sampled, belief.mean)
    assert torch.equal(agent.act(obs, belief, deterministic=True).condition, belief.mean)


def test_liom_refuses_the_rl_loss_through_its_encoder():
    config = replace(default_config("GameOfChicken", "liom"), rl_loss_through_encoder=True)
    with pytest.raises(ValueError, match="not samples of the belief"):
        Trainer(config)


def test_the_average_policy_acts_on_the_state_alone_and_learns_no_belief():
    config = default_config("GameOfChicken", "average")
    trainer = Trainer(replace(config, num_threads=1, ppo=replace(config.ppo, num_processes=2, num_steps=13)))
    assert trainer.vae_optimiser is None and trainer.agent.arch.policy_condition_size == 0
    agent, obs = trainer.agent, torch.rand(3, 5)
    one, other = agent.prior(3), agent.prior(3)
    other.mean, other.logvar = torch.randn(3, 2), torch.randn(3, 2)
    first, second = agent.act(obs, one, deterministic=True), agent.act(obs, other, deterministic=True)
    torch.testing.assert_close(first.value, second.value)  # the belief makes no difference
    assert "vae/loss" not in trainer.iterate()


def test_the_type_probe_reads_a_type_the_features_hold_and_not_one_they_do_not():
    from training.agent_type_probe import probe_accuracy

    rng = np.random.default_rng(0)
    labels = rng.integers(3, size=200)
    informative = np.eye(3)[labels] * 2 + rng.normal(size=(200, 3))  # the type plus noise
    assert probe_accuracy(informative[:160], labels[:160], informative[160:], labels[160:], 3) > 0.8
    noise = rng.normal(size=(200, 3))
    assert probe_accuracy(noise[:160], labels[:160], noise[160:], labels[160:], 3) < 0.6


def test_the_type_probe_runs_on_the_shipped_meliba_agent(capsys, tmp_path):
    from fastadapt_ros.package_files import shipped_file
    from training.agent_type_probe import main

    main([str(shipped_file("checkpoints", "GameOfChicken-meliba.safetensors")), "--fit", "40", "--test", "20",
          "--plot", str(tmp_path / "probe.png")])
    lines = capsys.readouterr().out.splitlines()
    accuracy = {int(line.split()[1].rstrip(":")): float(line.split()[-1]) for line in lines if "step" in line}
    assert len(accuracy) == 14 and accuracy[0] < 0.6  # before the first round: the prior, whatever the type
    assert accuracy[13] > 0.9  # by the end the belief names the driver
    assert (tmp_path / "probe.png").is_file()


def test_stacked_gru_layers_carry_every_layers_state_from_step_to_step():
    config = default_config("GameOfChicken", "rl2")
    assert (config.architecture.encoder.gru_layers, config.architecture.encoder.gru_hidden_size) == (3, 128)
    env = GameOfChicken()
    agent = Agent(config.architecture, env.observation_spec, env.action_spec)
    data = chicken_games(2)
    prior = agent.prior(2)
    assert prior.hidden.shape == (2, 3 * 128)
    whole = agent.encoder.sequence(prior, data["actions"], data["rewards"][..., None], data["next_obs"])
    belief = prior
    for t in range(ROUNDS):  # one step at a time, as the node runs it, from the carried hidden state
        belief = agent.encoder.update(belief, data["actions"][t], data["rewards"][t][:, None], data["next_obs"][t])
        torch.testing.assert_close(belief.hidden, whole[t].hidden)
        torch.testing.assert_close(belief.mean, whole[t].mean)
    # The lower layers' state matters: zeroing it changes what the next step gives.
    cut = replace(belief, hidden=torch.cat((torch.zeros(2, 256), belief.hidden[:, 256:]), dim=-1))
    a, b = (agent.encoder.update(x, data["actions"][0], data["rewards"][0][:, None], data["next_obs"][0])
            for x in (belief, cut))
    assert not torch.allclose(a.mean, b.mean)


def test_the_buffer_counts_every_frame_it_was_given_and_a_carried_one_starts_again():
    from training.carry_run import without_buffers
    from training.vae import TrajectoryBuffer

    buffer = TrajectoryBuffer(2, ROUNDS, 5, 2, other_actions=True)
    for _ in range(3):
        buffer.add({key: value[:, :2] for key, value in chicken_games(2).items()})
    assert (buffer.size, buffer.frames_added) == (2, 3 * 2 * ROUNDS)
    state = {"buffer": buffer.state(), "frames": 78}
    old = {k: v for k, v in buffer.state().items() if k != "frames_added"}  # saved before the count existed
    for saved, expected in ((state["buffer"], 78), (without_buffers(state)["buffer"], 0), (old, 2 * ROUNDS)):
        restored = TrajectoryBuffer(2, ROUNDS, 5, 2, other_actions=True)
        restored.load_state(saved)
        assert restored.frames_added == expected
