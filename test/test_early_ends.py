"""Training on episodes that end early (WalkerRandParams falls): the fallen environment waits out
its episode in lockstep, and the steps it waits count in no loss, so that every loss is the one
over the transitions alone, as if the next episode had started at once."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from sim_bridge.bamdp import MultiEpisodeEnv
from sim_bridge.registry import make_env
from training.config import VAEConfig, apply_overrides, default_config
from training.meta_train import Trainer
from training.ppo import compute_gae
from training.return_scaler import ReturnScaler
from training.vae import TrajectoryBuffer, elbo_loss
from training.vec_env import VecBAMDP

ENV = "WalkerRandParams"


def random_actions(rng, n, size=6):
    return torch.as_tensor(rng.uniform(-1, 1, size=(n, size)), dtype=torch.float32)


def test_a_fallen_walker_waits_out_its_episode_unstepped_and_the_rest_step_as_alone():
    n, rng = 3, np.random.default_rng(0)
    envs = VecBAMDP(ENV, n, 2, seed=4)
    alone = [MultiEpisodeEnv(make_env(ENV), 2, seed=4 * 10_000 + i) for i in range(n)]
    first, _ = envs.start_tasks()
    np.testing.assert_allclose(first.numpy(), np.stack([env.start_task().obs for env in alone]), rtol=1e-6)
    for episode in range(2):
        fell_at, fallen_obs = [None] * n, {}
        for t in range(envs.horizon):
            actions = random_actions(rng, n)
            obs, rewards, done = envs.step(actions)
            assert done == (t + 1 == envs.horizon)  # every episode ends at the horizon, fallen or not
            for i, env in enumerate(alone):
                if fell_at[i] is None:
                    assert envs.stepped[i]
                    result = env.step(actions[i].numpy().astype(np.float64))
                    np.testing.assert_allclose(obs[i].numpy(), result.obs, rtol=1e-6)
                    assert rewards[i].item() == pytest.approx(result.reward, rel=1e-6)
                    if result.terminated:
                        fell_at[i], fallen_obs[i] = t, obs[i].clone()
                else:  # waiting: not stepped, its last observation again, no reward
                    assert not envs.stepped[i] and rewards[i] == 0
                    torch.testing.assert_close(obs[i], fallen_obs[i])
        assert all(t is not None and t + 1 < envs.horizon for t in fell_at)  # a random walker falls
        envs.next_episodes()
        assert envs.stepped.all()
        for env in alone:
            env.next_episode()


def gae_over_transitions(rewards, values, bamdp_end, valid, gamma, lam):
    """GAE per env over its valid steps alone, in order, cut at each BAMDP's end (a plain loop)."""
    targets = values.clone()
    for i in range(rewards.shape[1]):
        steps = [t for t in range(rewards.shape[0]) if valid[t, i]]
        gae = 0.0
        for position in reversed(range(len(steps))):
            t = steps[position]
            following = steps[position + 1] if position + 1 < len(steps) else None
            cut = following is None or bool(bamdp_end[t:following, i].any())
            next_value = 0.0 if cut else values[following, i]
            delta = rewards[t, i] + gamma * next_value - values[t, i]
            gae = delta + (0.0 if cut else gamma * lam * gae)
            targets[t, i] = gae + values[t, i]
    return targets


def test_gae_skips_the_steps_waited_out_and_still_cuts_at_a_bamdp_end_among_them():
    generator = torch.Generator().manual_seed(0)
    steps, n = 12, 3
    rewards, values = torch.randn(steps, n, generator=generator), torch.randn(steps, n, generator=generator)
    bamdp_end = torch.zeros(steps, n, dtype=torch.bool)
    bamdp_end[5], bamdp_end[11] = True, True
    valid = torch.ones(steps, n, dtype=torch.bool)
    valid[2:4, 0] = False   # waits within the BAMDP: bootstraps to step 4
    valid[3:6, 1] = False   # waits through the BAMDP's end: step 2 is its last
    valid[9:12, 2] = False  # waits to the rollout's end
    masks = (~bamdp_end).float()
    got = compute_gae(rewards, values, torch.zeros(n), masks, masks.clone(), 0.9, 0.8, False, valid)
    torch.testing.assert_close(got, gae_over_transitions(rewards, values, bamdp_end, valid, 0.9, 0.8))
    everything = torch.ones_like(valid)
    torch.testing.assert_close(compute_gae(rewards, values, torch.zeros(n), masks, masks.clone(), 0.9, 0.8, False,
                                           everything),
                               compute_gae(rewards, values, torch.zeros(n), masks, masks.clone(), 0.9, 0.8, False))


