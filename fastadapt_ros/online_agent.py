"""One agent following one live (or recorded) transition stream, without ROS.

``step`` takes a transition message's label and data, checks it against the model and against
the stream so far, and returns the action (and a belief agent's new belief), or raises
``TransitionRejected`` saying why. What can wait until the action is sent is left to
``finish_step`` (a CAVIA or MAML agent's inner step) and ``last_surprise`` (how surprised a
belief was). ``policy_node`` runs these on live messages and ``fastadapt_ros.replay`` on recorded
ones, so a replay computes exactly what the node did. ``OnlineAgent`` follows a belief agent
(variBAD and the others), ``ContextOnlineAgent`` one that adapts by gradient steps (CAVIA, MAML),
``PearlOnlineAgent`` PEARL's posterior sampling.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from fastadapt_ros.agent import Agent
from fastadapt_ros.belief_encoder import Belief
from fastadapt_ros.context_adaptation import ContextAdaptation, Update
from fastadapt_ros.context_policy import ContextPolicy
from fastadapt_ros.numpy_step import NumpyRewardPrediction, NumpyStep
from fastadapt_ros.pearl import MIN_VARIANCE, PearlAgent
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
    # A belief agent's belief after the step (float32, 1-D; NumPy, not torch: this is on the
    # action's critical path); None for a repeated step and for agents without a belief.
    belief_mean: np.ndarray | None = None
    belief_logvar: np.ndarray | None = None
    #: A re-sent step, answered with the same action: nothing else changed.
    repeated: bool = False
    #: A context agent's context, where this step set it (a new task starts from the initial one).
    context: np.ndarray | None = None


class StreamFollower:
    """The stream position of one agent on one stream, and the checks every transition passes.

    It follows one stream (the first it is given, or the one ``follow`` names) and refuses
    others. Within it, each transition must be the next step: a re-sent step (same step, same
    data) is answered with the same action again without touching the agent's state, so a lost
    action can be recovered; a different message under an answered step number, or any other
    step, is rejected, so that a stray message can never move the stream on. Subclasses say how
    the agent responds to a transition (``_respond``) and how it starts afresh (``_restart``).
    """

    surprise_enabled = False
    dropped_episodes = 0  # episodes a context agent did not learn from

    def __init__(self, model, observation_space, action_space, deterministic: bool):
        self.model, self.observation_space, self.action_space = model, observation_space, action_space
        self.deterministic = deterministic
        self.label = transition_label(observation_space.names)
        self.follow(None)

    def fresh(self) -> "StreamFollower":
        """Another agent of the same model and settings, on no stream yet."""
        raise NotImplementedError

    def follow(self, stream: int | None) -> None:
        """Follow ``stream`` (None: the next one given) from its next transition, from the start."""
        self.stream = stream
        self.last: StepOutput | None = None
        self._last_data: np.ndarray | None = None
        self._prev_action: np.ndarray | None = None  # the action applied after ``last``
        self._prev_obs: np.ndarray | None = None  # the observation of ``last``
        self._restart()

    def _restart(self) -> None:
        raise NotImplementedError

    def continue_from(self, other: "StreamFollower") -> None:
        """Take over another agent's stream position (a checkpoint swap); the agent's state restarts."""
        self.stream, self.last = other.stream, other.last
        self._last_data, self._prev_obs = other._last_data, other._prev_obs
        if other.action_space == self.action_space:
            self._prev_action = other._prev_action  # else not an input this agent can take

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
            tr = decode_transition(values, self.observation_space.size)
        except WireFormatError as e:
            raise TransitionRejected("malformed", f"malformed transition: {e}") from None
        if self.stream is not None and tr.stream != self.stream:
            raise TransitionRejected("other_stream", f"transition of stream {tr.stream}, not of the followed "
                                                     f"stream {self.stream}")
        if self.last is not None and tr.step == self.last_step:
            if np.array_equal(values, self._last_data):
                return StepOutput(tr, self.last.action, repeated=True)
            raise TransitionRejected("conflicting_duplicate",
                                     f"transition {tr.step} differs from the step {tr.step} already answered")
        if self.last is not None and tr.step != self.last_step + 1:
            raise TransitionRejected("out_of_order", f"transition {tr.step} does not follow step {self.last_step}")
        self.stream = tr.stream
        if prev_action is not None:
            self._prev_action = np.asarray(prev_action).reshape(-1).astype(self._action_dtype)
        obs = tr.obs.astype(np.float32)
        self.last = self._respond(tr, obs)
        self._prev_obs, self._last_data = obs, values
        self._prev_action = self.last.action.astype(self._action_dtype)
        return self.last

    def _respond(self, tr: Transition, obs: np.ndarray) -> StepOutput:
        """The agent's answer to a new step (``_prev_obs`` and ``_prev_action`` are still the last step's)."""
        raise NotImplementedError

    def finish_step(self) -> Any:
        """The work of the last step that the action did not wait for; what it gave, or None."""
        return None

    def last_surprise(self) -> "Surprise | None":
        return None

    def published_context(self, out: StepOutput, update) -> tuple[np.ndarray, float | None] | None:
        """What a context agent publishes on ``belief`` for a step: (context, MAML's weight change)."""
        return None

    @property
    def _action_dtype(self):
        return np.int64 if self.action_space.is_discrete else np.float32


class OnlineAgent(StreamFollower):
    """A belief agent (variBAD, HyperX, RL², the belief oracle) on a stream: its belief and its actions."""

    def __init__(self, agent: Agent, deterministic: bool = True, surprise: bool = True):
        self.agent = agent
        self._numpy_step = NumpyStep(agent)  # the deterministic step, five times faster than PyTorch's
        self.surprise_enabled = surprise and agent.reward_decoder is not None
        if self.surprise_enabled:
            self._predict_reward = NumpyRewardPrediction(agent, self._numpy_step)
        super().__init__(agent, agent.observation_space, agent.action_space, deterministic)

    def fresh(self) -> "OnlineAgent":
        return OnlineAgent(self.agent, self.deterministic, self.surprise_enabled)

    def _restart(self) -> None:
        self._belief = self._numpy_step.prior  # (hidden, mean, logvar), float32
        self._surprise_inputs: tuple | None = None  # what ``last_surprise`` decodes
        self._surprise: Surprise | None = None

    @property
    def belief(self) -> Belief:
        return Belief(*(torch.from_numpy(part)[None] for part in self._belief))

    def _respond(self, tr: Transition, obs: np.ndarray) -> StepOutput:
        # Without the action that led to it (the stream was joined mid-episode) a transition
        # cannot update the belief: act on it as on an episode start.
        is_transition = not tr.episode_start and not tr.new_task and self._prev_action is not None
        known = is_transition and self.surprise_enabled and self._prev_obs is not None
        self._surprise_inputs = (self._belief[1], self._prev_obs, self._prev_action, obs, tr.reward) if known else None
        self._surprise = None
        step = self._numpy_step if self.deterministic else self._sampled_step
        *belief, applied = step(self._belief, obs, self._prev_action, tr.reward, is_transition, tr.new_task)
        self._belief = tuple(belief)
        return StepOutput(tr, applied.astype(np.float64), belief[1], belief[2])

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


def task_seed(seed: int, task: int) -> int:
    """The actions' noise seed of one task of a stream: a task replays alike wherever a recording starts."""
    return int(np.random.SeedSequence([seed, task]).generate_state(1)[0])


class ContextOnlineAgent(StreamFollower):
    """A CAVIA or MAML agent on a stream: it adapts, by its inner steps, to each task.

    It collects the task's episodes step by step (``ContextAdaptation``), sampling its actions
    while it adapts; at the end of the episode that completes a batch it takes the inner step,
    in ``finish_step``, after the episode's last action has gone out, so that the sim's reset
    (a robot's return to its start) runs meanwhile. A new task starts from the initial context,
    and so does a task joined mid-way (after a swap, or a node started late), learning from its
    whole episodes still to come. ``deterministic`` acts with the mean once every inner step is taken.
    """

    def __init__(self, policy: ContextPolicy, observation_space, action_space, deterministic: bool = True,
                 seed: int = 0, inner_steps: int | None = None):
        """``inner_steps``: how many inner steps a task gets (None: the policy's trained number)."""
        self.policy, self.seed = policy, seed
        self.adaptation = ContextAdaptation(policy, deterministic_after_adapting=deterministic,
                                            inner_steps=inner_steps)
        self._low, self._high = np.asarray(action_space.low), np.asarray(action_space.high)
        super().__init__(policy, observation_space, action_space, deterministic)

    @property
    def deterministic(self) -> bool:
        return self.adaptation.deterministic_after_adapting

    @deterministic.setter
    def deterministic(self, value: bool) -> None:
        self.adaptation.deterministic_after_adapting = bool(value)

    def fresh(self) -> "ContextOnlineAgent":
        return ContextOnlineAgent(self.policy, self.observation_space, self.action_space, self.deterministic,
                                  self.seed, self.adaptation.inner_steps)

    @property
    def horizon(self) -> int | None:
        """The length of every episode the inner step learns from (None: the batch's first)."""
        return self.adaptation.horizon

    @horizon.setter
    def horizon(self, steps: int | None) -> None:
        self.adaptation.horizon = steps

    @property
    def dropped_episodes(self) -> int:
        """Episodes not learnt from: joined mid-way, or of another length than the batch's."""
        return self.adaptation.dropped_episodes

    def _restart(self) -> None:
        self.adaptation.new_task()
        self._task: int | None = None  # the task whose adaptation is under way
        self._adapt_due = False
        self._prev_raw: np.ndarray | None = None  # the action as the policy output it, before clipping

    def _respond(self, tr: Transition, obs: np.ndarray) -> StepOutput:
        adaptation = self.adaptation
        self.finish_step()  # a caller that never asked for it still gets the step before acting on
        raw = self._prev_raw
        if self._prev_action is not None and (raw is None or not np.array_equal(
                np.clip(raw, self._low, self._high).astype(self._action_dtype), self._prev_action)):
            raw = self._prev_action  # the action applied was not this agent's (a replay's, a swap's)
        context = None
        if tr.new_task or tr.task != self._task:  # the noise of a task joined mid-way is its own too
            adaptation.new_task(task_seed(self.seed, tr.task))
            self._task, context = tr.task, adaptation.context[0].numpy().copy()
        if tr.episode_start or tr.new_task:
            adaptation.begin_episode()
        elif raw is not None and self._prev_obs is not None:
            adaptation.record(self._prev_obs, raw, tr.reward)
        self._adapt_due = tr.done
        self._prev_raw = adaptation.act(obs)
        applied = np.clip(self._prev_raw, self._low, self._high).astype(np.float64)
        return StepOutput(tr, applied, context=context)

    def published_context(self, out: StepOutput, update: Update | None) -> tuple[np.ndarray, float | None] | None:
        """At a task start the initial context, after an inner step the adapted one; else None."""
        if update is not None:
            context, change = update.context, update.weight_change
        elif out.context is not None:
            context, change = out.context, 0.0
        else:
            return None
        return context, change if self.policy.adapts_weights else None

    def finish_step(self) -> Update | None:
        """After an episode's last step: close it, and take the inner step if it completed a batch."""
        if not self._adapt_due:
            return None
        self._adapt_due = False
        return self.adaptation.end_episode()


class PearlOnlineAgent(StreamFollower):
    """A PEARL agent on a stream: posterior sampling (``fastadapt_ros.pearl``).

    Each episode acts with one z, drawn from the prior in a task's first episode and from the
    posterior of the task's transitions so far at each later episode's start. The posterior, a
    product of one Gaussian factor per transition, is kept as running sums (one encoder pass a
    step), and published after every step. A task's draws are seeded from ``seed`` and the task,
    so that a replay draws them alike.
    """

    def __init__(self, agent: PearlAgent, deterministic: bool = True, seed: int = 0):
        self.agent, self.seed = agent, seed
        self.generator = torch.Generator()
        self._low, self._high = agent.action_low.numpy(), agent.action_high.numpy()
        super().__init__(agent, agent.observation_spec, agent.action_spec, deterministic)

    def fresh(self) -> "PearlOnlineAgent":
        return PearlOnlineAgent(self.agent, self.deterministic, self.seed)

    def _restart(self) -> None:
        self._task: int | None = None
        self._forget_task()

    def _forget_task(self) -> None:
        latent = self.agent.arch.latent_dim
        self._precision, self._weighted_means = torch.zeros(latent), torch.zeros(latent)
        self._z: torch.Tensor | None = None

    def posterior(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The posterior over z from the task's transitions so far: mean and variance [L]."""
        if not self._precision.any():
            return torch.zeros_like(self._precision), torch.ones_like(self._precision)
        variance = 1.0 / self._precision
        return variance * self._weighted_means, variance

    @torch.no_grad()
    def _respond(self, tr: Transition, obs: np.ndarray) -> StepOutput:
        agent = self.agent
        if tr.new_task or tr.task != self._task:
            self._task = tr.task
            self.generator.manual_seed(task_seed(self.seed, tr.task))
            self._forget_task()
        elif not tr.episode_start and self._prev_action is not None and self._prev_obs is not None:
            # The encoder takes actions in [-1, 1], as the policy gave them before scaling.
            span = self._high - self._low
            squashed = np.clip(2 * (self._prev_action - self._low) / span - 1, -1, 1).astype(np.float32)
            prev_obs, action = torch.from_numpy(self._prev_obs)[None], torch.from_numpy(squashed)[None]
            context = agent.context(prev_obs, action, torch.tensor([tr.reward], dtype=torch.float32),
                                    torch.from_numpy(obs)[None])
            mean, variance = agent.factors(context)
            precision = 1.0 / variance[0].clamp(min=MIN_VARIANCE)
            self._precision += precision
            self._weighted_means += precision * mean[0]
        if self._z is None or tr.episode_start:
            mean, variance = self.posterior()
            self._z = agent.sample_z(mean[None], variance[None], self.generator)
        squashed = agent.act(torch.from_numpy(obs)[None], self._z, self.deterministic, self.generator)
        applied = agent.applied_action(squashed)[0].numpy().astype(np.float64)
        mean, variance = self.posterior()
        return StepOutput(tr, applied, mean.numpy(), variance.log().numpy())


def follower_for(model: Agent | ContextPolicy | PearlAgent, info, deterministic: bool = True, seed: int = 0,
                 inner_steps: int | None = None) -> StreamFollower:
    """The stream follower for a deployable checkpoint's model (``checkpoint.load_deployable``);
    ``seed`` is a CAVIA, MAML or PEARL agent's, ``inner_steps`` a CAVIA or MAML agent's."""
    if isinstance(model, ContextPolicy):
        return ContextOnlineAgent(model, info.observation_space, info.action_space, deterministic, seed, inner_steps)
    if isinstance(model, PearlAgent):
        return PearlOnlineAgent(model, deterministic, seed)
    return OnlineAgent(model, deterministic)
