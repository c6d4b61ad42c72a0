"""sim_node and policy_node close the control loop over DDS, each in its own context."""
from __future__ import annotations

import numpy as np
import pytest
from rclpy.parameter import Parameter

from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
from fastadapt_ros.package_files import shipped_file
from fastadapt_ros.policy_node import PolicyNode, default_checkpoint
from probe import Probe
from ros_harness import wait_for
from sim_bridge.sim_node import SimNode

EPISODES_PER_TASK = 2
EPISODES = 3  # two tasks: the belief must reset at the second


@pytest.mark.parametrize("env_id", ["HalfCheetahDir", "Gridworld", "ML1Reach"])
def test_loop_runs_full_episodes_with_one_action_per_transition(ros, tmp_path, env_id):
    # HalfCheetahDir runs both nodes with their defaults: they must find and fit each other.
    policy_params, sim_params = [], []
    if env_id != "HalfCheetahDir":
        checkpoint = make_untrained_checkpoint(env_id, tmp_path / f"{env_id}.safetensors", seed=3)
        policy_params = [Parameter("checkpoint", value=str(checkpoint))]
        sim_params = [Parameter("env", value=env_id), Parameter("seed", value=7)]
    probe = ros.start(Probe)
    policy = ros.start(PolicyNode, parameter_overrides=policy_params)
    assert policy.get_parameter("checkpoint").value == default_checkpoint() or policy_params
    # Every action and belief must reach the probe, so match it to the policy node first.
    wait_for(lambda: probe.action_sub.get_publisher_count() == 1 and probe.belief_sub.get_publisher_count() == 1
             and policy.action_pub.get_subscription_count() == 1
             and policy.belief_pub.get_subscription_count() == 1, 20, "probe matched to policy_node")
    sim = ros.start(SimNode, parameter_overrides=sim_params + [
        Parameter("episodes_per_task", value=EPISODES_PER_TASK), Parameter("max_episodes", value=EPISODES)])
    wait_for(sim.finished.is_set, 120, f"{EPISODES} episodes of {env_id}")
    horizon = sim.env.horizon

    messages = EPISODES * (horizon + 1)  # an episode start, then H transitions
    assert sim.steps_published == messages
    assert sim.actions_applied == messages and sim.actions_rejected == 0
    assert policy.transitions_processed == messages and policy.transitions_rejected == 0
    assert len(sim.episode_returns) == EPISODES
    wait_for(lambda: len(probe.beliefs) == messages, 10, "every belief at the probe")
    # One answer per step (a step the sim re-sent while its answer was lost is answered again,
    # with the same action and step label).
    assert sorted(probe.actions) == list(range(messages))

    # The episode structure as the agent saw it (the probe may have joined a few steps late).
    for step, tr in probe.transitions.items():
        episode, t = divmod(step, horizon + 1)
        assert (tr.episode_start, tr.new_task) == (t == 0, t == 0 and episode % EPISODES_PER_TASK == 0)
        assert tr.truncated == (t == horizon) and tr.episode == episode % EPISODES_PER_TASK

    means = np.array([mean for mean, _ in probe.beliefs])
    logvars = np.array([logvar for _, logvar in probe.beliefs])
    second_task = EPISODES_PER_TASK * (horizon + 1)
    for start in (0, second_task):  # the prior at each new task ...
        assert np.all(means[start] == 0) and np.all(logvars[start] == 0)
        # ... and the belief moves as transitions come in
        assert np.abs(np.diff(means[start:start + horizon], axis=0)).max() > 1e-4
    # Kept across the episodes of one task: the second episode starts from the first's belief.
    assert np.array_equal(means[horizon + 1], means[horizon]) and np.any(means[horizon] != 0)
    # Actions are in the sim's action space.
    if sim.env.action_spec.is_discrete:
        assert all(a.shape == (1,) and a[0] in range(sim.env.action_spec.n) for a in probe.actions.values())
    else:
        low, high = np.array(sim.env.action_spec.low), np.array(sim.env.action_spec.high)
        assert all(a.shape == low.shape and np.all((a >= low) & (a <= high)) for a in probe.actions.values())


@pytest.mark.parametrize("partner", [1, 2, 3])
def test_the_shipped_meliba_agent_plays_chicken_bayes_optimally_over_dds(ros, partner):
    from training.chicken_bayes_optimal import bayes_optimal, play

    checkpoint = shipped_file("checkpoints", "GameOfChicken-meliba.safetensors")
    probe = ros.start(Probe)
    policy = ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=str(checkpoint))])
    wait_for(lambda: probe.belief_sub.get_publisher_count() == 1 and policy.belief_pub.get_subscription_count() == 1,
             20, "probe matched to policy_node")
    sim = ros.start(SimNode, parameter_overrides=[
        Parameter("env", value="GameOfChicken"), Parameter("task", value=[float(partner)]),
        Parameter("max_episodes", value=1)])
    wait_for(sim.finished.is_set, 60, f"a game against T4T-{partner}")
    _, optimal_return = play(bayes_optimal()[1], partner)
    assert sim.episode_returns == [pytest.approx(optimal_return)]
    wait_for(lambda: len(probe.beliefs) == sim.env.horizon + 1, 10, "every belief at the probe")
    # The belief over the other driver, its character m and mental state m_t, by name.
    assert probe.belief_labels == {"m_0,m_1,m_t_0,m_t_1"}
