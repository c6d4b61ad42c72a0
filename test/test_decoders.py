"""variBAD's decoders: one latent broadcast over many transitions as the plain MLP would decode
them, and reward targets normalised by the largest reward seen."""
from __future__ import annotations

from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from fastadapt_ros.agent import Agent
from fastadapt_ros.checkpoint import CheckpointInfo, load_checkpoint, save_checkpoint
from fastadapt_ros.reward_decoder import RewardDecoder, take_cells
from sim_bridge.registry import make_env
from training.config import apply_overrides, default_config
from training.meta_train import Trainer


@pytest.fixture(scope="module")
def agent() -> Agent:
    config = default_config("TreasureMountain", "hyperx")  # reward and state decoders
    env = make_env("TreasureMountain")
    torch.manual_seed(0)
    return Agent(config.architecture, env.observation_spec, env.action_spec)


def plain_mlp(decoder, inputs: list[torch.Tensor]) -> torch.Tensor:
    """The decoder's layers on the explicitly broadcast concatenation of its inputs."""
    shape = torch.broadcast_shapes(*(x.shape[:-1] for x in inputs))
    return decoder.head(decoder.trunk(torch.cat([x.expand(*shape, x.shape[-1]) for x in inputs], -1)))


def test_the_reward_decoder_equals_its_mlp_on_broadcast_inputs(agent):
    d = agent.reward_decoder
    g = torch.Generator().manual_seed(0)
    latent, prev_obs, action, next_obs = (torch.randn(*shape, generator=g)
                                          for shape in ((7, 1, 3, 25), (1, 5, 3, 4), (1, 5, 3, 2), (1, 5, 3, 4)))
    inputs = [latent, F.relu(d.state_embedding(next_obs)), F.relu(d.state_embedding(prev_obs)),
              F.relu(d.action_embedding(action))]
    prediction = d(latent, prev_obs, action, next_obs)
    assert prediction.shape == (7, 5, 3)
    torch.testing.assert_close(prediction, plain_mlp(d, inputs).squeeze(-1))


def test_a_per_cell_decoder_reads_the_next_states_cell_from_the_latents_outputs():
    arch = default_config("Gridworld").architecture
    assert arch.reward_decoder.cell_grid == (5, 5)
    env = make_env("Gridworld")
    torch.manual_seed(0)
    d = Agent(arch, env.observation_spec, env.action_spec).reward_decoder
    latent = torch.randn(7, 1, 3, 5)
    cells = torch.tensor([[x, y] for x in range(5) for y in range(5)], dtype=torch.float32)
    next_obs = cells[None, :, None].expand(1, 25, 3, 2)
    prediction = d(latent, None, None, next_obs)
    assert prediction.shape == (7, 25, 3)
    # Cell (x, y) is output 5x + y, whatever the previous state or action.
    torch.testing.assert_close(prediction, d.head(d.trunk(latent)).squeeze(1).transpose(1, 2))
    # Off-grid or fractional states fall on the nearest cell.
    off_grid = torch.tensor([[-1.0, 0.2], [7.0, 3.6], [2.4, 5.0]])
    assert d.cell_of(off_grid).tolist() == [0, 24, 14]
    with pytest.raises(ValueError, match=r"one output per cell of a \(5, 5\) grid needs states of 2 coordinates"):
        RewardDecoder(arch.reward_decoder, 5, 3, 5)
    with pytest.raises(ValueError, match="reads raw states: vae_normalised_states must be off"):
        Agent(replace(arch, vae_normalised_states=True), env.observation_spec, env.action_spec)


