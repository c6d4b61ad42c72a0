"""policy_node under bad input, stalls and swaps at full rate, over real DDS."""
from __future__ import annotations

import pickle
import threading

from dataclasses import replace

import numpy as np
import torch
from rclpy.parameter import Parameter

from fastadapt_ros.agent import Agent
from fastadapt_ros.belief_encoder import Belief
from fastadapt_ros.checkpoint import load_checkpoint, save_checkpoint
from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
from fastadapt_ros.policy_node import PolicyNode
from fastadapt_ros.wire_format import Transition, transition_label
from probe import Probe, TransitionDriver
from ros_harness import wait_for
from sim_bridge.registry import make_env
from sim_bridge.sim_node import SimNode

ENV = "HalfCheetahDir"
OK, WARN = 0, 1


def env_info(env) -> dict:
    return {"env_id": env.env_id, "observation_space": env.observation_spec.to_dict(),
            "action_space": env.action_spec.to_dict()}


def start_pair(ros, checkpoint, **params):
    env = make_env(ENV)
    driver = ros.start(TransitionDriver, env_info=env_info(env))
    overrides = [Parameter("checkpoint", value=str(checkpoint))] + [Parameter(k, value=v) for k, v in params.items()]
    policy = ros.start(PolicyNode, parameter_overrides=overrides)
    wait_for(lambda: driver.transition_pub.get_subscription_count() == 1
             and policy.action_pub.get_subscription_count() == 1
             and policy.diagnostics_pub.get_subscription_count() >= 1, 20, "driver matched to policy_node")
    return driver, policy, transition_label(env.observation_spec.names)


def start_watched_sim(probe, policy, ros, **params):
    """A sim whose every message, and every reply to it, reaches ``probe``."""
    wait_for(lambda: all(p.get_subscription_count() >= 1 for p in (policy.action_pub, policy.belief_pub,
                                                                    policy.surprise_pub)), 20, "probe matched")
    overrides = {"env": ENV, "min_subscribers": 2, **params}
    return ros.start(SimNode, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])


def transition(step, t, obs, reward=0.0, start=False):
    return Transition(step, 0, 0, t, reward, False, False, start, start and step == 0, obs)


def test_bad_transitions_are_rejected_counted_on_diagnostics_and_never_acted_on(ros, tmp_path):
    driver, policy, label = start_pair(ros, make_untrained_checkpoint(ENV, tmp_path / "a.safetensors", 1))
    obs = np.linspace(-1, 1, 20)
    driver.send(transition(0, 0, obs, start=True), label)
    wait_for(lambda: 0 in driver.actions, 10, "the first action")
    good = [0, 1, 0, 0, 1, 0.5, 0, 0, 0, 0, *obs]  # stream 0, step 1, t 1, reward 0.5
    bad = {
        "wrong length": ([*good[:-1]], "malformed"),
        "missing reward": ([*good[:5], *good[6:]], "malformed"),
        "NaN": ([*good[:5], float("nan"), *good[6:]], "malformed"),
        "inf": ([*good[:10], float("inf"), *good[11:]], "malformed"),
        "conflicting duplicate of step 0": ([0, 0, *good[2:]], "conflicting_duplicate"),
    }
    for what, (data, reason) in bad.items():
        before = policy.counts[reason]
        driver.send_raw(data, label)
        wait_for(lambda: policy.counts[reason] == before + 1, 10, f"the {what} transition to be refused")
    driver.send_raw(good, transition_label([f"joint{i}" for i in range(20)]))
    wait_for(lambda: policy.counts["obs_mismatch"] == 1, 10, "the wrong element names to be refused")
    assert set(driver.actions) == {0} and driver.action_count[0] == 1

    driver.send_raw(good, label)  # the stream goes on where it was
    wait_for(lambda: 1 in driver.actions, 10, "the action for step 1")
    driver.send_raw([0, 0, *good[2:5], 0, 0, 0, 0, 0, *obs], label)  # an old step, not a new task
    wait_for(lambda: policy.counts["out_of_order"] == 1, 10, "the out-of-order transition to be refused")
    assert set(driver.actions) == {0, 1} and policy.transitions_processed == 2

    def reported():
        return [d for d in driver.diagnostics if d.get("out_of_order") == "1"]
    wait_for(lambda: reported(), 10, "diagnostics counting the rejections")
    report = reported()[-1]
    assert report["malformed"] == "4" and report["conflicting_duplicate"] == "1" and report["obs_mismatch"] == "1"
    assert report["processed"] == "2" and report["checkpoint"].endswith("a.safetensors")
    assert any(d["level"] == WARN and "rejected" in d["message"] for d in driver.diagnostics)


