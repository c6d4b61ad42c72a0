"""One agent following one live (or recorded) transition stream, without ROS.

``OnlineAgent.step`` takes a transition message's label and data, checks it against the model
and against the stream so far, and returns the action and the new belief, or raises
``TransitionRejected`` saying why; ``last_surprise`` then says how surprised the belief was
(computed on demand, so that a node can send the action first). ``policy_node`` runs it on live
messages and ``fastadapt_ros.replay`` on recorded ones, so a replay computes exactly what the node did.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from fastadapt_ros.agent import Agent
from fastadapt_ros.belief_encoder import Belief
from fastadapt_ros.numpy_step import NumpyRewardPrediction, NumpyStep
from fastadapt_ros.wire_format import Transition, WireFormatError, decode_transition, transition_label

#: Why a transition can be rejected; each is counted on /diagnostics.
REJECTION_REASONS = ("obs_mismatch", "other_stream", "malformed", "out_of_order", "conflicting_duplicate")


class TransitionRejected(ValueError):
    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Surprise:
    predicted_reward: float  # for a Bernoulli decoder: the probability of the goal reward
    observed_reward: float
    surprise: float  # -log p(observed | belief before the step), up to a constant

    def values(self) -> tuple[float, float, float]:
        return self.predicted_reward, self.observed_reward, self.surprise


@dataclass(frozen=True)
class StepOutput:
    transition: Transition
    action: np.ndarray  # as applied: clipped to the action space's bounds (float64)
    # The belief after the step (float32, 1-D; NumPy, not torch: this is on the action's
    # critical path); None for a repeated step (the belief did not change).
    belief_mean: np.ndarray | None
    belief_logvar: np.ndarray | None

    @property
    def repeated(self) -> bool:
        return self.belief_mean is None


class OnlineAgent:
    """The belief, the last action and the stream position of one agent on one stream.

    It follows one stream (the first it is given, or the one ``follow`` names) and refuses
    others. Within it, each transition must be the next step: a re-sent step (same step, same
    data) is answered with the same action again without touching the belief, so a lost action
    can be recovered; a different message under an answered step number, or any other step, is
    rejected, so that a stray message can never move the stream on.
    """

    def __init__(self, agent: Agent, deterministic: bool = True, surprise: bool = True):
        self.agent = agent
        self.deterministic = deterministic
        self._numpy_step = NumpyStep(agent)  # the deterministic step, five times faster than PyTorch's
        self.surprise_enabled = surprise and agent.reward_decoder is not None
        if self.surprise_enabled:
            self._predict_reward = NumpyRewardPrediction(agent, self._numpy_step)
        self.label = transition_label(agent.observation_space.names)
        self.follow(None)

    def follow(self, stream: int | None) -> None:
        """Follow ``stream`` (None: the next one given) from its next transition, from the prior."""
        self.stream = stream
        self._belief = self._numpy_step.prior  # (hidden, mean, logvar), float32
        self.last: StepOutput | None = None
        self._last_data: np.ndarray | None = None
        self._prev_action: np.ndarray | None = None  # the action applied after ``last``
        self._prev_obs: np.ndarray | None = None  # the observation of ``last``
        self._surprise_inputs: tuple | None = None  # what ``last_surprise`` decodes
        self._surprise: Surprise | None = None

    @property
    def belief(self) -> Belief:
        return Belief(*(torch.from_numpy(part)[None] for part in self._belief))

    def continue_from(self, other: "OnlineAgent") -> None:
        """Take over another agent's stream position (a checkpoint swap); the belief restarts."""
        self.stream, self.last = other.stream, other.last
        self._last_data, self._prev_obs = other._last_data, other._prev_obs
        if other.agent.action_space == self.agent.action_space:
            self._prev_action = other._prev_action  # else not an input this encoder can take

    @property
    def last_step(self) -> int:
        return -1 if self.last is None else self.last.transition.step

    def step(self, label: str, data, prev_action: np.ndarray | None = None) -> StepOutput:
        """Process one transition message.

        ``prev_action`` overrides the action this agent last sent as the one that led to this
        transition (a replay feeds the recorded ones).
        """
        if label != self.label:
            raise TransitionRejected("obs_mismatch", "the transition's element names are not the model's")
        values = np.asarray(data, dtype=np.float64)
        try:
            tr = decode_transition(values, self.agent.observation_space.size)
        except WireFormatError as e:
            raise TransitionRejected("malformed", f"malformed transition: {e}") from None
        if self.stream is not None and tr.stream != self.stream:
            raise TransitionRejected("other_stream", f"transition of stream {tr.stream}, not of the followed "
                                                     f"stream {self.stream}")
        if self.last is not None and tr.step == self.last_step:
            if np.array_equal(values, self._last_data):
                return StepOutput(tr, self.last.action, None, None)
            raise TransitionRejected("conflicting_duplicate",
                                     f"transition {tr.step} differs from the step {tr.step} already answered")
        if self.last is not None and tr.step != self.last_step + 1:
            raise TransitionRejected("out_of_order", f"transition {tr.step} does not follow step {self.last_step}")
        self.stream = tr.stream
        if prev_action is not None:
            self._prev_action = np.asarray(prev_action).reshape(-1).astype(self._action_dtype)
        # Without the action that led to it (the stream was joined mid-episode) a transition
        # cannot update the belief: act on it as on an episode start.
        is_transition = not tr.episode_start and not tr.new_task and self._prev_action is not None
        obs = tr.obs.astype(np.float32)
        known = is_transition and self.surprise_enabled and self._prev_obs is not None
        self._surprise_inputs = (self._belief[1], self._prev_obs, self._prev_action, obs, tr.reward) if known else None
        self._surprise = None
        step = self._numpy_step if self.deterministic else self._sampled_step
        *belief, applied = step(self._belief, obs, self._prev_action, tr.reward, is_transition, tr.new_task)
        self._belief, self._prev_action, self._prev_obs, self._last_data = tuple(belief), applied, obs, values
        self.last = StepOutput(tr, applied.astype(np.float64), belief[1], belief[2])
        return self.last

    @property
    def _action_dtype(self):
        return np.int64 if self.agent.action_space.is_discrete else np.float32

    def _sampled_step(self, belief, obs, prev_action, reward, is_transition, new_task):
        """``NumpyStep``'s signature over the PyTorch ``Agent.step``, sampling the action."""
        agent = self.agent
        null = agent.null_action(1)
        prev = null if prev_action is None else torch.from_numpy(prev_action).reshape(null.shape)
        with torch.no_grad():
            new_belief, out = agent.step(Belief(*(torch.from_numpy(b)[None] for b in belief)),
                                         torch.from_numpy(obs)[None], prev, torch.tensor([reward], dtype=torch.float32),
                                         torch.tensor([is_transition]), torch.tensor([new_task]), deterministic=False)
            applied = agent.applied_action(out.action)
        return (*(b[0].numpy() for b in (new_belief.hidden, new_belief.mean, new_belief.logvar)),
                applied.numpy().reshape(-1))

    def last_surprise(self) -> Surprise | None:
        """How well the belief before the last transition predicted its reward (at the belief mean).

        None at episode starts, for repeated steps and without a reward decoder.
        """
        if self._surprise is None and self._surprise_inputs is not None:
            latent, prev_obs, prev_action, obs, reward = self._surprise_inputs
            decoder = self.agent.reward_decoder
            prediction = torch.tensor([self._predict_reward(latent, prev_obs, prev_action, obs)])
            loss = decoder.reconstruction_loss(prediction, torch.tensor([reward], dtype=torch.float32))
            self._surprise = Surprise(float(decoder.expected_reward_signal(prediction)[0]), reward, float(loss[0]))
        return self._surprise
