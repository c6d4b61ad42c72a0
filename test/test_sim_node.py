"""sim_node on its own: lockstep stepping, action checks, services, and policy node restarts."""
from __future__ import annotations

import numpy as np
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from fastadapt_ros.policy_node import PolicyNode
from fastadapt_ros.wire_format import SAFE_ACTION_LABEL
from probe import FakePolicy
from ros_harness import wait_for
from sim_bridge.sim_node import SimNode


def call(node, service, timeout=20):
    client = node.create_client(Trigger, service)
    assert client.wait_for_service(timeout_sec=timeout)
    future = client.call_async(Trigger.Request())
    wait_for(future.done, timeout, f"{service} response")
    return future.result()


def start_sim(ros, **params):
    overrides = [Parameter(k, value=v) for k, v in {"env": "Gridworld", "seed": 3, **params}.items()]
    return ros.start(SimNode, parameter_overrides=overrides)


def test_steps_only_on_valid_actions_for_the_pending_step(ros):
    fake = ros.start(FakePolicy)
    sim = start_sim(ros, resend_period_s=0.1)
    wait_for(lambda: 0 in fake.transitions, 20, "the first transition (re-sent until seen)")
    wait_for(lambda: fake.action_pub.get_subscription_count() == 1, 20, "the sim subscribed to actions")
    fake.act([2.0], step=0)  # right
    wait_for(lambda: 1 in fake.transitions, 10, "step 1")
    tr = fake.transitions[1]
    assert tr.obs.tolist() == [1.0, 0.0] and not tr.episode_start and tr.t == 1
    for bad in ([7.0], [1.5], [1.0, 2.0], [float("nan")]):
        fake.act(bad, step=1)
    fake.act([1.0], step=0)  # a late repeat for step 0: must not move the robot
    fake.act([1.0], label=SAFE_ACTION_LABEL)  # a stalled policy node's stand-in: for robots only
    wait_for(lambda: sim.actions_rejected == 4 and sim.stale_actions == 2, 10, "bad actions refused")
    assert sim.steps_published == 2 and sim.actions_applied == 1
    fake.act([1.0])  # unlabelled (another publisher): applied to the pending step
    wait_for(lambda: 2 in fake.transitions, 10, "step 2")
    assert fake.transitions[2].obs.tolist() == [1.0, 1.0]
    assert fake.task_msgs and fake.task_msgs[-1].tolist() == sim.bamdp.task.tolist()


def test_services_reset_the_episode_and_start_a_new_task_at_the_next_action(ros):
    fake = ros.start(FakePolicy)
    sim = start_sim(ros, resend_period_s=0.1, episodes_per_task=4)
    wait_for(lambda: 0 in fake.transitions, 20, "the first transition")
    wait_for(lambda: fake.action_pub.get_subscription_count() == 1, 20, "the sim subscribed to actions")
    step = 0
    for _ in range(3):
        fake.act([2.0], step=step)
        step += 1
        wait_for(lambda: step in fake.transitions, 10, f"step {step}")
    response = call(fake, "/sim_node/reset_episode")
    assert response.success and response.message == "episode reset starts at the next action (step 3 pending)"
    fake.act([2.0], step=step)
    step += 1
    wait_for(lambda: step in fake.transitions, 10, "the reset")
    tr = fake.transitions[step]
    assert tr.episode_start and not tr.new_task and tr.obs.tolist() == [0.0, 0.0] and tr.task == 0
    assert call(fake, "/sim_node/new_task").success
    fake.act([2.0], step=step)
    step += 1
    wait_for(lambda: step in fake.transitions, 10, "the new task")
    tr = fake.transitions[step]
    assert tr.episode_start and tr.new_task and tr.task == 1 and tr.episode == 0
    wait_for(lambda: len(fake.task_msgs) == 2, 10, "the second task on the task topic")
    assert len(sim.episode_returns) == 1  # the cut-short episode; the reset one had no step yet


def test_a_request_before_the_loop_starts_says_so(ros):
    fake = ros.start(FakePolicy)
    sim = start_sim(ros, min_subscribers=3)  # one listens: the loop does not start
    response = call(fake, "/sim_node/new_task")
    assert response.success and response.message == ("new task starts at the first action (the first transition "
                                                     "waits for 3 subscriber(s))")
    assert sim.steps_published == 0


def test_loop_survives_a_policy_node_that_starts_late_and_restarts(ros):
    sim = start_sim(ros, env="HalfCheetahDir", resend_period_s=0.2)
    policy = ros.start(PolicyNode)  # after the sim: it never saw the first transition
    wait_for(lambda: sim.steps_published > 50, 30, "the loop to run with a late policy node")
    ros.stop(policy)
    stopped_at = sim.steps_published
    policy = ros.start(PolicyNode)
    wait_for(lambda: sim.steps_published > stopped_at + 50, 30, "the loop to run again after a restart")
    assert sim.actions_rejected == 0
    assert policy.transitions_processed >= 50
    returns = np.asarray(sim.episode_returns)
    assert np.all(np.isfinite(returns))
