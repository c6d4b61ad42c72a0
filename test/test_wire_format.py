"""The transition and belief layouts in standard messages."""
from __future__ import annotations

import numpy as np
import pytest

from fastadapt_ros import ros_interface as ri
from fastadapt_ros.wire_format import (
    HEADER, STREAM_ID_LIMIT, Transition, WireFormatError, answered, array_label, decode_transition, new_stream_id,
    latent_names, obs_names_from_label, step_label, stream_position, transition_label,
)


def test_transition_round_trip_and_self_describing_label():
    stream = STREAM_ID_LIMIT - 1  # the largest id must survive the float64 exactly
    tr = Transition(12, 3, 1, 7, -0.25, False, True, False, False, np.array([0.5, -1.0, 2.0]), stream)
    msg = ri.transition_msg(tr, transition_label(["x", "y", "z"]))
    assert msg.layout.dim[0].size == len(HEADER) + 3 == len(msg.data)
    assert obs_names_from_label(array_label(msg)) == ("x", "y", "z")
    back = decode_transition(msg.data, 3)
    assert back == Transition(12, 3, 1, 7, -0.25, False, True, False, False, back.obs, stream)
    assert back.obs.tolist() == [0.5, -1.0, 2.0] and back.done
    position = stream_position(array_label(msg), msg.data)
    assert (position.stream, position.step, position.new_task) == (stream, 12, False)
    assert position.obs_names == ("x", "y", "z")


def test_stream_ids_differ_between_runs():
    ids = {new_stream_id() for _ in range(100)}
    assert len(ids) == 100 and all(0 <= i < STREAM_ID_LIMIT for i in ids)


@pytest.mark.parametrize("data,why", [([0.0] * 12, "elements"),
                                      ([0.0] * 9 + [np.inf] + [0.0] * 3, "non-finite")])
def test_malformed_transitions_are_refused(data, why):
    with pytest.raises(WireFormatError, match=why):
        decode_transition(data, 3)
    with pytest.raises(WireFormatError):
        obs_names_from_label("reward,x,y")


@pytest.mark.parametrize("stream,step", [(-1, 0), (0.5, 0), (STREAM_ID_LIMIT, 0), (np.nan, 0), (0, -1), (0, 2.5),
                                         (0, np.inf)])
def test_a_stream_position_is_two_non_negative_integers(stream, step):
    label = transition_label(["x"])
    with pytest.raises(WireFormatError, match="not non-negative integers"):
        stream_position(label, [stream, step] + [0.0] * (len(HEADER) - 1))
    with pytest.raises(WireFormatError, match="elements"):
        stream_position(label, [0.0] * len(HEADER))


def test_belief_and_surprise_messages_say_their_step_and_name_their_rows():
    msg = ri.belief_msg(41, np.array([1.0, 2.0, 3.0]), np.array([-1.0, -2.0, -3.0]))
    step, rows, cols = msg.layout.dim
    assert (step.label, step.size, step.stride) == ("step=41", 1, 6)
    assert (rows.label, rows.size, rows.stride) == ("mean,logvar", 2, 6)
    assert (cols.label, cols.size, cols.stride) == ("latent", 3, 3)
    step, mean, logvar = ri.belief_from_msg(msg)
    assert step == 41 and mean.tolist() == [1, 2, 3] and logvar.tolist() == [-1, -2, -3]
    # MeLIBA's belief over another agent names its character's and mental state's elements.
    msg = ri.belief_msg(3, np.zeros(3), np.zeros(3), latent_label=latent_names(1, 2))
    assert msg.layout.dim[2].label == "m_0,m_t_0,m_t_1"
    assert latent_names(5, 0) == "latent"

    msg = ri.surprise_msg(7, [0.5, 2.0, 2.25])
    step, names = msg.layout.dim
    assert (step.label, step.size, step.stride) == ("step=7", 1, 3)
    assert (names.label, names.size, names.stride) == ("predicted_reward,observed_reward,surprise", 3, 3)
    assert list(msg.data) == [0.5, 2.0, 2.25]


@pytest.mark.parametrize("label,expected", [("step=5,stream=7", (5, 7)), ("step=5", (5, None)), ("safe", (None, None)),
                                            ("step=x,stream=7", (None, None)), ("step=5,stream=y", (5, None))])
def test_an_answer_label_names_its_step_and_stream(label, expected):
    assert answered(label) == expected
    assert answered(step_label(5, 7)) == (5, 7) and answered(step_label(5)) == (5, None)
