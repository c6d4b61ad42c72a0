"""The transition and belief layouts in standard messages."""
from __future__ import annotations

import numpy as np
import pytest

from fastadapt_ros import ros_interface as ri
from fastadapt_ros.wire_format import (
    HEADER, Transition, WireFormatError, decode_transition, obs_names_from_label, transition_label,
)


def test_transition_round_trip_and_self_describing_label():
    tr = Transition(12, 3, 1, 7, -0.25, False, True, False, False, np.array([0.5, -1.0, 2.0]))
    msg = ri.transition_msg(tr, transition_label(["x", "y", "z"]))
    assert msg.layout.dim[0].size == len(HEADER) + 3 == len(msg.data)
    assert obs_names_from_label(ri.array_label(msg)) == ("x", "y", "z")
    back = decode_transition(msg.data, 3)
    assert back == Transition(12, 3, 1, 7, -0.25, False, True, False, False, back.obs)
    assert back.obs.tolist() == [0.5, -1.0, 2.0] and back.done


@pytest.mark.parametrize("data,why", [([0.0] * 11, "elements"), ([0.0] * 8 + [np.inf] + [0.0] * 3, "non-finite")])
def test_malformed_transitions_are_refused(data, why):
    with pytest.raises(WireFormatError, match=why):
        decode_transition(data, 3)
    with pytest.raises(WireFormatError):
        obs_names_from_label("reward,x,y")


def test_belief_message_is_a_labelled_two_row_array():
    msg = ri.belief_msg(np.array([1.0, 2.0, 3.0]), np.array([-1.0, -2.0, -3.0]))
    rows, cols = msg.layout.dim
    assert (rows.label, rows.size, rows.stride) == ("mean,logvar", 2, 6)
    assert (cols.label, cols.size, cols.stride) == ("latent", 3, 3)
    mean, logvar = ri.belief_from_msg(msg)
    assert mean.tolist() == [1, 2, 3] and logvar.tolist() == [-1, -2, -3]
