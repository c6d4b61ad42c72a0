"""A node that records what the loop sends, and can drive a policy node itself."""
from __future__ import annotations

import json
import threading

import numpy as np
from rclpy.node import Node
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float32MultiArray, Float64MultiArray, String

from fastadapt_ros import ros_interface as ri
from fastadapt_ros.wire_format import (
    SAFE_ACTION_LABEL, Transition, answered_step, array_label, decode_transition, is_context_message,
    obs_names_from_label, step_label,
)


class Probe(Node):
    """Records transitions, actions, beliefs and surprises by step, and the diagnostics.

    A step's action can arrive twice (the policy node repeats it when the sim re-sends the step);
    ``actions`` keeps one per step and ``action_count`` counts them. ``beliefs`` keeps arrival order.
    """

    def __init__(self, **kwargs):
        super().__init__("probe", **kwargs)
        self.lock = threading.Lock()
        self.transitions: dict[int, Transition] = {}
        self.actions: dict[int, np.ndarray] = {}
        self.action_count: dict[int, int] = {}
        self.safe_actions: list[np.ndarray] = []
        self.beliefs: list[tuple[np.ndarray, np.ndarray]] = []
        self.belief_by_step: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.contexts: dict[int, np.ndarray] = {}  # a CAVIA or MAML agent's, by step
        self.context_labels: set[str] = set()
        self.belief_labels: set[str] = set()
        self.surprise_by_step: dict[int, np.ndarray] = {}
        self.diagnostics: list[dict] = []  # the policy node's status: level, message and values
        self.task_msgs: list[np.ndarray] = []
        self.transition_sub = self.create_subscription(
            Float64MultiArray, ri.TRANSITION_TOPIC, self._on_transition, ri.STREAM_QOS)
        self.action_sub = self.create_subscription(
            Float64MultiArray, ri.ACTION_TOPIC, self._on_action, ri.STREAM_QOS)
        self.belief_sub = self.create_subscription(
            Float32MultiArray, ri.BELIEF_TOPIC, self._on_belief, ri.STREAM_QOS)
        self.create_subscription(Float64MultiArray, ri.TASK_TOPIC, self._on_task, ri.LATCHED_QOS)
        self.create_subscription(Float64MultiArray, ri.SURPRISE_TOPIC, self._on_surprise, ri.STREAM_QOS)
        self.create_subscription(DiagnosticArray, ri.DIAGNOSTICS_TOPIC, self._on_diagnostics, ri.DIAGNOSTICS_QOS)

    def _on_transition(self, msg):
        names = obs_names_from_label(array_label(msg))
        tr = decode_transition(msg.data, len(names))
        with self.lock:
            self.transitions[tr.step] = tr

    def _on_action(self, msg):
        label = array_label(msg)
        with self.lock:
            if label == SAFE_ACTION_LABEL:
                self.safe_actions.append(np.asarray(msg.data))
                return
            step = answered_step(label)
            self.actions[step] = np.asarray(msg.data)
            self.action_count[step] = self.action_count.get(step, 0) + 1

    def _on_belief(self, msg):
        if is_context_message(msg):
            with self.lock:
                self.contexts[answered_step(array_label(msg))] = np.asarray(msg.data)
                self.context_labels.add(msg.layout.dim[2].label)
            return
        step, mean, logvar = ri.belief_from_msg(msg)
        with self.lock:
            self.belief_labels.add(msg.layout.dim[2].label)
            self.beliefs.append((mean, logvar))
            self.belief_by_step[step] = (mean, logvar)

    def _on_surprise(self, msg):
        with self.lock:
            self.surprise_by_step[answered_step(array_label(msg))] = np.asarray(msg.data)

    def _on_diagnostics(self, msg):
        with self.lock:
            self.diagnostics += [{"level": int.from_bytes(s.level, "little") if isinstance(s.level, bytes) else s.level,
                                  "message": s.message, **{kv.key: kv.value for kv in s.values}}
                                 for s in msg.status]

    def _on_task(self, msg):
        with self.lock:
            self.task_msgs.append(np.asarray(msg.data))


class TransitionDriver(Probe):
    """Stands in for a sim: publishes transitions it is given and collects the replies."""

    def __init__(self, env_info: dict | None, **kwargs):
        super().__init__(**kwargs)
        self.destroy_subscription(self.transition_sub)
        self.transition_pub = self.create_publisher(Float64MultiArray, ri.TRANSITION_TOPIC, ri.STREAM_QOS)
        if env_info is not None:  # None: a stray publisher, as `ros2 topic pub` is
            env_pub = self.create_publisher(String, ri.ENV_INFO_TOPIC, ri.LATCHED_QOS)
            env_pub.publish(String(data=json.dumps(env_info)))

    def send(self, tr: Transition, label: str) -> None:
        self.transition_pub.publish(ri.transition_msg(tr, label))

    def send_raw(self, data, label: str) -> None:
        self.transition_pub.publish(ri.labelled_array(Float64MultiArray, data, label))


class FakePolicy(Probe):
    """Stands in for a policy node: records what the sim sends and publishes the actions it is given."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.destroy_subscription(self.action_sub)  # so action_pub's matched count is the sim alone
        self.action_pub = self.create_publisher(Float64MultiArray, ri.ACTION_TOPIC, ri.STREAM_QOS)

    def act(self, values, step=None, label=None):
        label = label or (step_label(step) if step is not None else "action")
        self.action_pub.publish(ri.labelled_array(Float64MultiArray, values, label))
