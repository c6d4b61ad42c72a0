"""ROS 2 node that runs a trained (or untrained) agent online.

At every incoming ``transition`` it updates the belief, publishes an ``action``, the
``belief`` and the reward decoder's ``surprise``. A CAVIA or MAML agent instead collects each
task's adaptation episodes, takes its inner gradient step(s) on them once the episode that
completes a batch has had its last action, and publishes its context on ``belief`` at each task
start and after each step, logging each step with the return of the episodes it learnt from.
Transitions it cannot use are rejected, logged (throttled) and counted on ``/diagnostics``; when
transitions stop it publishes nothing, or a configured safe action, until they come back.

It follows one transition stream at a time (``fastadapt_ros.stream_choice``): a second sim, a
replayed recording or a stray message is refused and counted while the followed stream is live;
once that one has been silent for ``stall_timeout_s`` (a sim that stopped or restarted), the next
stream to send is followed, with a fresh belief.

The ``checkpoint`` parameter can be set at runtime: the new model is loaded and checked
against the incoming stream before it replaces the old one, atomically, with a fresh belief;
a file that cannot be used is rejected with the reason and the old model keeps acting.
"""
from __future__ import annotations

import functools
import hashlib
import json
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.node import Node
from std_msgs.msg import Float32MultiArray, Float64MultiArray, String

from fastadapt_ros import ros_interface as ri
from fastadapt_ros.agent import Agent
from fastadapt_ros.checkpoint import CheckpointError, CheckpointInfo, load_deployable
from fastadapt_ros.context_adaptation import Update
from fastadapt_ros.context_policy import ContextPolicy
from fastadapt_ros.pearl import PearlAgent
from fastadapt_ros.online_agent import (
    REJECTION_REASONS, ContextOnlineAgent, StreamFollower, TransitionRejected, follower_for,
)
from fastadapt_ros.package_files import shipped_file
from fastadapt_ros.spaces import SpaceSpec, describe_name_difference
from fastadapt_ros.stream_choice import StreamChoice, StreamEnv
from fastadapt_ros.wire_format import (
    SAFE_ACTION_LABEL, WireFormatError, array_label, latent_names, obs_names_from_label, step_label, stream_position,
)

DEFAULT_CHECKPOINT_NAME = "HalfCheetahDir-varibad.safetensors"
#: Every reason a transition is refused, as counted on /diagnostics.
REJECTED = (*REJECTION_REASONS, "env_mismatch")
#: ``safe_action``'s value for none: an empty array would not survive `ros2 param dump` and
#: ``--params-file`` (rcl reads ``[]`` as no value).
NO_SAFE_ACTION = [math.nan]
#: No QoS event handlers on the publishers: a subscriber with incompatible QoS reports it itself,
#: and each handler is two more entities the executor handles around every message.
QUIET = PublisherEventCallbacks(use_default_callbacks=False)


def default_checkpoint() -> str:
    """The shipped HalfCheetahDir checkpoint: the installed share/ first, else the source tree."""
    return str(shipped_file("checkpoints", DEFAULT_CHECKPOINT_NAME))


