"""How transitions and beliefs are laid out in standard ROS messages (no ROS import here).

Transition (``std_msgs/Float64MultiArray`` on ``transition``), one message per step, so a
step's state, reward and episode flags can never be paired with another step's:

    data   = [stream, step, task, episode, t, reward, terminated, truncated, episode_start, new_task,
              obs_0, ..., obs_{D-1}]
    layout = one dimension of size 10 + D whose label is the comma-separated element names,
             so every message names its elements and a mismatched stream is caught at once.

- ``stream`` identifies the publishing run: a random integer below 2**48 (exact in a float64)
  that a sim draws when it starts, so that a restarted sim, a second one, a replayed recording
  or a stray ``ros2 topic pub`` can be told from the stream an agent follows.
- ``step`` counts the stream's messages from 0, one more each message (a re-send repeats it);
  ``task`` counts tasks; ``episode`` is the episode within the task; ``t`` the step within the
  episode.
- ``episode_start`` = 1: obs is a reset observation, reached by no action (reward is 0); the
  agent keeps its belief (or restarts from the prior when ``new_task`` = 1) and acts.
- otherwise obs and reward result from the previous action; after ``terminated`` or
  ``truncated`` the next message is an episode start.
Action (``std_msgs/Float64MultiArray`` on ``action``, as ros2_control's forward command
controller takes it; a discrete action is one element, its index): one per transition, its
single layout dimension labelled ``step=<step>,stream=<stream>`` with the step it answers and
that step's stream. The sim never applies an action labelled with another step than the one it
waits on (a late repeat) or another stream (the answer to a second sim), nor one labelled
``safe`` (the policy node's stand-in while no transitions come, meant for a robot's command
controller); it applies an action without a label (another publisher), or labelled
``step=<step>`` alone, to the pending step.

Belief (``std_msgs/Float32MultiArray`` on ``belief``): a 1 x 2 x L array whose dimensions are
labelled ``step=<step>,stream=<stream>`` (the transition it has seen), ``mean,logvar`` and
``latent``: row 0 the mean, row 1 the log-variance.

A CAVIA or MAML agent publishes its context on ``belief`` instead, at each task start and
after each inner step: a 1 x 1 x N array labelled ``step=<step>,stream=<stream>``, ``context``
and the element names, ``context_0,...,context_{C-1}``, followed for MAML by ``weight_change``
(the L2 norm of the change of every adapted weight since the task began).

Surprise (``std_msgs/Float64MultiArray`` on ``surprise``): a 1 x 3 array labelled
``step=<step>,stream=<stream>`` and ``predicted_reward,observed_reward,surprise``: the reward decoder's
prediction for the step's transition from the belief before it, the reward observed, and the
observed reward's negative log-likelihood under that prediction (up to a constant).
"""
from __future__ import annotations

import functools
import math
import secrets
from dataclasses import dataclass

import numpy as np

HEADER = ("stream", "step", "task", "episode", "t", "reward", "terminated", "truncated", "episode_start", "new_task")
_NEW_TASK = HEADER.index("new_task")
ACTION_STEP_PREFIX = "step="
STREAM_PREFIX = "stream="
BELIEF_ROWS_LABEL = "mean,logvar"
BELIEF_COLUMNS_LABEL = "latent"
CONTEXT_ROW_LABEL = "context"
WEIGHT_CHANGE_LABEL = "weight_change"
SAFE_ACTION_LABEL = "safe"
SURPRISE_LABEL = "predicted_reward,observed_reward,surprise"
STREAM_ID_LIMIT = 2 ** 48


class WireFormatError(ValueError):
    """A message that does not follow the wire format; the message says how."""


@dataclass(frozen=True)
class Transition:
    step: int
    task: int
    episode: int
    t: int
    reward: float
    terminated: bool
    truncated: bool
    episode_start: bool
    new_task: bool
    obs: np.ndarray
    stream: int = 0

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


def array_label(msg) -> str:
    """The label of a (Float32/Float64) MultiArray's outer dimension; "" without one.

    Works on live messages and on ones decoded from a recording alike.
    """
    return msg.layout.dim[0].label if msg.layout.dim else ""


def step_label(step: int, stream: int | None = None) -> str:
    """``step=<step>,stream=<stream>``: what actions, beliefs and surprises say they belong to."""
    return f"{ACTION_STEP_PREFIX}{step}" + ("" if stream is None else f",{STREAM_PREFIX}{stream}")


def _labelled_int(part: str, prefix: str) -> int | None:
    if part.startswith(prefix):
        try:
            return int(part[len(prefix):])
        except ValueError:
            return None
    return None