def test_actions_are_clipped_to_the_checkpoints_bounds(ros, tmp_path):
    path = make_untrained_checkpoint(ENV, tmp_path / "wild.safetensors", 1)
    _, info = load_checkpoint(path)
    # An unsquashed mean pushed far outside [-1, 1].
    arch = replace(info.architecture, policy=replace(info.architecture.policy, squash_action_mean=False))
    agent = Agent(arch, info.observation_space, info.action_space)
    with torch.no_grad():
        agent.policy.action_head.bias.copy_(torch.tensor([50.0, -50.0, 50.0, -50.0, 0.0, 0.0]))
    save_checkpoint(path, agent, replace(info, architecture=arch))
    driver, policy, label = start_pair(ros, path, stall_timeout_s=0.2, diagnostics_period_s=0.2)
    driver.send(transition(0, 0, np.zeros(20), start=True), label)
    wait_for(lambda: 0 in driver.actions, 10, "the action")
    action = driver.actions[0]
    low, high = np.array(info.action_space.low), np.array(info.action_space.high)
    assert np.all(action >= low) and np.all(action <= high)
    assert action[0] == high[0] and action[1] == low[1]
    # Stalled without a safe action configured: nothing is published.
    wait_for(lambda: any(d["message"].startswith("stalled") for d in driver.diagnostics), 10, "the stall")
    assert driver.safe_actions == [] and set(driver.actions) == {0}


def test_a_stalled_stream_gets_the_safe_action_and_the_loop_recovers(ros, tmp_path):
    path = make_untrained_checkpoint(ENV, tmp_path / "a.safetensors", 1)
    driver, policy, label = start_pair(ros, path, stall_timeout_s=0.3, safe_action=[0.0] * 6,
                                       diagnostics_period_s=0.2)
    obs = np.zeros(20)
    driver.send(transition(0, 0, obs, start=True), label)
    wait_for(lambda: 0 in driver.actions, 10, "the first action")
    wait_for(lambda: len(driver.safe_actions) >= 3, 10, "safe actions while no transition comes")
    assert all(a.tolist() == [0.0] * 6 for a in driver.safe_actions)
    wait_for(lambda: any(d["message"].startswith("stalled") and d["level"] == WARN for d in driver.diagnostics),
             10, "diagnostics saying the loop stalled")
    driver.send(transition(1, 1, obs, reward=0.1), label)
    wait_for(lambda: 1 in driver.actions, 10, "the action once transitions are back")
    n = len(driver.diagnostics)
    wait_for(lambda: any(d["level"] == OK and d["message"] == "acting" for d in driver.diagnostics[n:]),
             10, "diagnostics back to OK")
    assert set(driver.actions) == {0, 1} and policy.counts["processed"] == 2
    policy.set_parameters([Parameter("safe_action", value=[0.0] * 5)])  # refused: wrong size
    assert list(policy.get_parameter("safe_action").value) == [0.0] * 6


