"""Swapping the policy node's checkpoint at runtime through the parameter service, over DDS."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter

from fastadapt_ros.agent import Agent
from fastadapt_ros.checkpoint import CheckpointInfo, load_checkpoint, save_checkpoint
from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
from fastadapt_ros.policy_node import PolicyNode
from fastadapt_ros.wire_format import Transition, transition_label
from probe import TransitionDriver
from ros_harness import wait_for
from sim_bridge.registry import make_env
from training.config import default_config

ENV = "HalfCheetahDir"


class OfflineReplica:
    """The agent run outside ROS on the same transitions: what the node must publish."""

    def __init__(self, path):
        self.agent, _ = load_checkpoint(path)
        self.belief = self.agent.prior(1)

    def step(self, tr: Transition, prev_action):
        is_transition = not tr.episode_start and prev_action is not None
        prev = torch.as_tensor(prev_action if prev_action is not None else np.zeros(6), dtype=torch.float32)[None]
        with torch.no_grad():
            self.belief, out = self.agent.step(
                self.belief, torch.as_tensor(tr.obs, dtype=torch.float32)[None], prev,
                torch.tensor([tr.reward]), torch.tensor([is_transition]), torch.tensor([tr.new_task]), True)
        return self.agent.applied_action(out.action)[0].numpy(), self.belief.mean[0].numpy()


@pytest.fixture
def loop(ros, tmp_path):
    env = make_env(ENV)
    paths = {name: make_untrained_checkpoint(e, tmp_path / f"{name}.safetensors", seed)
             for name, e, seed in (("a", ENV, 1), ("b", ENV, 2), ("grid", "Gridworld", 0))}
    oracle = default_config(ENV, "oracle").architecture
    paths["oracle"] = save_checkpoint(
        tmp_path / "oracle.safetensors", Agent(oracle, env.observation_spec, env.action_spec),
        CheckpointInfo(ENV, "oracle", oracle, env.observation_spec, env.action_spec))
    info = {"env_id": ENV, "observation_space": env.observation_spec.to_dict(),
            "action_space": env.action_spec.to_dict()}
    driver = ros.start(TransitionDriver, env_info=info)
    policy = ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=str(paths["a"]))])
    wait_for(lambda: driver.transition_pub.get_subscription_count() == 1
             and policy.action_pub.get_subscription_count() == 1
             and policy.belief_pub.get_subscription_count() == 1, 20, "driver matched to policy_node")
    client = driver.create_client(SetParameters, "/policy_node/set_parameters")
    assert client.wait_for_service(timeout_sec=20)
    return driver, policy, client, paths, transition_label(env.observation_spec.names)


def set_checkpoint(client, path):
    value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=str(path))
    future = client.call_async(SetParameters.Request(parameters=[ParameterMsg(name="checkpoint", value=value)]))
    wait_for(future.done, 20, "set_parameters response")
    return future.result().results[0]


def test_swap_accepted_resets_belief_and_new_model_acts_and_bad_swaps_leave_it_acting(loop, tmp_path):
    driver, policy, client, paths, label = loop
    rng = np.random.default_rng(0)
    replica = OfflineReplica(paths["a"])
    prev_action = None
    step = 0

    def send_and_check(replica, episode_start=False, new_task=False):
        nonlocal prev_action, step
        tr = Transition(step, 0, 0, 0 if episode_start else step, float(rng.normal()), False, False,
                        episode_start, new_task, rng.normal(size=20))
        before = len(driver.beliefs)
        driver.send(tr, label)
        wait_for(lambda: step in driver.actions and len(driver.beliefs) == before + 1, 10,
                 f"the action for step {step}")
        expected_action, expected_mean = replica.step(tr, prev_action)
        np.testing.assert_allclose(driver.actions[step], expected_action, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(driver.beliefs[-1][0], expected_mean, rtol=1e-5, atol=1e-6)
        prev_action = driver.actions[step]
        step += 1

    send_and_check(replica, episode_start=True, new_task=True)
    for _ in range(4):
        send_and_check(replica)
    assert np.any(driver.beliefs[-1][0] != 0)

    result = set_checkpoint(client, paths["b"])
    assert result.successful, result.reason
    # The next transition is filtered from the prior by the new model (A's belief is gone).
    replica = OfflineReplica(paths["b"])
    send_and_check(replica)
    send_and_check(replica)

    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(paths["b"].read_bytes()[:5000])
    for bad, why in ((paths["grid"], "observation"), (corrupt, "not a readable safetensors"),
                     (paths["oracle"], "oracle acts on the true task"),
                     (tmp_path / "missing.safetensors", "no such checkpoint")):
        result = set_checkpoint(client, bad)
        assert not result.successful and why in result.reason, result.reason
        send_and_check(replica)  # B still acting, its belief carried on
    assert policy.get_parameter("checkpoint").value == str(paths["b"])
    assert policy.transitions_rejected == 0


def test_mismatched_stream_is_refused_without_acting(loop):
    driver, policy, client, paths, label = loop
    wrong = transition_label([f"joint{i}" for i in range(20)])
    driver.send(Transition(0, 0, 0, 0, 0.0, False, False, True, True, np.zeros(20)), wrong)
    wait_for(lambda: policy.transitions_rejected == 1, 10, "the stream to be refused")
    # Malformed data under the right label: wrong length, then NaN.
    driver.send_raw([0.0] * 12, label)
    wait_for(lambda: policy.transitions_rejected == 2, 10, "the short transition to be refused")
    driver.send_raw([1.0, 0, 0, 1, float("nan")] + [0.0] * 24, label)
    wait_for(lambda: policy.transitions_rejected == 3, 10, "the NaN transition to be refused")
    assert driver.actions == {} and policy.transitions_processed == 0
    # A checkpoint for another stream is refused once the stream is known.
    driver.send(Transition(1, 0, 0, 0, 0.0, False, False, True, True, np.zeros(20)), label)
    wait_for(lambda: 1 in driver.actions, 10, "an action for a fitting transition")
    assert not set_checkpoint(client, paths["grid"]).successful


def test_a_model_that_does_not_fit_the_announced_action_space_does_not_act(ros, tmp_path):
    env = make_env(ENV)
    path = make_untrained_checkpoint(ENV, tmp_path / "a.safetensors", 1)
    actions = {**env.action_spec.to_dict(), "names": ["j0", "j1", "j2", "j3", "j4", "j5"]}
    info = {"env_id": "SomeOtherRobot", "observation_space": env.observation_spec.to_dict(),
            "action_space": actions}
    policy = ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=str(path))])
    driver = ros.start(TransitionDriver, env_info=info)
    wait_for(lambda: policy._streams.env() is not None, 20, "env_info at the policy node")
    wait_for(lambda: driver.transition_pub.get_subscription_count() == 1, 20, "policy_node subscribed")
    driver.send(Transition(0, 0, 0, 0, 0.0, False, False, True, True, np.zeros(20)),
                transition_label(env.observation_spec.names))
    wait_for(lambda: policy.transitions_rejected == 1, 10, "the transition to be refused")
    assert driver.actions == {} and policy.transitions_processed == 0