def test_the_return_scaler_lets_the_steps_waited_out_pass_by():
    generator = torch.Generator().manual_seed(1)
    rewards = torch.randn(6, 2, generator=generator)
    stepped = torch.tensor([[True, True], [True, False], [True, False], [True, True], [False, True], [True, True]])
    both, alone = ReturnScaler(2, 0.9), [ReturnScaler(1, 0.9) for _ in range(2)]
    for t in range(6):
        scaled = both(rewards[t], False, stepped[t])
        for i in range(2):
            if stepped[t, i]:  # the same return as an env that only took its own steps
                alone[i](rewards[t, i:i + 1], False)
                assert both.returns[i].item() == pytest.approx(alone[i].returns.item())
        assert scaled.shape == (2,)
    assert both.count == pytest.approx(int(stepped.sum()), abs=1e-6)


def trajectories(steps, n, obs_size=3, action_size=2, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return {"prev_obs": torch.randn(steps, n, obs_size, generator=generator),
            "actions": torch.randn(steps, n, action_size, generator=generator),
            "rewards": torch.randn(steps, n, generator=generator),
            "next_obs": torch.randn(steps, n, obs_size, generator=generator)}


def test_the_buffer_keeps_the_transitions_first_with_their_length_and_carries_them():
    data, valid = trajectories(5, 2), torch.tensor([[1, 1], [0, 1], [1, 1], [0, 0], [1, 1]], dtype=torch.bool)
    buffer = TrajectoryBuffer(3, 5, 3, 2, variable_lengths=True)
    buffer.add(data, valid)
    assert buffer.frames_added == 7
    restored = TrajectoryBuffer(3, 5, 3, 2, variable_lengths=True)
    restored.load_state(buffer.state())
    batch = restored.sample(6, torch.Generator().manual_seed(0))
    for j in range(6):
        i = 0 if batch["lengths"][j] == 3 else 1
        length = int(valid[:, i].sum())
        assert batch["lengths"][j] == length
        for key, value in data.items():
            torch.testing.assert_close(batch[key][:length, j], value[valid[:, i], i])
    with pytest.raises(ValueError):
        buffer.add(data)  # without its valid steps


@pytest.mark.parametrize("averaged", [False, True])
def test_the_elbo_of_a_shorter_trajectory_in_a_longer_slot_is_its_own(averaged, monkeypatch):
    trainer = Trainer(apply_overrides(default_config("HalfCheetahDir"), ["ppo.num_processes=2", "ppo.num_steps=200",
                                                                         "num_threads=1"]))
    agent = trainer.agent
    config = replace(VAEConfig(), subsample_elbos=0, subsample_decodes=0, avg_elbo_terms=averaged,
                     avg_reconstruction_terms=averaged)
    data = trajectories(9, 2, obs_size=trainer.envs.observation_spec.size, action_size=6)
    padded = {key: value.clone() for key, value in data.items()}
    for value in padded.values():
        value[4:, 0] = 1e3  # what lies past a trajectory's end must not count
    # Each call draws latent noise of its own shape: decode the means, so the calls can be compared.
    monkeypatch.setattr(torch, "randn", lambda shape, generator=None: torch.zeros(shape))
    with torch.no_grad():
        both, _ = elbo_loss(agent, config, {**padded, "lengths": torch.tensor([4, 9])})
        short, _ = elbo_loss(agent, config, {key: value[:4, :1] for key, value in data.items()})
        long, _ = elbo_loss(agent, config, {key: value[:, 1:] for key, value in data.items()})
    assert both.item() == pytest.approx((short.item() + long.item()) / 2, rel=1e-5)


def test_subsampled_elbo_terms_are_drawn_within_each_trajectory():
    from training.vae import subsample_each

    index, inside = subsample_each(10, torch.tensor([3, 10]), 4, torch.Generator().manual_seed(0))
    assert index.shape == (4, 2)
    assert inside[:, 0].sum() == 3 and (index[inside[:, 0], 0] < 3).all()  # all three of its own, one filler
    assert inside[:, 1].all() and len(set(index[:, 1].tolist())) == 4


def test_recomputed_beliefs_are_those_the_rl2_policy_acted_on_across_falls():
    config = apply_overrides(default_config(ENV, "rl2"), ["ppo.num_processes=3", "ppo.num_steps=400",
                                                          "num_threads=1"])
    trainer = Trainer(config)
    rollout = trainer.collect()
    assert not rollout.valid.all() and rollout.valid.any(0).all()  # some fell, all stepped
    with torch.no_grad():
        recomputed = trainer.recompute_beliefs(rollout, torch.arange(3))
    torch.testing.assert_close(recomputed, rollout.beliefs, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("algorithm", ["varibad", "rl2"])
def test_what_the_waiting_envs_did_changes_no_update(algorithm):
    config = apply_overrides(default_config(ENV, algorithm), ["ppo.num_processes=3", "ppo.num_steps=400",
                                                              "ppo.epochs=1", "num_threads=1"])
    trainer = Trainer(config)
    rollout = trainer.collect()
    waited = ~rollout.valid
    changed = replace(rollout, actions=torch.where(waited[..., None], torch.randn_like(rollout.actions),
                                                   rollout.actions),
                      obs=torch.where(waited[..., None], rollout.obs + 5.0, rollout.obs),
                      values=torch.where(waited, rollout.values + 100.0, rollout.values))
    weights = []
    for used in (rollout, changed):
        twin = Trainer(config)
        twin.agent.load_state_dict(trainer.agent.state_dict())
        twin.ppo.update(used, twin.agent.obs_normaliser, twin.agent.belief_normaliser,
                        torch.Generator().manual_seed(0),
                        (lambda envs, used=used, twin=twin: twin.recompute_beliefs(used, envs))
                        if algorithm == "rl2" else None)
        weights.append(torch.cat([p.detach().flatten() for p in twin.agent.policy.parameters()]))
    torch.testing.assert_close(weights[0], weights[1])


def test_a_short_walker_run_counts_the_steps_taken_beside_the_bamdps_clock(tmp_path):
    from training.meta_train import train

    config = apply_overrides(default_config(ENV), ["ppo.num_processes=2", "ppo.num_steps=400", "num_frames=1600",
                                                   "vae.precollect_len=0", "eval_tasks=2", "num_threads=1"])
    trainer = train(config, tmp_path / "run", log=lambda *_: None, plots=False)
    assert trainer.frames == 1600 and 0 < trainer.env_frames < 1600
    header, row = (tmp_path / "run" / "progress.csv").read_text().splitlines()[:2]
    assert header.split(",")[:3] == ["iteration", "frames", "env_frames"]
    assert int(row.split(",")[2]) == trainer.env_frames
    assert trainer.buffer.lengths[: trainer.buffer.size].sum() == trainer.env_frames


def test_rollout_workers_step_the_walkers_and_say_which_waited_as_one_process_does():
    import ray

    from training.vec_env import make_vec_bamdp

    try:
        remote, local = make_vec_bamdp(ENV, 4, 2, seed=2, workers=2), VecBAMDP(ENV, 4, 2, seed=2)
        torch.testing.assert_close(remote.start_tasks()[0], local.start_tasks()[0])
        rng = np.random.default_rng(1)
        for _ in range(remote.horizon):
            actions = random_actions(rng, 4)
            for got, expected in zip(remote.step(actions), local.step(actions)):
                assert got == expected if isinstance(got, bool) else torch.equal(got, expected)
            assert torch.equal(remote.stepped, local.stepped)
        assert not remote.stepped.all()
    finally:
        ray.shutdown()
