"""A CAVIA or MAML agent in the policy node, over DDS with a sim node: it adapts to each task by
its inner step, publishes its context, replays from a recording to the same contexts and
actions, and swaps with a variBAD agent under load."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter

from fastadapt_ros import replay
from fastadapt_ros.checkpoint import CheckpointInfo, load_deployable, save_checkpoint
from fastadapt_ros.context_policy import ContextPolicy
from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
from fastadapt_ros.online_agent import follower_for
from fastadapt_ros.policy_node import LoadedModel, PolicyNode
from fastadapt_ros.recorder_node import KNOWN_TOPICS, RecorderNode
from fastadapt_ros.recording import Recording
from fastadapt_ros.stream_choice import StreamEnv
from probe import Probe
from ros_harness import wait_for
from sim_bridge.registry import make_env
from sim_bridge.sim_node import SimNode
from training.gradient_meta_rl import default_gradient_config

ENV = "Navigation2D"
ROLLOUTS = 2  # adaptation episodes per inner step
EPISODES_PER_TASK = ROLLOUTS + 1  # and one episode adapted
TASKS = 2


def context_checkpoint(path, method: str, rollouts: int = ROLLOUTS, seed: int = 0):
    """An untrained CAVIA or MAML agent for Navigation2D that adapts after ``rollouts`` episodes."""
    env = make_env(ENV)
    config = default_gradient_config(ENV, method)
    config = replace(config, policy=replace(config.policy, rollouts_per_step=rollouts, hidden=(32, 32)))
    torch.manual_seed(seed)
    policy = ContextPolicy(config.policy, env.observation_spec.size, env.action_spec.network_size)
    return save_checkpoint(path, policy, CheckpointInfo(ENV, method, config.policy, env.observation_spec,
                                                        env.action_spec, training_config=config.to_dict()))


def set_checkpoint(client, path):
    value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=str(path))
    future = client.call_async(SetParameters.Request(parameters=[ParameterMsg(name="checkpoint", value=value)]))
    wait_for(future.done, 20, "set_parameters response")
    return future.result().results[0]


@pytest.mark.parametrize("method,inner_steps", [("cavia", 2), ("maml", 0)])
def test_the_node_adapts_at_each_task_publishes_its_context_and_the_recording_replays_alike(
        ros, tmp_path, capsys, method, inner_steps):
    """CAVIA takes two inner steps a task (the node's inner_steps; trained for one), MAML its one."""
    checkpoint = context_checkpoint(tmp_path / f"{method}.safetensors", method)
    steps_per_task = inner_steps or 1
    episodes_per_task = ROLLOUTS * steps_per_task + 1
    recording = tmp_path / "run.mcap"
    recorder = ros.start(RecorderNode, parameter_overrides=[Parameter("output", value=str(recording)),
                                                           Parameter("topics", value=list(KNOWN_TOPICS))])
    probe = ros.start(Probe)
    policy = ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=str(checkpoint)),
                                                       Parameter("seed", value=5),
                                                       Parameter("inner_steps", value=inner_steps)])
    wait_for(lambda: all(p.get_subscription_count() == 2 for p in (policy.action_pub, policy.belief_pub)), 20,
             "the recorder and the probe on the policy's topics")
    sim = ros.start(SimNode, parameter_overrides=[
        Parameter("env", value=ENV), Parameter("episodes_per_task", value=episodes_per_task),
        Parameter("max_episodes", value=TASKS * episodes_per_task), Parameter("min_subscribers", value=3)])
    wait_for(sim.finished.is_set, 60, f"{TASKS} tasks of {ENV}")
    steps = sim.steps_published
    per_task = episodes_per_task * (sim.env.horizon + 1)
    assert steps == TASKS * per_task and sim.actions_rejected == 0 and policy.transitions_rejected == 0
    # The context at each task start (the initial one) and after each inner step, which follows
    # the last step of every second episode.
    starts = [k * per_task for k in range(TASKS)]
    updates = [start + (j + 1) * ROLLOUTS * 101 - 1 for start in starts for j in range(steps_per_task)]
    wait_for(lambda: len(probe.contexts) == len(starts + updates), 10, "every context at the probe")
    assert sorted(probe.contexts) == sorted(starts + updates)
    context_size = 5 if method == "cavia" else 0
    assert probe.context_labels == {",".join([f"context_{i}" for i in range(context_size)]
                                             + (["weight_change"] if method == "maml" else []))}
    assert not any(probe.contexts[start].any() for start in starts)
    assert all(np.all(probe.contexts[update] != 0) for update in updates)  # CAVIA's context moved, MAML's weights
    assert policy.counts["inner_steps"] == len(updates) and policy.counts["dropped_episodes"] == 0
    assert policy._online.horizon == sim.env.horizon  # from the sim's env_info
    wait_for(lambda: any("last_inner_step_ms" in d for d in probe.diagnostics), 10, "the step's time on /diagnostics")
    assert float(next(d for d in probe.diagnostics if "last_inner_step_ms" in d)["last_inner_step_ms"]) > 0
    wait_for(lambda: recorder.writer.message_counts.get("/action", 0) >= steps, 20, "the recorder to catch up")
    ros.stop(recorder)

    # The recording replays to the same contexts and actions, sampled ones included (its seed).
    rec = Recording.load(recording)
    assert sorted(rec.contexts) == sorted(probe.contexts) and rec.missing_steps() == {}
    model, info = load_deployable(checkpoint)
    assert rec.models[-1]["seed"] == 5
    assert rec.models[-1]["inner_steps"] == steps_per_task
    result = replay.replay(rec, follower_for(model, info, seed=5, inner_steps=inner_steps or None))
    assert result.compared_actions == steps and result.compared_beliefs == len(starts + updates)
    assert result.action_error <= 1e-6 and result.belief_error <= 1e-6
    assert replay.replay(Recording.load(recording), follower_for(model, info, seed=6,
                                                                 inner_steps=inner_steps or None)).action_error > 1e-3
    replay.main([str(recording)])
    assert "reproduced: the recorded contexts and actions" in capsys.readouterr().out


