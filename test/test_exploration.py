"""HyperX's exploration bonuses: novelty on hyper-states, the VAE error, normalisation, annealing."""
from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from fastadapt_ros.agent import Agent
from training.config import ALGORITHMS, ExplorationConfig, apply_overrides, default_config
from training.exploration import ExplorationBonuses, HyperStateBuffer
from training.return_scaler import ReturnScaler
from training.meta_train import Trainer
from training.training_state import load_training_state, save_training_state
from sim_bridge.registry import ENV_IDS, make_env


def bonuses_for(env_id="TreasureMountain", **changes) -> ExplorationBonuses:
    config = default_config(env_id, "hyperx")
    env = make_env(env_id)
    torch.manual_seed(0)
    agent = Agent(config.architecture, env.observation_spec, env.action_spec)
    exploration = replace(config.exploration, **changes)
    return ExplorationBonuses(exploration, agent, num_envs=4, gamma=0.97, total_frames=1000)


def rollout_bonus(bonuses: ExplorationBonuses, obs: torch.Tensor, bamdp_over=None) -> torch.Tensor:
    """The bonuses of a [T, N] rollout at ``obs`` under the prior belief (frames 0: full weight)."""
    steps, n = obs.shape[:2]
    mean = torch.zeros(steps, n, 25)
    return bonuses(0, obs, torch.zeros(steps, n, 50), mean, mean, {}, bamdp_over or [False] * steps)


