"""variBAD's decoders broadcast one latent over many transitions exactly as the plain MLP would."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from fastadapt_ros.agent import Agent
from sim_bridge.registry import make_env
from training.config import default_config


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


def test_the_state_decoder_equals_its_mlp_on_broadcast_inputs(agent):
    d = agent.state_decoder
    g = torch.Generator().manual_seed(1)
    latent, prev_obs, action = (torch.randn(*shape, generator=g) for shape in ((6, 1, 25), (1, 4, 4), (1, 4, 2)))
    inputs = [latent, F.relu(d.state_embedding(prev_obs)), F.relu(d.action_embedding(action))]
    prediction = d(latent, prev_obs, action)
    assert prediction.shape == (6, 4, 4)
    torch.testing.assert_close(prediction, plain_mlp(d, inputs))