@pytest.mark.parametrize("outputs_shape,cells_shape", [
    ((7, 1, 5, 25), (1, 6, 5)),  # the ELBO's: every step's cell from every latent
    ((5, 25), (5,)), ((25,), (3, 4)), ((3, 1, 25), (4,)), ((2, 3, 4, 25), (3, 1)), ((1, 1, 25), (2, 3)),
])
def test_cells_are_taken_as_from_the_broadcast_outputs_with_the_same_gradients(outputs_shape, cells_shape):
    generator = torch.Generator().manual_seed(0)
    outputs = torch.randn(outputs_shape, generator=generator, requires_grad=True)
    cells = torch.randint(25, cells_shape, generator=generator)
    shape = torch.broadcast_shapes(outputs.shape[:-1], cells.shape)
    expected = outputs.expand(*shape, 25).gather(-1, cells.expand(shape)[..., None]).squeeze(-1)
    taken = take_cells(outputs, cells)
    assert taken.shape == shape and torch.equal(taken, expected)
    weights = torch.randn(shape, generator=generator)
    (ours,) = torch.autograd.grad((taken * weights).sum(), outputs)
    (theirs,) = torch.autograd.grad((expected * weights).sum(), outputs)
    torch.testing.assert_close(ours, theirs)


def test_the_state_decoder_equals_its_mlp_on_broadcast_inputs(agent):
    d = agent.state_decoder
    g = torch.Generator().manual_seed(1)
    latent, prev_obs, action = (torch.randn(*shape, generator=g) for shape in ((6, 1, 25), (1, 4, 4), (1, 4, 2)))
    inputs = [latent, F.relu(d.state_embedding(prev_obs)), F.relu(d.action_embedding(action))]
    prediction = d(latent, prev_obs, action)
    assert prediction.shape == (6, 4, 4)
    torch.testing.assert_close(prediction, plain_mlp(d, inputs))


def test_normalised_targets_are_rewards_over_the_largest_seen_and_read_back_in_reward_units(agent):
    d = agent.reward_decoder
    assert d.arch.normalise_targets  # Treasure Mountain's setting (HyperX table)
    fresh = RewardDecoder(d.arch, 25, 4, 2)
    fresh.observe_rewards(torch.tensor([0.2, -0.5]))
    assert float(fresh.reward_scale) == 1.0  # at least 1: small rewards are not blown up
    d.observe_rewards(torch.tensor([-5.5, 3.0]))
    d.observe_rewards(torch.tensor([[10.0, -5.0], [0.0, 2.0]]))
    d.observe_rewards(torch.tensor([1.0]))  # never narrows
    assert float(d.reward_scale) == 10.0
    prediction = torch.tensor([0.5, -0.25])
    torch.testing.assert_close(d.reconstruction_loss(prediction, torch.tensor([10.0, -5.0])),
                               torch.tensor([0.25, 0.0625]))
    torch.testing.assert_close(d.expected_reward_signal(prediction), torch.tensor([5.0, -2.5]))


def test_the_target_scale_travels_in_the_checkpoint(agent, tmp_path):
    env = make_env("TreasureMountain")
    agent.reward_decoder.observe_rewards(torch.tensor([10.0]))
    info = CheckpointInfo("TreasureMountain", "hyperx", agent.arch, env.observation_spec, env.action_spec)
    loaded, info = load_checkpoint(save_checkpoint(tmp_path / "agent.safetensors", agent, info))
    assert info.architecture.reward_decoder.normalise_targets and float(loaded.reward_decoder.reward_scale) == 10.0


def test_the_trainer_scales_the_targets_to_the_rewards_it_collected():
    config = apply_overrides(default_config("TreasureMountain", "hyperx"), ["ppo.num_processes=2", "ppo.num_steps=100"])
    trainer = Trainer(config)
    rollout = trainer.collect()
    assert float(trainer.agent.reward_decoder.reward_scale) == float(rollout.transitions["rewards"].abs().max()) > 0
    unnormalised = apply_overrides(config, ["architecture.reward_decoder.normalise_targets=false"])
    assert not hasattr(Trainer(unnormalised).agent.reward_decoder, "reward_scale")


def test_normalised_targets_need_a_gaussian_likelihood():
    arch = replace(default_config("Gridworld").architecture.reward_decoder, normalise_targets=True)
    with pytest.raises(ValueError, match="Gaussian"):
        RewardDecoder(arch, 5, 2, 5)
