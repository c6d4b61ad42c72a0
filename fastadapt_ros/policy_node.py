"""ROS 2 node that runs a trained (or untrained) agent online.

At every incoming ``transition`` it updates the belief, publishes an ``action`` and the
``belief``. The ``checkpoint`` parameter can be set at runtime: the new model is loaded and
checked against the incoming stream before it replaces the old one, atomically, with a fresh
belief; a file that cannot be used is rejected with the reason and the old model keeps acting.
"""
from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rclpy
import torch
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from std_msgs.msg import Float32MultiArray, Float64MultiArray, String

from fastadapt_ros import ros_interface as ri
from fastadapt_ros.agent import Agent
from fastadapt_ros.belief_encoder import Belief
from fastadapt_ros.checkpoint import CheckpointError, CheckpointInfo, load_checkpoint
from fastadapt_ros.spaces import SpaceSpec, describe_name_difference
from fastadapt_ros.wire_format import (
    WireFormatError, action_label, decode_transition, obs_names_from_label, transition_label,
)

DEFAULT_CHECKPOINT_NAME = "HalfCheetahDir-varibad.safetensors"


def default_checkpoint() -> str:
    """The shipped HalfCheetahDir checkpoint: the installed share/ first, else the source tree."""
    folders = []
    try:
        from ament_index_python.packages import get_package_share_directory

        folders.append(Path(get_package_share_directory("fastadapt_ros")) / "checkpoints")
    except (ImportError, LookupError, OSError):  # not installed in a sourced ROS 2 workspace
        pass
    folders.append(Path(__file__).resolve().parents[1] / "checkpoints")
    for folder in folders:
        if (folder / DEFAULT_CHECKPOINT_NAME).is_file():
            return str(folder / DEFAULT_CHECKPOINT_NAME)
    return str(folders[0] / DEFAULT_CHECKPOINT_NAME)


@dataclass(frozen=True)
class LoadedModel:
    """A checkpoint ready to act; replaced as a whole, never modified."""

    path: str
    agent: Agent
    info: CheckpointInfo
    label: str  # the transition label a fitting stream carries

    @classmethod
    def load(cls, path: str) -> "LoadedModel":
        agent, info = load_checkpoint(path)
        if agent.is_oracle:
            raise CheckpointError(f"{path}: a multi-task oracle acts on the true task, which a deployed "
                                  "agent never sees; it is for evaluation only")
        return cls(path, agent, info, transition_label(info.observation_space.names))

    def mismatches(self, obs_names, action_space: SpaceSpec | None) -> list[str]:
        reasons = []
        expected = self.info.observation_space.names
        if obs_names is not None and tuple(obs_names) != expected:
            reasons.append(describe_name_difference(expected, obs_names, "observation"))
        if action_space is not None:
            reasons += self.info.action_space.mismatches(action_space, "action")
        return reasons


