"""The checkpoints shipped in checkpoints/ still load and fit their environments."""
from __future__ import annotations

from pathlib import Path

import pytest

from fastadapt_ros.checkpoint import load_checkpoint
from fastadapt_ros.policy_node import LoadedModel, default_checkpoint
from sim_bridge.registry import make_env

SHIPPED = sorted((Path(__file__).resolve().parents[1] / "checkpoints").glob("*.safetensors"))


def test_the_default_checkpoint_is_shipped():
    assert Path(default_checkpoint()) in SHIPPED


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_checkpoint_loads_fits_its_env_and_deploys(path):
    agent, info = load_checkpoint(path)
    env = make_env(info.env_id)
    assert info.observation_space == env.observation_spec and info.action_space == env.action_spec
    assert info.algorithm in ("varibad", "hyperx") and info.frames > 0 and info.training_config is not None
    assert agent.reward_decoder is not None  # the belief can be drawn per cell / checked against rewards
    assert LoadedModel.load(str(path)).info == info
