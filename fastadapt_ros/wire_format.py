"""How transitions and beliefs are laid out in standard ROS messages (no ROS import here).

Transition (``std_msgs/Float64MultiArray`` on ``transition``), one message per step, so a
step's state, reward and episode flags can never be paired with another step's:

    data   = [step, task, episode, t, reward, terminated, truncated, episode_start, new_task,
              obs_0, ..., obs_{D-1}]
    layout = one dimension of size 9 + D whose label is the comma-separated element names,
             so every message names its elements and a mismatched stream is caught at once.

- ``step`` counts messages from 0; ``task`` counts tasks; ``episode`` is the episode within the
  task; ``t`` the step within the episode.
- ``episode_start`` = 1: obs is a reset observation, reached by no action (reward is 0); the
  agent keeps its belief (or restarts from the prior when ``new_task`` = 1) and acts.
- otherwise obs and reward result from the previous action; after ``terminated`` or
  ``truncated`` the next message is an episode start.
Action (``std_msgs/Float64MultiArray`` on ``action``, as ros2_control's forward command
controller takes it; a discrete action is one element, its index): one per transition, its
single layout dimension labelled ``step=<step>`` with the step it answers. The sim applies an
action labelled with another step than the one it waits on never (a late repeat), nor one
labelled ``safe`` (the policy node's stand-in while no transitions come, meant for a robot's
command controller); it applies an action without a label (another publisher) to the pending step.

Belief (``std_msgs/Float32MultiArray`` on ``belief``): a 1 x 2 x L array whose dimensions are
labelled ``step=<step>`` (the step whose transition it has seen), ``mean,logvar`` and ``latent``:
row 0 the mean, row 1 the log-variance.

Surprise (``std_msgs/Float64MultiArray`` on ``surprise``): a 1 x 3 array labelled
``step=<step>`` and ``predicted_reward,observed_reward,surprise``: the reward decoder's
prediction for the step's transition from the belief before it, the reward observed, and the
observed reward's negative log-likelihood under that prediction (up to a constant).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

HEADER = ("step", "task", "episode", "t", "reward", "terminated", "truncated", "episode_start", "new_task")
ACTION_STEP_PREFIX = "step="
BELIEF_ROWS_LABEL = "mean,logvar"
BELIEF_COLUMNS_LABEL = "latent"
SAFE_ACTION_LABEL = "safe"
SURPRISE_LABEL = "predicted_reward,observed_reward,surprise"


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

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


def array_label(msg) -> str:
    """The label of a (Float32/Float64) MultiArray's outer dimension; "" without one.

    Works on live messages and on ones decoded from a recording alike.
    """
    return msg.layout.dim[0].label if msg.layout.dim else ""


def step_label(step: int) -> str:
    """``step=<step>``: what actions, beliefs and surprises say they belong to."""
    return f"{ACTION_STEP_PREFIX}{step}"


def answered_step(label: str) -> int | None:
    """The step an action says it answers, or None when its label names none."""
    if label.startswith(ACTION_STEP_PREFIX):
        try:
            return int(label[len(ACTION_STEP_PREFIX):])
        except ValueError:
            return None
    return None


def transition_label(obs_names) -> str:
    return ",".join((*HEADER, *obs_names))


def obs_names_from_label(label: str) -> tuple[str, ...]:
    names = tuple(label.split(","))
    if names[: len(HEADER)] != HEADER:
        raise WireFormatError(f"transition label does not start with {','.join(HEADER)}: {label[:120]!r}")
    return names[len(HEADER):]


def encode_transition(tr: Transition) -> list[float]:
    header = [tr.step, tr.task, tr.episode, tr.t, tr.reward, tr.terminated, tr.truncated,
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
    step, task, episode, t, reward, terminated, truncated, episode_start, new_task = values[: len(HEADER)]
    return Transition(int(step), int(task), int(episode), int(t), float(reward), bool(terminated),
                      bool(truncated), bool(episode_start), bool(new_task), values[len(HEADER):])