def answered(label: str) -> tuple[int | None, int | None]:
    """The step and the stream an action (belief, surprise) says it answers; None where its label names none."""
    step_part, _, stream_part = label.partition(",")
    step = _labelled_int(step_part, ACTION_STEP_PREFIX)
    return step, (_labelled_int(stream_part, STREAM_PREFIX) if step is not None else None)


def answered_step(label: str) -> int | None:
    """The step an action (belief, surprise) says it answers, or None when its label names none."""
    return answered(label)[0]


def latent_names(permanent: int, temporal: int) -> str:
    """The belief's latent dimension label: ``latent`` for one latent task; for MeLIBA's belief over
    another agent, its character's then its mental state's elements, ``m_0,...,m_t_0,...``."""
    if not temporal:
        return BELIEF_COLUMNS_LABEL
    return ",".join([f"m_{i}" for i in range(permanent)] + [f"m_t_{i}" for i in range(temporal)])


def context_names(size: int, weight_change: bool) -> str:
    """The element names of a context message: ``context_0,...`` and, for MAML, ``weight_change``."""
    return ",".join([f"context_{i}" for i in range(size)] + ([WEIGHT_CHANGE_LABEL] if weight_change else []))


def is_context_message(msg) -> bool:
    """Whether a ``belief`` message carries a context (CAVIA, MAML) rather than a mean and log-variance."""
    return len(msg.layout.dim) > 1 and msg.layout.dim[1].label == CONTEXT_ROW_LABEL


def new_stream_id() -> int:
    """A fresh stream id: drawn from the OS, so two sims started with the same seed differ."""
    return secrets.randbelow(STREAM_ID_LIMIT)


def transition_label(obs_names) -> str:
    return ",".join((*HEADER, *obs_names))


def obs_names_from_label(label: str) -> tuple[str, ...]:
    names = tuple(label.split(","))
    if names[: len(HEADER)] != HEADER:
        raise WireFormatError(f"transition label does not start with {','.join(HEADER)}: {label[:120]!r}")
    return names[len(HEADER):]


def encode_transition(tr: Transition) -> list[float]:
    header = [tr.stream, tr.step, tr.task, tr.episode, tr.t, tr.reward, tr.terminated, tr.truncated,
              tr.episode_start, tr.new_task]
    return [float(v) for v in header] + np.asarray(tr.obs, dtype=np.float64).tolist()


def decode_transition(data, obs_size: int) -> Transition:
    """Decode the data of a transition message whose label was already checked."""
    values = np.asarray(data, dtype=np.float64)
    if values.shape != (len(HEADER) + obs_size,):
        raise WireFormatError(
            f"transition has {values.size} elements, expected {len(HEADER)} + {obs_size} observations"
        )
    if not np.all(np.isfinite(values)):
        bad = [i for i, v in enumerate(values) if not math.isfinite(v)]
        raise WireFormatError(f"transition has non-finite elements at indices {bad}")
    stream, step, task, episode, t, reward, terminated, truncated, episode_start, new_task = values[: len(HEADER)]
    return Transition(int(step), int(task), int(episode), int(t), float(reward), bool(terminated),
                      bool(truncated), bool(episode_start), bool(new_task), values[len(HEADER):], int(stream))


@dataclass(frozen=True)
class StreamPosition:
    """Where a transition message says it is, read without knowing its observations."""

    stream: int
    step: int
    new_task: bool
    obs_names: tuple[str, ...]


@functools.lru_cache(maxsize=16)  # a stream's label is the same every message: split it once
def _obs_names_of(label: str) -> tuple[str, ...]:
    return obs_names_from_label(label)


def stream_position(label: str, data) -> StreamPosition:
    """The stream, step and observation names of a transition message, or WireFormatError.

    On the loop's critical path, before the model's own checks: it reads three elements, no more."""
    obs_names = _obs_names_of(label)
    if len(data) != len(HEADER) + len(obs_names):
        raise WireFormatError(f"transition has {len(data)} elements, its label names {len(HEADER) + len(obs_names)}")
    stream, step, new_task = float(data[0]), float(data[1]), data[_NEW_TASK]
    if not (math.isfinite(stream) and 0 <= stream < STREAM_ID_LIMIT and stream == int(stream)
            and math.isfinite(step) and step >= 0 and step == int(step)):
        raise WireFormatError(f"transition stream {stream} and step {step} are not non-negative integers "
                              f"(a stream id is below 2**48)")
    return StreamPosition(int(stream), int(step), bool(new_task), obs_names)
