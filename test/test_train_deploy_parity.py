"""Train/deploy parity: the policy node over DDS and the trainer's batched encoder agree."""
from __future__ import annotations

import numpy as np
import torch
from rclpy.parameter import Parameter

from fastadapt_ros.checkpoint import load_checkpoint
from fastadapt_ros.policy_node import PolicyNode
from fastadapt_ros.wire_format import Transition, transition_label
from probe import TransitionDriver
from ros_harness import wait_for
from sim_bridge.bamdp import MultiEpisodeEnv
from sim_bridge.registry import make_env
from training.config import apply_overrides, default_config
from training.meta_train import train


def test_recorded_trajectory_gives_the_same_beliefs_in_the_node_and_the_trainer(ros, tmp_path):
    config = apply_overrides(default_config("HalfCheetahDir"), [
        "ppo.num_processes=2", "ppo.num_steps=400", "num_frames=1600", "ppo.epochs=1", "vae.precollect_len=0",
        "vae.batch_num_trajs=2", "vae.buffer_size=4", "log_interval=1", "eval_interval=1000"])
    train(config, tmp_path, log=lambda line: None, plots=False)
    checkpoint = tmp_path / "agent.safetensors"

    env = make_env("HalfCheetahDir")
    bamdp = MultiEpisodeEnv(env, episodes_per_task=2, seed=4)
    driver = ros.start(TransitionDriver, env_info={"env_id": env.env_id, "action_space": env.action_spec.to_dict()})
    policy = ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=str(checkpoint)),
                                                        Parameter("deterministic", value=False)])
    wait_for(lambda: driver.transition_pub.get_subscription_count() == 1
             and policy.action_pub.get_subscription_count() == 1
             and policy.belief_pub.get_subscription_count() == 1, 20, "driver matched to policy_node")

    # The driver plays the sim: every step goes to the node over DDS and its action comes back.
    label = transition_label(env.observation_spec.names)
    result, recorded = bamdp.start_task(), []
    for step in range(2 * (env.horizon + 1)):
        tr = Transition(step, 0, result.episode, result.t, result.reward, result.terminated, result.truncated,
                        result.episode_start, result.new_task, result.obs)
        driver.send(tr, label)
        wait_for(lambda: step in driver.actions and len(driver.beliefs) == step + 1, 10, f"the answer to {step}")
        recorded.append((tr, driver.actions[step], driver.beliefs[step]))
        result = bamdp.next_episode() if result.done else bamdp.step(driver.actions[step])

    # The trainer's batched encoder over the same transitions (episode starts are not transitions).
    agent, _ = load_checkpoint(checkpoint)
    transitions = [(i, tr) for i, (tr, _, _) in enumerate(recorded) if not tr.episode_start]
    actions = torch.tensor(np.stack([recorded[i - 1][1] for i, _ in transitions]), dtype=torch.float32)
    rewards = torch.tensor([[tr.reward] for _, tr in transitions], dtype=torch.float32)
    next_obs = torch.tensor(np.stack([tr.obs for _, tr in transitions]), dtype=torch.float32)
    with torch.no_grad():
        beliefs = agent.encoder.sequence(agent.prior(1), agent.encoder_action(actions)[:, None],
                                         rewards[:, None], next_obs[:, None])
    expected = np.zeros((len(recorded), 5))
    for (i, _), belief in zip(transitions, beliefs):
        expected[i] = belief.mean[0].numpy()
    for i, (tr, _, _) in enumerate(recorded):
        if tr.episode_start and i > 0:
            expected[i] = expected[i - 1]  # kept across the episodes of one task
    node_means = np.stack([mean for _, _, (mean, _) in recorded])
    np.testing.assert_allclose(node_means, expected, rtol=1e-4, atol=1e-5)
    assert np.abs(np.diff(node_means, axis=0)).max() > 1e-3  # the belief moved