def novelty(bonuses: ExplorationBonuses, obs: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return bonuses.rnd(bonuses.hyperstate(obs, condition))


def train_predictor_on(bonuses: ExplorationBonuses, obs, condition, iterations=400):
    for _ in range(iterations):
        bonuses.buffer.add(bonuses.hyperstate(obs, condition))
        bonuses._new_hyperstates = [bonuses.hyperstate(obs, condition).repeat(8, 1)]
        bonuses.update(frames=0, generator=torch.Generator().manual_seed(0))


def test_novelty_falls_where_the_predictor_trained_and_the_prior_stays_fixed():
    bonuses = bonuses_for(rnd_lr=1e-3)
    seen = torch.tensor([[0.0, -1.0, 0.0, 0.0]]).repeat(4, 1)
    unseen = torch.tensor([[1.0, 0.5, 0.0, 0.0]]).repeat(4, 1)
    condition = torch.zeros(4, 50)
    prior_before = [p.clone() for p in bonuses.rnd.prior.parameters()]
    before = novelty(bonuses, seen, condition)
    train_predictor_on(bonuses, seen, condition)
    after_seen, after_unseen = novelty(bonuses, seen, condition), novelty(bonuses, unseen, condition)
    assert (after_seen < 0.1 * before).all()
    assert (after_unseen > 10 * after_seen).all()
    assert all(torch.equal(a, b) for a, b in zip(prior_before, bonuses.rnd.prior.parameters()))


@pytest.mark.parametrize("frequency, steps", [(1, 1), (3, 1), (2, 5)])
def test_the_predictor_takes_its_gradient_steps_at_its_update_frequency(frequency, steps):
    """One step per iteration as in the thesis's algorithm, however many hyper-states came in."""
    bonuses = bonuses_for(rnd_update_frequency=frequency, rnd_steps_per_update=steps)
    taken = []
    step = bonuses.optimiser.step
    bonuses.optimiser.step = lambda: (taken.append(1), step())
    for iteration in range(1, 7):
        before = len(taken)
        bonuses._new_hyperstates = [torch.randn(3200, 54)]  # a whole rollout's worth
        bonuses.update(frames=0)
        assert len(taken) - before == (steps if iteration % frequency == 0 else 0)
    assert len(bonuses.buffer.data) == bonuses.config.rnd_buffer_size  # every rollout still goes in


def test_the_hyperstate_buffer_keeps_the_most_recent_rows_and_survives_a_training_state(tmp_path):
    buffer = HyperStateBuffer(capacity=50, width=2)
    rows = torch.arange(240.0).reshape(120, 2)
    for start, stop in ((0, 3), (3, 10), (10, 11), (11, 40), (40, 47), (47, 113), (113, 120)):
        buffer.add(rows[start:stop])
        held = rows[max(0, stop - 50):stop]
        assert len(buffer.data) == len(held)
        assert sorted(buffer.data[:, 0].tolist()) == held[:, 0].tolist()
    save_training_state(tmp_path / "state.safetensors", {"buffer": buffer.state()})
    restored = HyperStateBuffer(capacity=50, width=2)
    restored.load_state(load_training_state(tmp_path / "state.safetensors")["buffer"])
    assert torch.equal(restored.data, buffer.data)
    more = torch.full((4, 2), -1.0)
    buffer.add(more), restored.add(more)  # both overwrite the same oldest rows
    assert torch.equal(restored.data, buffer.data)
    draw = lambda b: b.sample(16, torch.Generator().manual_seed(3))  # noqa: E731
    assert torch.equal(draw(restored), draw(buffer))


def test_the_prior_networks_weight_scale_spreads_its_outputs():
    x = torch.randn(64, 54)
    spread = {}
    for scale in (1.0, 10.0):
        torch.manual_seed(0)
        bonuses = bonuses_for(rnd_weight_scale=scale)
        spread[scale] = bonuses.rnd.prior(x[:, : bonuses.rnd.prior[0].in_features]).std()
    assert spread[10.0] > 100 * spread[1.0]  # three scaled layers


def test_the_same_state_under_another_belief_is_novel_but_not_for_state_novelty():
    obs = torch.tensor([[0.0, -1.0, 0.0, 0.0]]).repeat(4, 1)
    prior_belief, posterior = torch.zeros(4, 50), torch.cat((torch.ones(4, 25), -torch.ones(4, 25)), -1)
    hyper = bonuses_for(rnd_lr=1e-3)
    train_predictor_on(hyper, obs, prior_belief)
    assert (novelty(hyper, obs, posterior) > 10 * novelty(hyper, obs, prior_belief)).all()
    state_only = bonuses_for(rnd_lr=1e-3, novelty_input="state")
    train_predictor_on(state_only, obs, prior_belief)
    assert torch.equal(novelty(state_only, obs, posterior), novelty(state_only, obs, prior_belief))


def test_belief_novelty_ignores_the_state_and_sees_the_belief():
    obs = torch.tensor([[0.0, -1.0, 0.0, 0.0]]).repeat(4, 1)
    elsewhere = torch.tensor([[1.0, 0.5, 0.3, 0.2]]).repeat(4, 1)
    prior_belief, posterior = torch.zeros(4, 50), torch.cat((torch.ones(4, 25), -torch.ones(4, 25)), -1)
    belief_only = bonuses_for(rnd_lr=1e-3, novelty_input="belief")
    assert belief_only.rnd.prior[0].in_features == 50
    train_predictor_on(belief_only, obs, prior_belief)
    assert torch.equal(novelty(belief_only, elsewhere, prior_belief), novelty(belief_only, obs, prior_belief))
    assert (novelty(belief_only, obs, posterior) > 10 * novelty(belief_only, obs, prior_belief)).all()
    with pytest.raises(ValueError, match="hyperstate, state, belief"):
        bonuses_for(novelty_input="task")


def test_novelty_sees_only_the_chosen_state_elements():
    bonuses = bonuses_for("SparseHalfCheetahDir")
    assert bonuses.config.novelty_state_elements == ("torso/x",)
    names = bonuses.agent.observation_space.names
    obs = torch.randn(4, len(names))
    other = obs.clone()
    other[:, [i for i, n in enumerate(names) if n != "torso/x"]] += 5.0
    condition = torch.randn(4, 10)
    assert torch.equal(novelty(bonuses, obs, condition), novelty(bonuses, other, condition))
    other[:, names.index("torso/x")] += 1.0
    assert not torch.equal(novelty(bonuses, obs, condition), novelty(bonuses, other, condition))
    with pytest.raises(ValueError, match="torso/w"):
        bonuses_for("SparseHalfCheetahDir", novelty_state_elements=("torso/w",))


def test_the_vae_error_is_the_decoders_loss_at_a_belief_sample():
    bonuses = bonuses_for(hyperstate_weight=0.0)
    agent = bonuses.agent
    g = torch.Generator().manual_seed(1)
    transition = {"prev_obs": torch.randn(4, 4, generator=g), "actions": torch.rand(4, 2, generator=g) * 0.2 - 0.1,
                  "rewards": torch.randn(4, generator=g), "next_obs": torch.randn(4, 4, generator=g)}
    mean = torch.randn(4, 25, generator=g)
    agent.reward_decoder.observe_rewards(transition["rewards"] * 5)  # as the trainer does: targets r / 5 max|r|
    scale = float(transition["rewards"].abs().max() * 5)
    with torch.no_grad():
        reward = agent.reward_decoder(mean, transition["prev_obs"], transition["actions"], transition["next_obs"])
        state = agent.state_decoder(mean, transition["prev_obs"], transition["actions"])
    expected = (reward - transition["rewards"] / scale) ** 2 + ((state - transition["next_obs"]) ** 2).sum(-1)
    sure = torch.full_like(mean, -60.0)  # a sample is the mean
    torch.testing.assert_close(bonuses.vae_error(mean, sure, transition), expected)
    # An uncertain belief's samples scatter: the error varies between draws.
    unsure = torch.full_like(mean, 2.0)
    assert not torch.equal(bonuses.vae_error(mean, unsure, transition), bonuses.vae_error(mean, unsure, transition))


def test_weights_anneal_to_zero_over_the_run():
    bonuses = bonuses_for(hyperstate_weight=2.0, vae_error_weight=1.0)
    assert bonuses.weights(0) == {"hyperstate": 2.0, "vae_error": 1.0}
    assert bonuses.weights(500) == {"hyperstate": 1.0, "vae_error": 0.5}
    assert bonuses.weights(1000) == bonuses.weights(5000) == {"hyperstate": 0.0, "vae_error": 0.0}
    assert bonuses_for(anneal=False, hyperstate_weight=2.0).weights(900)["hyperstate"] == 2.0
    # A run extended past its first budget of 400 frames keeps the bonuses at 0 after it.
    extended = bonuses_for(anneal_frames=400, hyperstate_weight=2.0)
    assert extended.weights(200)["hyperstate"] == 1.0
    assert extended.weights(400)["hyperstate"] == extended.weights(900)["hyperstate"] == 0.0


def test_each_bonus_is_normalised_by_its_own_return_scale():
    """A bonus ten thousand times larger adds the same normalised reward."""
    added = []
    for scale in (1.0, 1e4):
        bonuses = bonuses_for(vae_error_weight=0.0)
        bonuses.rnd = lambda x, scale=scale: scale * x.pow(2).sum(-1)  # a novelty of known scale
        obs = torch.randn(30, 4, 4, generator=torch.Generator().manual_seed(2))
        added.append(rollout_bonus(bonuses, obs))
    torch.testing.assert_close(added[0], added[1], rtol=1e-4, atol=0)
    assert added[0].std() > 0.1  # of order one, whatever the raw scale
    raw = bonuses_for(vae_error_weight=0.0, normalise=False)
    torch.testing.assert_close(rollout_bonus(raw, obs), novelty(raw, obs, torch.zeros(30, 4, 50)))


def test_a_rollouts_bonuses_are_scaled_step_by_step_as_they_accrue():
    """Each step's bonus is divided by the std of the bonus returns up to that step, not by the
    rollout's final std, and the discounted return restarts where the BAMDPs end."""
    bonuses = bonuses_for(vae_error_weight=0.0)
    bonuses.rnd = lambda x: x.pow(2).sum(-1)
    obs = torch.randn(30, 4, 4, generator=torch.Generator().manual_seed(3))
    over = [t in (9, 29) for t in range(30)]
    bonus = rollout_bonus(bonuses, obs, over)
    scaler, expected = ReturnScaler(4, 0.97, math.inf), []
    for t in range(30):
        expected.append(scaler(obs[t].pow(2).sum(-1), over[t]))
    torch.testing.assert_close(bonus, torch.stack(expected))


def test_the_trainers_rewards_carry_the_bonus_and_variBAD_gets_none():
    small = ["ppo.num_processes=2", "ppo.num_steps=100", "num_frames=100000", "ppo.normalise_rewards=false"]
    for algorithm in ("hyperx", "varibad"):
        trainer = Trainer(apply_overrides(default_config("TreasureMountain", algorithm), small))
        rollout = trainer.collect()
        bonus = rollout.rewards - rollout.transitions["rewards"]
        if algorithm == "hyperx":
            assert (bonus > 0).all()  # novelty is a squared error, never exactly 0
            stats = trainer.exploration.update(trainer.frames)
            assert stats["bonus/hyperstate"] > 0 and stats["bonus/vae_error"] > 0 and "bonus/rnd_loss" in stats
        else:
            assert trainer.exploration is None and torch.equal(bonus, torch.zeros_like(bonus))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_environment_has_usable_hyperx_defaults(env_id):
    assert "hyperx" in ALGORITHMS
    config = default_config(env_id, "hyperx")
    assert config.exploration.hyperstate_weight > 0 and config.exploration.vae_error_weight > 0
    assert default_config(env_id, "varibad").exploration == ExplorationConfig()  # no bonus
    bonuses = bonuses_for(env_id)
    assert bonuses.enabled and bonuses.rnd is not None


def test_an_error_bonus_without_a_decoder_is_refused():
    with pytest.raises(ValueError, match="reward decoder"):
        env = make_env("TreasureMountain")
        config = default_config("TreasureMountain", "oracle")
        agent = Agent(config.architecture, env.observation_spec, env.action_spec)
        ExplorationBonuses(ExplorationConfig(vae_error_weight=1.0), agent, 2, 0.9, 100)


def test_the_belief_oracle_acts_on_the_exact_belief_of_every_step(monkeypatch):
    config = apply_overrides(default_config("SparseHalfCheetahDir", "belief_oracle"),
                             ["ppo.num_processes=2", "ppo.num_steps=50"])
    arch = config.architecture
    assert (arch.oracle_task_dim, arch.oracle_input, arch.reward_decoder) == (2, "exact_belief", None)
    assert config.exploration.novelty_state_elements == ("torso/x",) and config.exploration.hyperstate_weight == 0
    trainer = Trainer(config)
    revealed_at = 20  # pretend both envs see a dense reward at their 20th step
    steps = iter(range(10_000))
    beliefs = {}

    def exact_beliefs(envs):
        t = next(steps)
        beliefs[t] = torch.tensor([[0.5, 0.5], [0.5, 0.5]]) if t < revealed_at else torch.tensor([[1.0, 0.0],
                                                                                                 [0.0, 1.0]])
        return beliefs[t]

    monkeypatch.setattr(type(trainer.envs), "exact_beliefs", exact_beliefs)
    rollout = trainer.collect()
    # The action at step t is chosen on the belief after the transitions before it.
    for t in range(50):
        assert torch.equal(rollout.beliefs[t], beliefs[t])
    with pytest.raises(ValueError, match="exact belief"):
        default_config("HalfCheetahDir", "belief_oracle")
    # With HyperX's hyper-state bonus, the novelty input is (x, exact belief).
    with_bonus = apply_overrides(config, ["exploration.hyperstate_weight=1.0"])
    bonuses = Trainer(with_bonus).exploration
    assert bonuses.rnd.prior[0].in_features == 1 + 2


def test_the_novelty_probes_walks_differ_only_in_finding_g2():
    from experiments.multistage_gridworld.multistage_novelty_probe import hyperstates_along, scripted_walks
    from sim_bridge.multi_stage_gridworld import TASKS

    bonuses = bonuses_for("MultiStageGridworld")
    for task in TASKS:
        with_g2, without_g2, leg = scripted_walks(task)
        _, cells, reached = hyperstates_along(bonuses.agent, bonuses, task, with_g2)
        _, unfound_cells, unfound_reached = hyperstates_along(bonuses.agent, bonuses, task, without_g2)
        assert reached == 3 and unfound_reached == 1, task
        assert cells[-leg:] == unfound_cells[-leg:], task
        assert cells[-1] == tuple(task[4:6]) and tuple(task[2:4]) not in unfound_cells


@pytest.mark.parametrize("trained_on", ["without", "with"])
def test_the_novelty_probe_compares_the_same_cells_under_the_two_beliefs(trained_on):
    from experiments.multistage_gridworld.multistage_novelty_probe import hyperstates_along, probe, scripted_walks
    from fastadapt_ros.belief_encoder import Belief
    from sim_bridge.multi_stage_gridworld import TASKS

    bonuses = bonuses_for("MultiStageGridworld", rnd_lr=1e-3)

    def knows_g2(belief, action, reward, next_obs):  # a belief that moves once G2 paid (untrained ones barely do)
        return Belief(belief.hidden, belief.mean + 3.0 * (reward.reshape(-1, 1) == 10.0), belief.logvar)

    bonuses.agent.update_belief = knows_g2
    tasks = TASKS[::12]
    seen = torch.cat([hyperstates_along(bonuses.agent, bonuses, task, walk)[0] for task in tasks
                      for walk in [scripted_walks(task)[0 if trained_on == "with" else 1]]])
    for _ in range(300):  # the predictor learns the hyper-states of one walk only
        bonuses.buffer.add(seen)
        bonuses._new_hyperstates = [seen]
        bonuses.update(frames=0, generator=torch.Generator().manual_seed(0))
    ratio = probe(bonuses.agent, bonuses, tasks)["ratio"]
    assert ((ratio > 2) if trained_on == "without" else (ratio < 0.5)).all(), ratio