@dataclass(frozen=True)
class LoadedModel:
    """A checkpoint ready to act; replaced as a whole, never modified."""

    path: str
    sha256: str
    agent: Agent | ContextPolicy | PearlAgent
    info: CheckpointInfo

    @classmethod
    def load(cls, path: str) -> "LoadedModel":
        agent, info = load_deployable(path)
        return cls(path, hashlib.sha256(Path(path).read_bytes()).hexdigest(), agent, info)

    @property
    def adapts_by_gradient(self) -> bool:
        return isinstance(self.agent, ContextPolicy)

    def follower(self, deterministic: bool, seed: int, inner_steps: int = 0) -> StreamFollower:
        return follower_for(self.agent, self.info, deterministic, seed, inner_steps or None)

    @property
    def samples_posterior(self) -> bool:
        """PEARL's posterior sampling: its belief is the posterior it draws z from."""
        return isinstance(self.agent, PearlAgent)

    @functools.cached_property  # read at every transition
    def acts_on_belief(self) -> bool:
        """Whether it has a belief to publish: not the average policy (state alone), nor CAVIA or MAML."""
        if self.samples_posterior:
            return True
        return not self.adapts_by_gradient and self.info.architecture.belief_input != "none"

    @functools.cached_property  # read at every transition
    def latent_label(self) -> str:
        """The ``belief`` message's label of its latent dimension (a belief agent's, or PEARL's z)."""
        if self.samples_posterior:
            return latent_names(self.info.architecture.latent_dim, 0)
        encoder = self.info.architecture.encoder
        return latent_names(encoder.latent_dim, encoder.temporal_latent_dim)

    def inner_steps(self, asked: int = 0) -> int:
        """A CAVIA or MAML agent's inner steps per task: ``asked``, else the checkpoint's."""
        return asked or self.info.architecture.inner_steps

    def too_few_episodes(self, env, inner_steps: int = 0) -> str | None:
        """Why the stream's tasks end before a CAVIA or MAML agent acts adapted, if they do."""
        if not self.adapts_by_gradient or env is None or env.episodes_per_task is None:
            return None
        arch, steps = self.info.architecture, self.inner_steps(inner_steps)
        adapting = arch.rollouts_per_step * steps
        if env.episodes_per_task > adapting:
            return None
        return (f"the sim runs {env.episodes_per_task} episode(s) per task, and this {self.info.algorithm} agent "
                f"adapts on the first {adapting} ({steps} inner step(s) of {arch.rollouts_per_step}): "
                f"set the sim's episodes_per_task above {adapting} for it to act adapted")

    def mismatches(self, obs_names, action_space: SpaceSpec | None) -> list[str]:
        reasons = []
        expected = self.info.observation_space.names
        if obs_names is not None and tuple(obs_names) != expected:
            reasons.append(describe_name_difference(expected, obs_names, "observation"))
        if action_space is not None:
            reasons += self.info.action_space.mismatches(action_space, "action")
        return reasons

    def description(self, deterministic: bool, seed: int, inner_steps: int = 0) -> dict:
        """What ``~/model`` publishes, so a recording says which agent acted, and how."""
        info = self.info
        described = {"checkpoint": self.path, "sha256": self.sha256, "env_id": info.env_id,
                     "algorithm": info.algorithm, "frames": info.frames, "deterministic": deterministic}
        if self.adapts_by_gradient:  # its adaptation episodes sample: the seed replays them
            described.update(seed=seed, inner_steps=self.inner_steps(inner_steps))
        elif self.samples_posterior:  # and so do PEARL's draws of z
            described.update(seed=seed)
        return described


