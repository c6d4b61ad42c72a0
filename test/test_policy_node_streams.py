"""Which transition stream policy_node follows: stray and second publishers, sim restarts, and the
stream a swap or a cross-distribution checkpoint is judged against; over real DDS."""
from __future__ import annotations

import time

import numpy as np
from rclpy.parameter import Parameter

from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
from fastadapt_ros.policy_node import PolicyNode
from fastadapt_ros.wire_format import Transition, transition_label
from probe import Probe, TransitionDriver
from ros_harness import wait_for
from sim_bridge.sim_node import SimNode

OK, WARN, ERROR = 0, 1, 2
FAST = dict(stall_timeout_s=0.3, diagnostics_period_s=0.2)  # a stopped sim gives way at once
PATIENT = dict(stall_timeout_s=3.0)  # where the followed sim must stay live on a loaded machine


def start_policy(ros, checkpoint, **params):
    params = {"checkpoint": str(checkpoint), **FAST, **params}
    return ros.start(PolicyNode, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def start_sim(ros, env="Gridworld", **params):
    return ros.start(SimNode, parameter_overrides=[Parameter(k, value=v) for k, v in {"env": env, **params}.items()])


def runs_on(sim, steps=30, timeout=20.0):
    """Wait until ``sim`` has applied ``steps`` more actions."""
    target = sim.actions_applied + steps
    wait_for(lambda: sim.actions_applied >= target, timeout, f"{steps} more steps of stream {sim.stream_id}")


def stray(ros, policy):
    """A publisher on ``transition`` beside the sim, as `ros2 topic pub` is: no env_info."""
    driver = ros.start(TransitionDriver, env_info=None)
    wait_for(lambda: driver.transition_pub.get_subscription_count() >= 1, 20, "the stray matched to policy_node")
    return driver


def far_future(stream: int) -> Transition:
    return Transition(10**9, 0, 0, 3, 0.0, False, False, False, False, np.zeros(2), stream)


def test_a_stray_far_future_step_of_the_followed_stream_is_refused_and_the_loop_goes_on(ros, tmp_path):
    policy = start_policy(ros, make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors"), **PATIENT)
    sim = start_sim(ros)
    runs_on(sim)
    driver = stray(ros, policy)
    driver.send(far_future(sim.stream_id), transition_label(sim.env.observation_spec.names))
    wait_for(lambda: policy.counts["out_of_order"] == 1, 10, "the stray step to be refused")
    runs_on(sim)
    assert 10**9 not in driver.actions and policy.counts["other_stream"] == 0


def test_a_stray_of_another_stream_is_refused_while_the_followed_one_is_live(ros, tmp_path):
    policy = start_policy(ros, make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors"), **PATIENT)
    sim = start_sim(ros)
    runs_on(sim)
    driver = stray(ros, policy)
    label = transition_label(sim.env.observation_spec.names)
    for _ in range(3):
        driver.send(far_future(sim.stream_id + 1), label)
    wait_for(lambda: policy.counts["other_stream"] == 3, 10, "the other stream's transitions to be refused")
    runs_on(sim)
    assert policy._online.stream == sim.stream_id and 10**9 not in driver.actions
    wait_for(lambda: [d for d in driver.diagnostics if d["other_stream"] == "3"], 10,
             "diagnostics counting the refused stream")
    reports = [d for d in driver.diagnostics if "other_stream" in d["message"]]
    assert reports and all(d["level"] == WARN and d["stream"] == str(sim.stream_id) for d in reports)


def test_a_second_sim_waits_while_the_first_runs_and_takes_over_when_it_stops(ros, tmp_path):
    policy = start_policy(ros, make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors"), **PATIENT)
    first = start_sim(ros, seed=1)
    runs_on(first)
    second = start_sim(ros, seed=2)
    wait_for(lambda: policy.counts["other_stream"] >= 2, 10, "the second sim's (re-sent) first step refused")
    runs_on(first)
    # The first stream's actions name it: the second sim applies none of them.
    assert second.actions_applied == 0 and second.other_stream_actions > 0
    ros.stop(first)
    runs_on(second)
    assert policy._online.stream == second.stream_id and policy.counts["streams_followed"] == 2


def test_a_restarted_sim_is_followed_and_the_stall_ends_when_transitions_are_back(ros, tmp_path):
    probe = ros.start(Probe)
    policy = start_policy(ros, make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors"))
    for restart in range(3):
        sim = start_sim(ros, seed=restart)
        runs_on(sim, steps=100)
        n = len(probe.diagnostics)
        wait_for(lambda: any(d["message"] == "acting" and d["level"] == OK and d["stream"] == str(sim.stream_id)
                             for d in probe.diagnostics[n:]), 10, f"diagnostics OK while run {restart} goes on")
        assert not policy._stalled
        ros.stop(sim)
        wait_for(lambda: policy._stalled, 10, "the stall once the sim stopped")
    assert policy.counts["streams_followed"] == 3 and policy.transitions_rejected == 0


def cheetah_loop_stopped(ros, tmp_path):
    """A policy node that acted on a HalfCheetahDir sim, now stopped; and the two checkpoints."""
    cheetah = make_untrained_checkpoint("HalfCheetahDir", tmp_path / "cheetah.safetensors")
    grid = make_untrained_checkpoint("Gridworld", tmp_path / "grid.safetensors")
    policy = start_policy(ros, cheetah)
    sim = start_sim(ros, env="HalfCheetahDir")
    runs_on(sim, steps=5)
    assert not policy.set_parameters([Parameter("checkpoint", value=str(grid))])[0].successful
    ros.stop(sim)
    return policy, cheetah, grid


def test_swaps_are_checked_against_the_stream_running_now(ros, tmp_path):
    policy, cheetah, grid = cheetah_loop_stopped(ros, tmp_path)
    sim = start_sim(ros, env="Gridworld")  # the sim restarts with another env
    wait_for(lambda: policy._online.stream == sim.stream_id, 10, "the new stream followed")
    wait_for(lambda: policy.counts["env_mismatch"] + policy.counts["obs_mismatch"] > 0, 10,
             "the cheetah model refusing to act on Gridworld")
    result = policy.set_parameters([Parameter("checkpoint", value=str(grid))])[0]
    assert result.successful, result.reason
    runs_on(sim)
    result = policy.set_parameters([Parameter("checkpoint", value=str(cheetah))])[0]
    assert not result.successful and "observation" in result.reason


def test_a_checkpoint_of_another_distribution_acts_with_a_warning_or_is_refused_when_required(ros, tmp_path):
    grid = make_untrained_checkpoint("Gridworld", tmp_path / "grid.safetensors")
    multistage = make_untrained_checkpoint("MultiStageGridworld", tmp_path / "multistage.safetensors")
    probe = ros.start(Probe)
    policy = start_policy(ros, grid)
    sim = start_sim(ros, env="MultiStageGridworld")
    runs_on(sim)  # it acts: a generalisation test is a user's right ...
    wait_for(lambda: [d for d in probe.diagnostics if d["level"] == WARN and d["message"] ==
                      "acting on MultiStageGridworld with a checkpoint trained on Gridworld"], 10, "the warning")
    report = probe.diagnostics[-1]
    assert (report["env_id"], report["checkpoint_env_id"]) == ("MultiStageGridworld", "Gridworld")

    # ... unless the deployment requires the same env: then it stops acting, and says why.
    assert policy.set_parameters([Parameter("require_same_env", value=True)])[0].successful
    wait_for(lambda: policy.counts["env_mismatch"] > 0, 10, "the loop refused")
    applied = sim.actions_applied
    n = len(probe.diagnostics)
    wait_for(lambda: [d for d in probe.diagnostics[n:] if d["level"] == ERROR and "require_same_env" in d["message"]],
             10, "diagnostics saying why it does not act")
    assert sim.actions_applied == applied
    result = policy.set_parameters([Parameter("checkpoint", value=str(grid))])[0]
    assert not result.successful and "trained on Gridworld" in result.reason
    assert policy.set_parameters([Parameter("checkpoint", value=str(multistage))])[0].successful
    runs_on(sim)
    wait_for(lambda: probe.diagnostics[-1]["message"] == "acting" and probe.diagnostics[-1]["level"] == OK, 10,
             "diagnostics OK with the matching checkpoint")


def test_a_stream_the_model_cannot_act_on_gives_way_to_one_it_can(ros, tmp_path):
    policy = start_policy(ros, make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors"))
    wrong = start_sim(ros, env="SparsePointRobot")  # the same observation names, continuous actions
    wait_for(lambda: policy.counts["env_mismatch"] >= 2, 10, "the first stream refused by the model")
    right = start_sim(ros)  # the first one keeps re-sending its first step, live as a process
    runs_on(right)
    assert policy._online.stream == right.stream_id and wrong.actions_applied == 0


def test_a_repeating_stray_while_the_sim_restarts_gives_way_to_the_restarted_sim(ros, tmp_path):
    policy = start_policy(ros, make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors"))
    sim = start_sim(ros, seed=1)
    runs_on(sim)
    label = transition_label(sim.env.observation_spec.names)
    ros.stop(sim)
    driver = stray(ros, policy)
    copied = Transition(0, 0, 0, 0, 0.0, False, False, True, True, np.zeros(2), 12345)
    driver.create_timer(0.1, lambda: driver.send(copied, label))  # as `ros2 topic pub -r 10` of one transition
    wait_for(lambda: policy._online.stream == 12345, 20, "the stray taken up while no sim runs")
    restarted = start_sim(ros, seed=2)
    wait_for(lambda: restarted.actions_applied >= 30, 20, "the restarted sim followed")
    assert policy._online.stream == restarted.stream_id and policy.counts["repeated"] > 0


def test_a_swap_fits_a_restarted_sim_that_waits_for_subscribers(ros, tmp_path):
    policy, _, grid = cheetah_loop_stopped(ros, tmp_path)
    waiting = start_sim(ros, env="Gridworld", min_subscribers=5)  # announced, holding its first step
    wait_for(lambda: policy._streams.swap_target(time.monotonic(), 0.3)[1].env_id == "Gridworld", 10,
             "the waiting sim's env_info at the policy node")
    result = policy.set_parameters([Parameter("checkpoint", value=str(grid))])[0]
    assert result.successful, result.reason
    assert waiting.steps_published == 0


def test_require_same_env_does_not_act_on_a_stream_whose_env_is_unknown(ros, tmp_path):
    policy = start_policy(ros, make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors"),
                          require_same_env=True)
    driver = stray(ros, policy)  # transitions, but no env_info
    driver.send(Transition(0, 0, 0, 0, 0.0, False, False, True, True, np.zeros(2), 77), transition_label(("x", "y")))
    wait_for(lambda: policy.counts["env_mismatch"] == 1, 10, "the transition refused")
    assert driver.actions == {} and "env is not known" in policy._not_acting