def test_swapping_between_a_varibad_and_a_cavia_agent_under_load(ros, tmp_path):
    varibad = make_untrained_checkpoint(ENV, tmp_path / "varibad.safetensors", seed=1)
    cavia = context_checkpoint(tmp_path / "cavia.safetensors", "cavia")
    probe = ros.start(Probe)
    policy = ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=str(varibad))])
    wait_for(lambda: policy.belief_pub.get_subscription_count() == 1, 20, "the probe on the belief")
    sim = ros.start(SimNode, parameter_overrides=[Parameter("env", value=ENV),
                                                  Parameter("episodes_per_task", value=EPISODES_PER_TASK)])
    client = probe.create_client(SetParameters, "/policy_node/set_parameters")
    assert client.wait_for_service(timeout_sec=20)

    def runs_on(steps: int) -> int:
        at = sim.steps_published
        wait_for(lambda: sim.steps_published >= at + steps, 30, f"{steps} more steps")
        return at

    runs_on(150)
    assert set_checkpoint(client, cavia).successful
    swapped = runs_on(3 * per_task_of(sim))  # into new tasks, each started from the initial context
    task_starts = [step for step in sorted(probe.contexts) if step > swapped and probe.transitions[step].new_task]
    assert task_starts and not any(probe.contexts[step].any() for step in task_starts)
    assert policy.counts["inner_steps"] >= 2 and any(probe.contexts[step].any() for step in probe.contexts)
    # The task it joined mid-way: the episode under way at the swap is not learnt from.
    assert policy.counts["dropped_episodes"] >= 1
    assert set_checkpoint(client, varibad).successful
    back = runs_on(150)
    assert max(probe.belief_by_step) > back  # a belief again, every step
    assert sim.actions_rejected == 0 and policy.transitions_rejected == 0 and policy.counts["swaps"] == 2
    ros.stop(sim)


def per_task_of(sim) -> int:
    return EPISODES_PER_TASK * (sim.env.horizon + 1)


def test_a_sim_whose_tasks_end_before_the_agent_acts_adapted_is_said(tmp_path):
    # make_checkpoint's untrained CAVIA agent has the thesis's 20 rollouts per step.
    model = LoadedModel.load(str(make_untrained_checkpoint(ENV, tmp_path / "cavia.safetensors", algorithm="cavia")))
    assert model.adapts_by_gradient and model.info.architecture.context_size == 5
    env = make_env(ENV)
    stream = StreamEnv(ENV, env.observation_spec.names, env.action_spec, episodes_per_task=20)
    assert "set the sim's episodes_per_task above 20" in model.too_few_episodes(stream)
    assert model.too_few_episodes(replace(stream, episodes_per_task=21)) is None
    assert model.too_few_episodes(replace(stream, episodes_per_task=None)) is None
    belief = LoadedModel.load(str(make_untrained_checkpoint(ENV, tmp_path / "varibad.safetensors")))
    assert belief.too_few_episodes(replace(stream, episodes_per_task=1)) is None