class Pickled:
    """Whose unpickling would leave a mark; a checkpoint must never run it."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@torch.no_grad()
def test_checkpoint_swaps_at_full_rate_never_mix_models_or_miss_a_step(ros, tmp_path):
    paths = [make_untrained_checkpoint(ENV, tmp_path / f"{name}.safetensors", seed)
             for name, seed in (("a", 1), ("b", 2))]
    models = [load_checkpoint(p)[0] for p in paths]
    marker = tmp_path / "pickle-ran"
    pickled = tmp_path / "pickled.safetensors"
    pickled.write_bytes(pickle.dumps(Pickled(marker)))
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(paths[1].read_bytes()[:3000])

    probe = ros.start(Probe)
    policy = ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=str(paths[0]))])
    sim = start_watched_sim(probe, policy, ros, max_episodes=4)
    done = threading.Event()
    outcomes = []

    def swapper():
        swaps = [paths[1], corrupt, paths[0], pickled, paths[1], paths[0]] * 4
        for target in swaps:
            seen = policy.transitions_processed
            wait_for(lambda: policy.transitions_processed >= seen + 10 or sim.finished.is_set(), 30, "steps")
            if sim.finished.is_set():
                break
            outcomes.append(policy.set_parameters([Parameter("checkpoint", value=str(target))])[0].successful)
        done.set()

    thread = threading.Thread(target=swapper, daemon=True)
    thread.start()
    wait_for(sim.finished.is_set, 120, "four episodes")
    thread.join(30)
    assert done.is_set() and not marker.exists()
    assert outcomes.count(True) >= 6 and outcomes.count(False) >= 4

    wait_for(lambda: len(probe.belief_by_step) == sim.steps_published, 10, "the last beliefs")
    answered = sorted(probe.transitions)  # the last action ended the run: every step was answered
    assert answered == list(range(sim.steps_published)) == sorted(probe.actions)
    assert sim.actions_applied == len(answered)

    # Every action is exactly one model's policy on the belief it published with it, and
    # within a run of one model the beliefs are that model's filter, from the prior at the swap.
    runs, belief = [], None
    for s in answered:
        mean, logvar = (torch.as_tensor(v)[None] for v in probe.belief_by_step[s])
        obs = torch.as_tensor(probe.transitions[s].obs, dtype=torch.float32)[None]
        matches = [i for i, m in enumerate(models)
                   if np.allclose(m.applied_action(m.act(obs, Belief(None, mean, logvar), True).action)[0],
                                  probe.actions[s], atol=1e-5)]
        assert len(matches) == 1, f"step {s}: the action is {'no' if not matches else 'every'} model's"
        model = models[matches[0]]
        if not runs or runs[-1] != matches[0]:
            runs.append(matches[0])
            belief = model.prior(1)
        tr = probe.transitions[s]
        belief = model.prior(1) if tr.new_task else belief
        if not tr.episode_start:
            prev = torch.as_tensor(probe.actions[s - 1], dtype=torch.float32)[None]
            belief = model.update_belief(belief, prev, torch.tensor([tr.reward]), obs)
        np.testing.assert_allclose(belief.mean[0].numpy(), probe.belief_by_step[s][0], atol=1e-5)
        np.testing.assert_allclose(belief.logvar[0].numpy(), probe.belief_by_step[s][1], atol=1e-5)
    assert len(runs) == outcomes.count(True) + 1


def test_surprise_rises_when_the_task_leaves_the_training_distribution(ros):
    """The shipped cheetah knows directions -1 and +1; at +3 its belief cannot explain rewards."""
    mean_surprise = {}
    for direction in (1.0, 3.0):
        probe = ros.start(Probe)
        policy = ros.start(PolicyNode)
        sim = start_watched_sim(probe, policy, ros, task=[direction], max_episodes=1,
                                allow_task_outside_support=True)
        wait_for(sim.finished.is_set, 60, f"an episode in direction {direction}")
        wait_for(lambda: len(probe.surprise_by_step) >= 199, 10, "a surprise per transition")
        late = [v[2] for s, v in probe.surprise_by_step.items() if s >= 50]
        observed = {s: v[1] for s, v in probe.surprise_by_step.items()}
        assert all(observed[s] == probe.transitions[s].reward for s in observed)
        mean_surprise[direction] = float(np.mean(late))
        for node in (sim, policy, probe):
            ros.stop(node)
    assert mean_surprise[3.0] > 10 * mean_surprise[1.0], mean_surprise


def test_a_restarted_sim_is_picked_up_after_a_stall(ros):
    probe = ros.start(Probe)
    policy = ros.start(PolicyNode, parameter_overrides=[Parameter("stall_timeout_s", value=0.3),
                                                        Parameter("diagnostics_period_s", value=0.2)])
    sim = start_watched_sim(probe, policy, ros, max_episodes=1)
    wait_for(sim.finished.is_set, 60, "the first sim's episode")
    steps = sim.steps_published
    ros.stop(sim)
    wait_for(lambda: any(d["message"].startswith("stalled") for d in probe.diagnostics), 10, "the stall")
    sim = start_watched_sim(probe, policy, ros, max_episodes=1, seed=5)  # its steps count from 0 again
    wait_for(sim.finished.is_set, 60, "the restarted sim's episode")
    assert policy.transitions_processed == steps + sim.steps_published and policy.transitions_rejected == 0
