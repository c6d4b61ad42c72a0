"""The transition and belief layouts in standard messages."""
from __future__ import annotations

import numpy as np
import pytest

from fastadapt_ros import ros_interface as ri
from fastadapt_ros.wire_format import (
    HEADER, Transition, WireFormatError, array_label, decode_transition, obs_names_from_label, transition_label,
)


def test_transition_round_trip_and_self_describing_label():
    tr = Transition(12, 3, 1, 7, -0.25, False, True, False, False, np.array([0.5, -1.0, 2.0]))
    msg = ri.transition_msg(tr, transition_label(["x", "y", "z"]))
    assert msg.layout.dim[0].size == len(HEADER) + 3 == len(msg.data)
    assert obs_names_from_label(array_label(msg)) == ("x", "y", "z")
    back = decode_transition(msg.data, 3)
    assert back == Transition(12, 3, 1, 7, -0.25, False, True, False, False, back.obs)
    assert back.obs.tolist() == [0.5, -1.0, 2.0] and back.done


@pytest.mark.parametrize("data,why", [([0.0] * 11, "elements"), ([0.0] * 8 + [np.inf] + [0.0] * 3, "non-finite")])
def test_malformed_transitions_are_refused(data, why):
    with pytest.raises(WireFormatError, match=why):
        decode_transition(data, 3)
    with pytest.raises(WireFormatError):
        obs_names_from_label("reward,x,y")


def test_belief_and_surprise_messages_say_their_step_and_name_their_rows():
    msg = ri.belief_msg(41, np.array([1.0, 2.0, 3.0]), np.array([-1.0, -2.0, -3.0]))
    step, rows, cols = msg.layout.dim
    assert (step.label, step.size, step.stride) == ("step=41", 1, 6)
    assert (rows.label, rows.size, rows.stride) == ("mean,logvar", 2, 6)
    assert (cols.label, cols.size, cols.stride) == ("latent", 3, 3)
    step, mean, logvar = ri.belief_from_msg(msg)
    assert step == 41 and mean.tolist() == [1, 2, 3] and logvar.tolist() == [-1, -2, -3]

    msg = ri.surprise_msg(7, [0.5, 2.0, 2.25])
    step, names = msg.layout.dim
    assert (step.label, step.size, step.stride) == ("step=7", 1, 3)
    assert (names.label, names.size, names.stride) == ("predicted_reward,observed_reward,surprise", 3, 3)
    assert list(msg.data) == [0.5, 2.0, 2.25]
