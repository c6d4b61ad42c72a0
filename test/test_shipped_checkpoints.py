"""The checkpoints shipped in checkpoints/ still load and fit their environments."""
from __future__ import annotations

from pathlib import Path

import pytest

from fastadapt_ros.checkpoint import load_checkpoint, load_deployable
from fastadapt_ros.gradient_adaptation import METHODS as GRADIENT_METHODS
from fastadapt_ros.policy_node import LoadedModel, default_checkpoint
from sim_bridge.registry import make_env

SHIPPED = sorted((Path(__file__).resolve().parents[1] / "checkpoints").glob("*.safetensors"))


def test_the_default_checkpoint_is_shipped():
    assert Path(default_checkpoint()) in SHIPPED


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_checkpoint_loads_fits_its_env_and_deploys(path):
    agent, info = load_deployable(path)
    env = make_env(info.env_id)
    assert info.observation_space == env.observation_spec and info.action_space == env.action_spec
    assert info.frames > 0 and info.training_config is not None
    if info.algorithm == "meliba":  # its decoder predicts the other agent's moves
        assert agent.action_decoder is not None
    elif info.algorithm not in GRADIENT_METHODS:  # CAVIA and MAML have no decoder
        assert info.algorithm in ("varibad", "hyperx")
        assert agent.reward_decoder is not None  # the belief can be drawn per cell / checked against rewards
    assert LoadedModel.load(str(path)).info == info


def test_the_shipped_treasure_mountain_belief_holds_the_treasure_once_the_top_is_seen():
    from experiments.belief_probe import held_out_r2
    from experiments.treasure_mountain.treasure_hint_probe import (AFTER_HINT_STEP, BEFORE_HINT_STEP,
                                                                   climb_then_act, evenly_spaced_treasures)

    agent, _ = load_checkpoint(Path(default_checkpoint()).with_name("TreasureMountain-hyperx.safetensors"))
    treasures = evenly_spaced_treasures(24)
    means = climb_then_act(agent, treasures)["means"]
    assert held_out_r2(means[BEFORE_HINT_STEP], treasures).max() < 0.2  # nothing tells it yet
    assert held_out_r2(means[AFTER_HINT_STEP], treasures).min() > 0.9  # the hint, read off the top


def test_the_shipped_multi_stage_agent_goes_back_for_g3_when_g2_is_on_the_right():
    from sim_bridge.multi_stage_gridworld import side_of
    from training.behaviour_report import MULTI_STAGE, multi_stage_stage
    from training.evaluate import test_rollout

    agent, info = load_checkpoint(Path(default_checkpoint()).with_name("MultiStageGridworld-hyperx.safetensors"))
    rollout = test_rollout(agent, info.env_id, 48, 1, seed=0, deterministic=True)
    right = [i for i, task in enumerate(rollout.tasks) if side_of(task[:2]) == "right"]
    assert len(right) >= 12
    assert {multi_stage_stage(rollout.rewards[:, i]) for i in right} == {MULTI_STAGE[0]}  # G1, G2, then G3


def test_the_belief_trace_is_the_spread_across_tasks_over_the_posterior_std():
    import numpy as np

    from experiments.treasure_mountain.treasure_hint_probe import belief_trace

    task = np.repeat([-1.0, 1.0], 200)  # std 1
    means = np.stack([0.2 * task, np.full(400, 5.0), 0.05 * task], axis=1)  # spreads 0.2, 0, 0.05
    logvars = np.log(np.array([0.5, 0.1, 0.1]) ** 2) * np.ones((400, 1))  # posterior stds 0.5, 0.1, 0.1
    assert belief_trace(means, logvars) == pytest.approx(0.5)  # the third dimension: 0.05 / 0.1
    assert belief_trace(means * 10, logvars + 2 * np.log(10)) == pytest.approx(0.5)  # scale-free


def test_the_shipped_ml1_reach_agent_reaches_test_goals_in_its_first_episode():
    from training.evaluate import test_rollout

    agent, info = load_checkpoint(Path(default_checkpoint()).with_name("ML1ReachFreshGoals-varibad.safetensors"))
    rollout = test_rollout(agent, info.env_id, 20, 1, seed=0, deterministic=True)  # the benchmark's test goals
    assert rollout.successes[:, 0].mean() >= 0.35  # this agent: 0.5; the run's 3.264e7 snapshot: 0


def test_the_shipped_fixed_object_reach_agent_reaches_test_goals_in_its_first_episode():
    from training.evaluate import task_set, test_rollout

    agent, info = load_checkpoint(Path(default_checkpoint()).with_name(
        "ML1ReachRewardV1Horizon150FixedObject-varibad.safetensors"))
    held_out = task_set(info.env_id, train_tasks=False)[:20]
    rollout = test_rollout(agent, info.env_id, 20, 1, seed=0, deterministic=True, fixed_tasks=held_out)
    assert rollout.successes[:, 0].mean() >= 0.85  # this agent: 0.95 on these 20 of the 50


def test_the_shipped_meliba_agent_tells_the_three_drivers_apart_by_its_character_latent():
    import numpy as np

    from training.evaluate import test_rollout

    agent, info = load_checkpoint(Path(default_checkpoint()).with_name("GameOfChicken-meliba.safetensors"))
    rollout = test_rollout(agent, info.env_id, None, 1, seed=0, deterministic=True)  # T4T-1, -2, -3 once each
    assert rollout.returns[:, 0].tolist() == [49.0, 33.0, 25.0]  # the Bayes-optimal return against each
    m, std = rollout.means[..., :2], np.exp(0.5 * rollout.logvars[..., :2])
    gap = lambda step, i, j: np.linalg.norm(m[step, i] - m[step, j])  # noqa: E731
    # One prior before round 1; after round 2 T4T-1 (which swerved) stands apart, while T4T-2 and -3
    # have moved alike and share one belief; from round 3 on all three lie more than a posterior
    # std apart, and each type's std has shrunk by the end.
    assert gap(0, 0, 1) == gap(0, 0, 2) == 0
    assert min(gap(2, 0, 1), gap(2, 0, 2)) > std[2].max() and gap(2, 1, 2) < 1e-6
    for step in range(3, 14):
        assert min(gap(step, i, j) for i, j in ((0, 1), (0, 2), (1, 2))) > std[step].max()
    assert np.all(std[13].max(1) < std[1].max(1))