class PolicyNode(Node):
    def __init__(self, **node_kwargs):
        super().__init__("policy_node", **node_kwargs)
        path = self.declare_parameter(
            "checkpoint", default_checkpoint(),
            ri.described("agent checkpoint (.safetensors); set at runtime to swap models"),
        ).value
        deterministic = self.declare_parameter(
            "deterministic", True, ri.described("act with the mean action instead of sampling (CAVIA, MAML: once "
                                                "adapted; their adaptation episodes sample)")
        ).value
        self._seed = self.declare_parameter(
            "seed", 0, ri.described("seed of a CAVIA or MAML agent's action noise and of a PEARL agent's "
                                            "draws of z, with each task's index", True, within=(0, 2**31 - 1)),
        ).value
        self._inner_steps = self.declare_parameter(
            "inner_steps", 0, ri.described("inner steps a CAVIA or MAML agent takes per task, each on its "
                                           "rollouts_per_step episodes (0: the checkpoint's)", True, within=(0, 1000)),
        ).value
        self._log_period = self.declare_parameter(
            "belief_log_period", 0,
            ri.described("log the belief every this many steps (0: never)", within=(0, 2**31 - 1)),
        ).value
        self._publish_surprise = self.declare_parameter(
            "publish_surprise", True, ri.described("publish the reward decoder's surprise at every transition"),
        ).value
        self._stall_timeout = self.declare_parameter(
            "stall_timeout_s", 1.0,
            ri.described("after this long without a transition the loop counts as stalled, and another "
                      "transition stream (a restarted sim) may take over", within=(0.1, 3600.0)),
        ).value
        self._safe_action = self._safe_action_of(self.declare_parameter(
            "safe_action", NO_SAFE_ACTION,
            ri.described("action published (labelled 'safe') while stalled; [nan]: none"),
        ).value)
        self._require_same_env = self.declare_parameter(
            "require_same_env", False,
            ri.described("refuse a checkpoint trained on another task distribution (env id) than the stream's "
                      "sim runs, and do not act on such a stream; off, it acts and warns"),
        ).value
        diagnostics_period = self.declare_parameter(
            "diagnostics_period_s", 1.0, ri.described("publish /diagnostics this often", True, within=(0.1, 60.0)),
        ).value
        self._model = LoadedModel.load(path)  # a node without a usable model has nothing to do
        self._check_safe_action(self._safe_action, self._model)
        self._lock = threading.Lock()
        self._streams = StreamChoice(self._model.follower(deterministic, self._seed, self._inner_steps))
        self._not_acting: str | None = None  # why the model does not act on the followed stream
        self._fit_warning: str | None = None  # how the model acts on the followed stream but not as trained
        self._rejected_label: str | None = None
        self._refused_stream: int | None = None
        self.counts = dict.fromkeys(("processed", "repeated", *REJECTED, "safe_actions", "swaps", "swaps_rejected",
                                     "streams_followed", "inner_steps", "dropped_episodes"), 0)
        self._inner_step_ms: deque[float] = deque(maxlen=1000)  # each inner step's compute time
        self._reported_counts = dict(self.counts)
        self._latencies_us: deque[float] = deque(maxlen=10_000)
        self._last_transition_at: float | None = None  # monotonic time of the last accepted one
        self._stalled = False
        torch.set_num_threads(1)  # one small batch per message: threads only add latency

        publish = dict(event_callbacks=QUIET)
        self.action_pub = self.create_publisher(Float64MultiArray, ri.ACTION_TOPIC, ri.STREAM_QOS, **publish)
        self.belief_pub = self.create_publisher(Float32MultiArray, ri.BELIEF_TOPIC, ri.STREAM_QOS, **publish)
        self.surprise_pub = self.create_publisher(Float64MultiArray, ri.SURPRISE_TOPIC, ri.STREAM_QOS, **publish)
        self.model_pub = self.create_publisher(String, ri.MODEL_TOPIC, ri.LATCHED_QOS, **publish)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, ri.DIAGNOSTICS_TOPIC, ri.DIAGNOSTICS_QOS,
                                                     **publish)
        self.create_subscription(Float64MultiArray, ri.TRANSITION_TOPIC, self._on_transition, ri.STREAM_QOS)
        self.create_subscription(String, ri.ENV_INFO_TOPIC, self._on_env_info, ri.LATCHED_QOS)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        # A watchdog, reset by every transition: it runs only while the stream pauses (every
        # 0.1 s then), never between two steps of a loop faster than 10 Hz.
        self._stream_watchdog = ri.steady_timer(self, 0.1, self._watch_stream)
        ri.steady_timer(self, diagnostics_period, self._publish_diagnostics)
        self._log_model("loaded")

    @property
    def _online(self) -> StreamFollower:
        """The agent on the followed stream."""
        return self._streams.online

    @property
    def transitions_processed(self) -> int:
        return self.counts["processed"]

    @property
    def transitions_rejected(self) -> int:
        return sum(self.counts[k] for k in REJECTED)

    # -- parameters ----------------------------------------------------------------------------

    @staticmethod
    def _safe_action_of(values) -> list[float]:
        """The safe action a parameter value sets: none for [nan] (or empty)."""
        values = list(values or [])
        return [] if len(values) == 1 and math.isnan(values[0]) else values

    @staticmethod
    def _check_safe_action(values, model: LoadedModel) -> None:
        size = model.info.action_space.size
        if values and (len(values) != size or not all(math.isfinite(v) for v in values)):
            raise ValueError(f"safe_action must be [nan] (none) or {size} finite numbers, got {list(values)}")

    def _on_set_parameters(self, params) -> SetParametersResult:
        staged = {}
        for p in params:
            if p.name == "checkpoint":
                try:
                    model = LoadedModel.load(p.value)
                except CheckpointError as e:
                    return self._refuse(str(e))
                staged["model"] = model
            elif p.name == "deterministic":
                staged["deterministic"] = bool(p.value)
            elif p.name == "belief_log_period":
                staged["log_period"] = int(p.value)
            elif p.name == "publish_surprise":
                staged["publish_surprise"] = bool(p.value)
            elif p.name == "stall_timeout_s":
                staged["stall_timeout"] = float(p.value)
            elif p.name == "safe_action":
                staged["safe_action"] = self._safe_action_of(p.value)
            elif p.name == "require_same_env":
                staged["require_same_env"] = bool(p.value)
        model = staged.get("model", self._model)
        require_same_env = staged.get("require_same_env", self._require_same_env)
        with self._lock:  # the stream a swap must fit is the one followed now (or the next, see swap_target)
            stream = self._streams.stream
            names, env = self._streams.swap_target(time.monotonic(), self._stall_timeout)
        if "model" in staged:
            reasons = model.mismatches(names, env.action_space if env else None)
            if env and require_same_env and env.env_id != model.info.env_id:
                reasons.append(f"it was trained on {model.info.env_id}, the stream is {env.env_id} "
                               "(require_same_env is set)")
            if reasons:
                return self._refuse(f"{model.path} does not fit the running stream: " + "; ".join(reasons))
        try:
            self._check_safe_action(staged.get("safe_action", self._safe_action), model)
        except ValueError as e:
            return self._refuse(str(e)) if "model" in staged else SetParametersResult(successful=False, reason=str(e))
        # Built outside the lock: the loop keeps acting meanwhile.
        online = None
        if "model" in staged:
            online = model.follower(self._online.deterministic, self._seed, self._inner_steps)
        with self._lock:
            if online is not None and self._streams.stream != stream:
                self.counts["swaps_rejected"] += 1
                return SetParametersResult(successful=False, reason="another transition stream was taken up "
                                                                    "while the checkpoint loaded; set it again")
            deterministic = staged.get("deterministic", self._online.deterministic)
            if online is not None:
                online.continue_from(self._online)
                self._model = model
                self._streams.replace_online(online)
                self.counts["swaps"] += 1
            self._online.deterministic = deterministic
            self._log_period = staged.get("log_period", self._log_period)
            self._publish_surprise = staged.get("publish_surprise", self._publish_surprise)
            self._stall_timeout = staged.get("stall_timeout", self._stall_timeout)
            self._safe_action = staged.get("safe_action", self._safe_action)
            self._require_same_env = require_same_env
            self._refit()
        if "model" in staged:
            self._log_model("swapped to")
        elif "deterministic" in staged:
            self._announce_model()
        return SetParametersResult(successful=True)

    def _refuse(self, reason: str) -> SetParametersResult:
        with self._lock:
            self.counts["swaps_rejected"] += 1
        self.get_logger().error(f"checkpoint rejected, keeping {self._model.path}: {reason}")
        return SetParametersResult(successful=False, reason=reason)

    def _announce_model(self) -> None:
        description = self._model.description(self._online.deterministic, self._seed, self._inner_steps)
        self.model_pub.publish(String(data=json.dumps(description)))

    def _log_model(self, verb: str) -> None:
        info = self._model.info
        self._announce_model()
        self.get_logger().info(
            f"{verb} {self._model.path}: {info.algorithm} agent for {info.env_id} "
            f"({info.observation_space.size} observations, {info.action_space.kind} actions "
            f"of size {info.action_space.size}, trained for {info.frames} frames)"
            + (self._adaptation_said() if self._model.adapts_by_gradient else "")
        )
        if self._fit_warning:
            self.get_logger().warn(self._fit_warning)

    # -- the stream ----------------------------------------------------------------------------

    def _refit(self) -> None:
        """Say again whether, and how, the model fits the followed stream's env (under the lock)."""
        env = self._streams.env()
        self._not_acting = None
        self._fit_warning = self._model.too_few_episodes(env, self._inner_steps)
        if isinstance(self._online, ContextOnlineAgent):  # its inner step learns from whole episodes
            self._online.horizon = env.horizon if env else None
        if env is None:
            if self._require_same_env and self._streams.stream is not None:
                self._not_acting = (f"stream {self._streams.stream}, whose env is not known: no env_info "
                                    "names it (require_same_env is set)")
            return
        reasons = self._model.mismatches(None, env.action_space)
        trained_on = self._model.info.env_id
        if trained_on != env.env_id:
            if self._require_same_env:
                reasons.append(f"the model was trained on {trained_on} (require_same_env is set)")
            else:
                other = f"acting on {env.env_id} with a checkpoint trained on {trained_on}"
                self._fit_warning = "; ".join(filter(None, (other, self._fit_warning)))
        self._not_acting = f"env {env.env_id}: " + "; ".join(reasons) if reasons else None

    def _say_fit(self) -> None:
        """Log what ``_refit`` found, when the model does not simply fit."""
        if self._not_acting:
            self.get_logger().error(f"the model cannot act in {self._not_acting}")
        elif self._fit_warning:
            self.get_logger().warn(self._fit_warning)

    def _on_env_info(self, msg: String) -> None:
        try:
            info = json.loads(msg.data)
            counts = {key: info.get(key) for key in ("episodes_per_task", "horizon")}
            for key, value in counts.items():
                if value is not None and (not isinstance(value, int) or isinstance(value, bool) or value < 1):
                    raise TypeError(f"{key} {value!r} is not a positive integer")
            env = StreamEnv(str(info["env_id"]), SpaceSpec.from_dict(info["observation_space"]).names,
                            SpaceSpec.from_dict(info["action_space"]), **counts)
            stream = info.get("stream")
            if stream is not None and not isinstance(stream, int):
                raise TypeError(f"stream {stream!r} is not an integer")
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            self.get_logger().error(f"ignoring malformed env_info: {e!r}")
            return
        with self._lock:
            if not self._streams.announce(stream, env):
                return  # another stream's: it counts once that stream is followed
            self._refit()
            self._say_fit()

    def _admit(self, position) -> bool:
        """Whether a transition's stream is the followed one, now or from now on (under the lock)."""
        admission = self._streams.admit(position, time.monotonic(), self._stall_timeout)
        if admission.switched:
            self.counts["streams_followed"] += 1
            self._rejected_label = None
            self._refit()
            said = f"following transition stream {position.stream}"
            if admission.left is not None:
                said += f" (stream {admission.left} silent for {admission.quiet_for:.1f} s)"
            self.get_logger().info(said + (": its belief goes on" if admission.resumed else ""))
            self._say_fit()
        elif not admission.admitted:
            self.counts["other_stream"] += 1
            if position.stream != self._refused_stream:
                self._refused_stream = position.stream
                self.get_logger().warn(
                    f"refusing transitions of stream {position.stream} (step {position.step}): following stream "
                    f"{self._streams.stream}, which is live; another stream is taken up only once the agent "
                    f"has acted on no new step of the followed one for {self._stall_timeout:g} s (stall_timeout_s)",
                    throttle_duration_sec=5.0)
        return admission.admitted

    # -- the loop ------------------------------------------------------------------------------

    def _on_transition(self, msg: Float64MultiArray, msg_info) -> None:
        with self._lock:
            out = self._process(msg)
            if out is None:
                return
            tr = out.transition
            self.action_pub.publish(ri.labelled_array(Float64MultiArray, out.action, step_label(tr.step, tr.stream)))
            received_ns = msg_info.get("received_timestamp", 0)
            if received_ns:
                self._latencies_us.append((time.time_ns() - received_ns) / 1e3)
            if out.repeated:
                return
            self._stream_watchdog.reset()
            mean, logvar = out.belief_mean, out.belief_logvar
            if not self._model.acts_on_belief:
                mean = logvar = None
            if mean is not None:
                self.belief_pub.publish(ri.belief_msg(tr.step, mean, logvar, tr.stream, self._model.latent_label))
            surprise = self._online.last_surprise() if self._publish_surprise else None
            if surprise is not None:
                self.surprise_pub.publish(ri.surprise_msg(tr.step, surprise.values(), tr.stream))
            dropped = self._online.dropped_episodes
            update = self._online.finish_step()  # after the action: the sim resets meanwhile
            dropped = self._online.dropped_episodes - dropped
            published = self._online.published_context(out, update)
            if published is not None:
                self.belief_pub.publish(ri.context_msg(tr.step, *published, tr.stream))
            if update is not None:
                self._inner_step_ms.append(update.wall_s * 1e3)
                self.counts["inner_steps"] += 1
                # The step's compute time is not the stream's silence.
                self._last_transition_at = time.monotonic()
                self._streams.moved_on(self._last_transition_at)
                said = self._update_said(tr, update)
            self.counts["dropped_episodes"] += dropped
        if update is not None:
            self.get_logger().info(said)
        if dropped:
            self.get_logger().warn(
                f"task {tr.task}: not learning from episode {tr.episode} ({tr.t} steps): an inner step learns from "
                "whole episodes of one length, from their start (the stream's horizon, else the batch's first)",
                throttle_duration_sec=5.0)
        if mean is not None and self._log_period and tr.step % self._log_period == 0:
            self.get_logger().info(
                f"step {tr.step} (task {tr.task} episode {tr.episode} t {tr.t}): belief mean "
                f"{np.array2string(mean, precision=2)} logvar {np.array2string(logvar, precision=2)}"
            )

    def _adaptation_said(self) -> str:
        arch, steps = self._model.info.architecture, self._model.inner_steps(self._inner_steps)
        later = f" ({arch.inner_lr * arch.later_lr_factor:g} after the first)" if steps > 1 else ""
        return (f"; each task it takes {steps} inner step(s) of lr {arch.inner_lr:g}{later}, "
                f"each on {arch.rollouts_per_step} episodes")

    def _update_said(self, tr, update: Update) -> str:
        """The log line of an inner step (under the lock: of the model that took it)."""
        returns = update.returns_before
        said = []
        if update.context.size:
            said.append(f"context {np.array2string(update.context, precision=3)}" if update.context.size <= 8
                        else f"context of norm {np.linalg.norm(update.context):.3f}")
        if self._model.info.algorithm == "maml":
            said.append(f"weights moved {update.weight_change:.4f}")
        return (f"task {tr.task}: inner step {update.step}/{self._model.inner_steps(self._inner_steps)} on "
                f"{returns.size} episodes (mean return {returns.mean():.2f}, from {returns.min():.2f} to "
                f"{returns.max():.2f}) in "
                f"{update.wall_s * 1e3:.1f} ms: " + ", ".join(said))

    def _process(self, msg: Float64MultiArray):
        """Check and apply one transition: the agent's output, or None (rejected and counted)."""
        label = array_label(msg)
        try:
            position = stream_position(label, msg.data)
        except WireFormatError as e:
            return self._reject(TransitionRejected("malformed", f"malformed transition: {e}"))
        if not self._admit(position):
            return None
        if label == self._online.label and self._not_acting:
            self.counts["env_mismatch"] += 1
            self.get_logger().error(f"not acting: the model does not fit {self._not_acting}",
                                    throttle_duration_sec=5.0)
            return None
        last_step = self._online.last_step
        try:
            out = self._online.step(label, msg.data)
        except TransitionRejected as e:
            return self._reject(e, label)
        self.counts["repeated" if out.repeated else "processed"] += 1
        if out.repeated:
            return out  # a re-send: the loop has not moved on
        if last_step < 0 and not out.transition.new_task:
            self.get_logger().warn("joined mid-task: " + (
                "adapting from the initial context, on the task's whole episodes to come"
                if self._model.adapts_by_gradient else "the belief starts from the prior"))
        self._last_transition_at = time.monotonic()
        self._streams.moved_on(self._last_transition_at)
        if self._stalled:
            self._stalled = False
            self.get_logger().info("transitions are back: acting again")
        return out

    def _reject(self, e: TransitionRejected, label: str = "") -> None:
        self.counts[e.reason] += 1
        if e.reason == "obs_mismatch":
            self._say_stream_rejected(label)
        else:
            self.get_logger().warn(f"ignoring transition ({e.reason}, {self.counts[e.reason]} so far): {e}",
                                   throttle_duration_sec=1.0)
        return None

    def _say_stream_rejected(self, label: str) -> None:
        if label == self._rejected_label:
            return  # said once per distinct stream; counted every time
        self._rejected_label = label
        model = self._model
        reasons = model.mismatches(obs_names_from_label(label), None)
        self.get_logger().error(
            f"refusing the transition stream: it does not fit {model.path} "
            f"({model.info.env_id}): " + "; ".join(reasons)
        )

    def _watch_stream(self) -> None:
        """Notice a stalled stream: say so, and publish the safe action while it lasts."""
        with self._lock:
            if self._last_transition_at is None:
                return
            waited = time.monotonic() - self._last_transition_at
            stalled = waited > self._stall_timeout
            if stalled and self._safe_action:
                self.action_pub.publish(
                    ri.labelled_array(Float64MultiArray, self._safe_action, SAFE_ACTION_LABEL))
                self.counts["safe_actions"] += 1
            was_stalled, self._stalled = self._stalled, stalled
        if stalled and not was_stalled:
            what = f"publishing the safe action {self._safe_action}" if self._safe_action else "publishing nothing"
            self.get_logger().warn(f"no transition for {waited:.1f} s: {what} until the stream is back")

    def _publish_diagnostics(self) -> None:
        with self._lock:
            counts, previous = dict(self.counts), self._reported_counts
            self._reported_counts = counts
            latencies, inner_ms = np.array(self._latencies_us), np.array(self._inner_step_ms)
            stalled, not_acting, fit_warning, model = self._stalled, self._not_acting, self._fit_warning, self._model
            last_step, since, stream, env = (self._online.last_step, self._last_transition_at, self._streams.stream,
                                             self._streams.env())
        new = {k: counts[k] - previous[k] for k in counts}
        rejected = {k: new[k] for k in REJECTED if new[k]}
        level, message = DiagnosticStatus.OK, "acting"
        if since is None:
            message = "waiting for transitions"
        if fit_warning:
            level, message = DiagnosticStatus.WARN, fit_warning
        if stalled:
            level, message = DiagnosticStatus.WARN, "stalled: no transitions"
        if rejected:
            level = DiagnosticStatus.WARN
            message = "rejected " + ", ".join(f"{n} {k}" for k, n in rejected.items()) + " since the last report"
        if not_acting or (new["obs_mismatch"] and not new["processed"]):
            level = DiagnosticStatus.ERROR
            message = f"not acting: {not_acting or 'the transition stream does not fit the model'}"
        values = {"checkpoint": model.path, "checkpoint_env_id": model.info.env_id,
                  "env_id": env.env_id if env else "", "stream": "" if stream is None else stream,
                  "last_step": last_step,
                  "seconds_since_transition": "" if since is None else f"{time.monotonic() - since:.3f}",
                  **counts}
        if inner_ms.size:
            values.update(last_inner_step_ms=f"{inner_ms[-1]:.1f}", max_inner_step_ms=f"{inner_ms.max():.1f}")
        if latencies.size:
            p50, p99 = np.percentile(latencies, [50, 99])
            values.update(latency_p50_us=f"{p50:.0f}", latency_p99_us=f"{p99:.0f}", latency_samples=latencies.size)
        status = DiagnosticStatus(level=level, name=f"{self.get_name()}: agent loop", message=message,
                                  hardware_id=env.env_id if env else model.info.env_id,
                                  values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self.diagnostics_pub.publish(array)


def main(args=None) -> None:
    ri.run_node(PolicyNode, args, startup_errors=(CheckpointError,))


if __name__ == "__main__":
    main()