class PolicyNode(Node):
    def __init__(self, **node_kwargs):
        super().__init__("policy_node", **node_kwargs)
        path = self.declare_parameter(
            "checkpoint", default_checkpoint(),
            ParameterDescriptor(description="agent checkpoint (.safetensors); set at runtime to swap models"),
        ).value
        self._deterministic = self.declare_parameter(
            "deterministic", True, ParameterDescriptor(description="act with the mean action instead of sampling")
        ).value
        self._log_period = self.declare_parameter(
            "belief_log_period", 0,
            ParameterDescriptor(description="log the belief every this many steps (0: never)"),
        ).value
        self._model = LoadedModel.load(path)  # a node without a usable model has nothing to do
        self._lock = threading.Lock()
        self._stream_obs_names: tuple[str, ...] | None = None
        self._env_action_space: SpaceSpec | None = None
        self._env_mismatch: str | None = None  # why the model cannot act in the announced env
        self._rejected_label: str | None = None
        self.transitions_processed = 0
        self.transitions_rejected = 0
        self._belief: Belief = self._model.agent.prior(1)
        self._prev_action: torch.Tensor | None = None  # what was last sent, whichever model sent it
        self._last_step = -1
        self._last_action_msg: Float64MultiArray | None = None
        torch.set_num_threads(1)  # one small batch per message: threads only add latency

        self.action_pub = self.create_publisher(Float64MultiArray, ri.ACTION_TOPIC, ri.STREAM_QOS)
        self.belief_pub = self.create_publisher(Float32MultiArray, ri.BELIEF_TOPIC, ri.STREAM_QOS)
        self.create_subscription(Float64MultiArray, ri.TRANSITION_TOPIC, self._on_transition, ri.STREAM_QOS)
        self.create_subscription(String, ri.ENV_INFO_TOPIC, self._on_env_info, ri.LATCHED_QOS)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._log_model("loaded")

    # -- parameters ----------------------------------------------------------------------------

    def _on_set_parameters(self, params) -> SetParametersResult:
        staged = {}
        for p in params:
            if p.name == "checkpoint":
                try:
                    model = LoadedModel.load(p.value)
                except CheckpointError as e:
                    return self._refuse(str(e))
                reasons = model.mismatches(self._stream_obs_names, self._env_action_space)
                if reasons:
                    return self._refuse(f"{p.value} does not fit the running stream: " + "; ".join(reasons))
                staged["model"] = model
            elif p.name == "deterministic":
                staged["deterministic"] = bool(p.value)
            elif p.name == "belief_log_period":
                staged["log_period"] = int(p.value)
        with self._lock:
            if "model" in staged:
                new = staged["model"]
                if new.info.action_space != self._model.info.action_space:
                    self._prev_action = None  # not an input the new encoder can take
                self._model = new
                self._belief = new.agent.prior(1)
                self._env_mismatch = None  # a model that does not fit the env was refused above
            self._deterministic = staged.get("deterministic", self._deterministic)
            self._log_period = staged.get("log_period", self._log_period)
        if "model" in staged:
            self._log_model("swapped to")
        return SetParametersResult(successful=True)

    def _refuse(self, reason: str) -> SetParametersResult:
        self.get_logger().error(f"checkpoint rejected, keeping {self._model.path}: {reason}")
        return SetParametersResult(successful=False, reason=reason)

    def _log_model(self, verb: str) -> None:
        info = self._model.info
        self.get_logger().info(
            f"{verb} {self._model.path}: {info.algorithm} agent for {info.env_id} "
            f"({info.observation_space.size} observations, {info.action_space.kind} actions "
            f"of size {info.action_space.size}, trained for {info.frames} frames)"
        )

    # -- the loop ------------------------------------------------------------------------------

    def _on_env_info(self, msg: String) -> None:
        try:
            info = json.loads(msg.data)
            action_space = SpaceSpec.from_dict(info["action_space"])
        except (ValueError, KeyError, TypeError) as e:
            self.get_logger().error(f"ignoring malformed env_info: {e!r}")
            return
        with self._lock:
            self._env_action_space = action_space
            reasons = self._model.mismatches(None, action_space)
            self._env_mismatch = f"env {info.get('env_id')}: " + "; ".join(reasons) if reasons else None
        if reasons:
            self.get_logger().error(f"the model cannot act in {self._env_mismatch}")

    def _on_transition(self, msg: Float64MultiArray) -> None:
        with self._lock:
            result = self._process(msg)
        if result is None:
            return
        action_msg, tr, belief = result
        self.action_pub.publish(action_msg)
        if belief is None:
            return
        mean, logvar = belief.mean[0].numpy(), belief.logvar[0].numpy()
        self.belief_pub.publish(ri.belief_msg(mean, logvar))
        if self._log_period and tr.step % self._log_period == 0:
            self.get_logger().info(
                f"step {tr.step} (task {tr.task} episode {tr.episode} t {tr.t}): belief mean "
                f"{np.array2string(mean, precision=2)} logvar {np.array2string(logvar, precision=2)}"
            )

    def _process(self, msg: Float64MultiArray):
        """Check and apply one transition: (action message, transition, new belief or None)."""
        model = self._model
        label = ri.array_label(msg)
        if label != model.label:
            self._reject_stream(label, model)
            return None
        self._stream_obs_names = model.info.observation_space.names
        if self._env_mismatch:
            self.transitions_rejected += 1
            self.get_logger().error(f"not acting: the model does not fit {self._env_mismatch}",
                                    throttle_duration_sec=5.0)
            return None
        try:
            tr = decode_transition(msg.data, model.info.observation_space.size)
        except WireFormatError as e:
            self.transitions_rejected += 1
            self.get_logger().warn(f"ignoring malformed transition: {e}", throttle_duration_sec=1.0)
            return None
        if tr.step == self._last_step:
            # The sim re-sent a step this node answered: the answer may have been lost (sent
            # before the sim's subscription matched). Repeat it; the sim drops a late repeat.
            return self._last_action_msg, tr, None
        if tr.step < self._last_step and not tr.new_task:
            self.transitions_rejected += 1
            self.get_logger().warn(
                f"ignoring transition {tr.step}: not after step {self._last_step}", throttle_duration_sec=1.0
            )
            return None
        if self._last_step < 0 and not tr.new_task:
            self.get_logger().warn("joined mid-task: the belief starts from the prior")
        # Without the action that led to it (the node joined mid-episode) a transition cannot
        # update the belief: act on it as on an episode start.
        is_transition = not tr.episode_start and self._prev_action is not None
        prev_action = self._prev_action if self._prev_action is not None else model.agent.null_action(1)
        with torch.no_grad():
            belief, out = model.agent.step(
                self._belief, torch.as_tensor(tr.obs, dtype=torch.float32)[None], prev_action,
                torch.tensor([tr.reward], dtype=torch.float32), torch.tensor([is_transition]),
                torch.tensor([tr.new_task]), self._deterministic,
            )
        applied = model.agent.applied_action(out.action)
        self._belief, self._prev_action, self._last_step = belief, applied, tr.step
        self.transitions_processed += 1
        values = applied[0].numpy().astype(np.float64).reshape(-1)
        self._last_action_msg = ri.labelled_array(Float64MultiArray, values, action_label(tr.step))
        return self._last_action_msg, tr, belief

    def _reject_stream(self, label: str, model: LoadedModel) -> None:
        self.transitions_rejected += 1
        if label == self._rejected_label:
            return  # said once per distinct stream; counted every time
        self._rejected_label = label
        try:
            reasons = model.mismatches(obs_names_from_label(label), None)
        except WireFormatError as e:
            reasons = [str(e)]
        self.get_logger().error(
            f"refusing the transition stream: it does not fit {model.path} "
            f"({model.info.env_id}): " + "; ".join(reasons)
        )


def main(args=None) -> None:
    try:
        ri.run_node(PolicyNode, args)
    except CheckpointError as e:
        rclpy.logging.get_logger("policy_node").fatal(f"cannot start: {e}")
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
