"""The rules by which a policy picks the transition stream it follows, without ROS."""
from __future__ import annotations

import numpy as np
import pytest

from fastadapt_ros.checkpoint import load_checkpoint, load_deployable
from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
from fastadapt_ros.online_agent import OnlineAgent, follower_for
from fastadapt_ros.spaces import SpaceSpec
from fastadapt_ros.stream_choice import MAX_STREAM_ENVS, StreamChoice, StreamEnv
from fastadapt_ros.wire_format import Transition, encode_transition, stream_position, transition_label

LABEL = transition_label(("x", "y"))
QUIET = 1.0


def message(stream, step, new_task=False):
    tr = Transition(step, 0, 0, step, 0.0, False, False, new_task, new_task, np.array([0.0, 1.0]), stream)
    return encode_transition(tr)


def offer(choice, stream, step, now, new_task=False):
    """Admit and, if admitted, act on one transition, as policy_node does."""
    data = message(stream, step, new_task)
    admission = choice.admit(stream_position(LABEL, data), now, QUIET)
    if admission.admitted and not choice.online.step(LABEL, data).repeated:
        choice.moved_on(now)
    return admission


def test_the_first_stream_is_followed_and_a_live_one_keeps_the_loop(tmp_path):
    agent, _ = load_checkpoint(make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors"))
    choice = StreamChoice(OnlineAgent(agent))
    first = offer(choice, 7, 0, now=0.0, new_task=True)
    assert first.admitted and first.switched and first.left is None and choice.stream == 7
    for step in range(1, 5):
        assert offer(choice, 7, step, now=step * 0.5).admitted
    # Another stream while the followed one sent within the last QUIET seconds: refused.
    refused = offer(choice, 8, 0, now=2.0 + QUIET, new_task=True)
    assert not refused.admitted and choice.stream == 7 and choice.online.last_step == 4


def follower(tmp_path, kind: str):
    """A belief agent (Gridworld's) or a CAVIA agent (Navigation2D's): both take (x, y) observations."""
    if kind == "belief":
        return OnlineAgent(load_checkpoint(make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors"))[0])
    path = make_untrained_checkpoint("Navigation2D", tmp_path / "c.safetensors", algorithm="cavia")
    return follower_for(*load_deployable(path))


@pytest.mark.parametrize("kind", ["belief", "cavia"])
def test_a_silent_stream_gives_way_and_one_that_only_paused_gets_its_belief_back(tmp_path, kind):
    choice = StreamChoice(follower(tmp_path, kind))
    for step in range(5):
        offer(choice, 7, step, now=0.0, new_task=step == 0)
    paused = choice.online
    stray = offer(choice, 9, 10**9, now=QUIET + 0.1)  # after the pause: taken up
    assert stray.switched and stray.left == 7 and not stray.resumed and choice.stream == 9
    assert choice.online is not paused and choice.online.last_step == 10**9  # a fresh agent: from the prior
    assert type(choice.online) is type(paused) and choice.online.model is paused.model
    offer(choice, 9, 10**9, now=QUIET + 0.1)
    back = offer(choice, 7, 5, now=2 * QUIET + 0.2)  # the stray is silent now: stream 7 resumes
    assert back.switched and back.resumed and choice.online is paused and choice.online.last_step == 5


def test_a_swap_forgets_the_stream_set_aside(tmp_path):
    agent, _ = load_checkpoint(make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors"))
    choice = StreamChoice(OnlineAgent(agent))
    offer(choice, 7, 0, now=0.0, new_task=True)
    offer(choice, 9, 0, now=QUIET + 1, new_task=True)
    swapped = OnlineAgent(agent)
    swapped.continue_from(choice.online)
    choice.replace_online(swapped)
    back = offer(choice, 7, 1, now=2 * QUIET + 2)
    assert back.switched and not back.resumed and choice.online.last_step == 1


def test_each_stream_keeps_its_own_env(tmp_path):
    agent, _ = load_checkpoint(make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors"))
    choice = StreamChoice(OnlineAgent(agent))
    spec = SpaceSpec.from_dict({"kind": "discrete", "names": ["a", "b"]})
    grid, other = StreamEnv("Gridworld", ("x", "y"), spec), StreamEnv("MultiStageGridworld", ("x", "y"), spec)
    assert choice.announce(1, grid) and choice.env() is grid  # before any stream: the latest
    assert choice.announce(2, other) and choice.env() is other
    offer(choice, 1, 0, now=0.0, new_task=True)
    assert choice.env() is grid and not choice.announce(3, other) and choice.env() is grid
    for stream in range(10, 10 + 2 * MAX_STREAM_ENVS):  # a sim that keeps respawning
        choice.announce(stream, other)
    assert choice.env() is grid  # the followed stream's is never forgotten


def test_a_swap_is_judged_against_the_followed_stream_or_once_it_is_silent_the_next(tmp_path):
    agent, _ = load_checkpoint(make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors"))
    choice = StreamChoice(OnlineAgent(agent))
    spec = SpaceSpec.from_dict({"kind": "discrete", "names": ["a", "b"]})
    grid, cheetah = StreamEnv("Gridworld", ("x", "y"), spec), StreamEnv("HalfCheetahDir", ("q",), spec)
    choice.announce(1, grid)
    offer(choice, 1, 0, now=0.0, new_task=True)
    choice.announce(2, cheetah)  # a sim restarted with another env, not sending yet
    assert choice.swap_target(now=QUIET / 2, quiet_after_s=QUIET) == (("x", "y"), grid)
    assert choice.swap_target(now=2 * QUIET, quiet_after_s=QUIET) == (("q",), cheetah)


def test_only_steps_acted_on_keep_a_stream_live(tmp_path):
    """A stream that repeats one message (a stray `ros2 topic pub -r`) gives way like a silent one."""
    agent, _ = load_checkpoint(make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors"))
    choice = StreamChoice(OnlineAgent(agent))
    assert offer(choice, 5, 0, now=0.0, new_task=True).switched
    for k in range(1, 10):
        offer(choice, 5, 0, now=k * 0.3, new_task=True)  # the same message again: a re-send
    assert offer(choice, 6, 0, now=3.0, new_task=True).switched and choice.stream == 6
