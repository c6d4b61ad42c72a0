"""Topic names, QoS profiles and message conversions shared by sim_node and policy_node.

QoS choices (the loop is lockstep: one transition out, one action back):
- ``transition``, ``action``, ``belief``: reliable, volatile, depth 100. Volatile so that no
  stale transition or action is ever replayed to a node that joins late (it would be acted on
  or applied twice); the sim instead re-sends the one pending transition while it waits, and
  the policy node ignores a step it already answered. Depth 100 gives a slow extra subscriber
  (a recorder) slack before a sample it has not acknowledged is dropped.
- ``env_info``, ``task``: reliable, transient-local, depth 1 (latched descriptions).
- ``/clock``: best effort, depth 1, as ROS 2 clock publishers use.
- ``joint_states``: reliable, volatile, depth 100 (a reliable depth-10 subscriber, the
  joint_state_broadcaster's default, matches it).
- ``surprise``: as the stream. ``~/model`` (which checkpoint acts): latched.
- ``/diagnostics``: reliable, volatile, depth 10, which every diagnostics aggregator matches.
"""
from __future__ import annotations

import array
import os
import signal
import sys
import threading
from pathlib import Path

import numpy as np
import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float32MultiArray, Float64MultiArray, MultiArrayDimension

from fastadapt_ros import wire_format
from fastadapt_ros.package_files import shipped_file

RCLError = _rclpy.RCLError  # rcl's failures, e.g. arguments it cannot parse

TRANSITION_TOPIC = "transition"
ACTION_TOPIC = "action"
#: A multi-agent sim's other agent (a partner node): its view of each step, and its move.
PARTNER_TRANSITION_TOPIC = "partner/transition"
PARTNER_ACTION_TOPIC = "partner/action"
BELIEF_TOPIC = "belief"
ENV_INFO_TOPIC = "env_info"
TASK_TOPIC = "task"
JOINT_STATES_TOPIC = "joint_states"
SURPRISE_TOPIC = "surprise"
MODEL_TOPIC = "~/model"
DIAGNOSTICS_TOPIC = "/diagnostics"

STREAM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)


def described(text: str, read_only: bool = False, within: tuple[float, float] | None = None) -> ParameterDescriptor:
    """A parameter's descriptor: what it does and, with ``within``, the closed range rclpy enforces
    (an ``IntegerRange`` for integer bounds, else a ``FloatingPointRange``) at declaration and on
    every set, refusing other values with the range in the reason."""
    descriptor = ParameterDescriptor(description=text, read_only=read_only)
    if within is not None:
        low, high = within
        if isinstance(low, int) and isinstance(high, int):
            descriptor.integer_range = [IntegerRange(from_value=low, to_value=high, step=1)]
        else:
            descriptor.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high))]
    return descriptor


def steady_timer(node, period_s: float, callback):
    """A timer on the steady clock: watchdogs and periodic reports keep wall-clock time whatever
    ``use_sim_time`` says (on sim time they would race with a fast sim and stop with a paused one)."""
    return node.create_timer(period_s, callback, clock=Clock(clock_type=ClockType.STEADY_TIME))


def _typed(msg_type, values) -> array.array:
    # An array of the field's own type is taken as it is; a list is checked element by element.
    return array.array("d" if msg_type is Float64MultiArray else "f", np.asarray(values, dtype=np.float64).ravel())


def labelled_array(msg_type, values, label: str):
    """A one-dimensional Float32/Float64MultiArray whose dimension carries ``label``."""
    msg = msg_type()
    msg.data = _typed(msg_type, values)
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(msg.data), stride=len(msg.data))]
    return msg


def transition_msg(tr: wire_format.Transition, label: str) -> Float64MultiArray:
    return labelled_array(Float64MultiArray, wire_format.encode_transition(tr), label)


def stepped_array(msg_type, step: int, rows: np.ndarray, labels: tuple[str, ...], stream: int | None = None):
    """A 1 x ... array whose outer dimension says the step (and stream) it belongs to, inner ones ``labels``."""
    rows = np.asarray(rows)
    msg = msg_type()
    stride = rows.size
    dims = [MultiArrayDimension(label=wire_format.step_label(step, stream), size=1, stride=stride)]
    for label, size in zip(labels, rows.shape):
        dims.append(MultiArrayDimension(label=label, size=size, stride=stride))
        stride //= size
    msg.layout.dim = dims
    msg.data = _typed(msg_type, rows)
    return msg


def belief_msg(step: int, mean: np.ndarray, logvar: np.ndarray, stream: int | None = None,
               latent_label: str = wire_format.BELIEF_COLUMNS_LABEL) -> Float32MultiArray:
    rows = np.stack((mean, logvar)).astype(np.float32)
    return stepped_array(Float32MultiArray, step, rows, (wire_format.BELIEF_ROWS_LABEL, latent_label), stream)


def context_msg(step: int, context: np.ndarray, weight_change: float | None = None,
                stream: int | None = None) -> Float32MultiArray:
    """A CAVIA context (or MAML's extra inputs and ``weight_change``) as a ``belief`` message."""
    values = np.append(np.asarray(context, dtype=np.float32), [] if weight_change is None else [weight_change])
    names = wire_format.context_names(len(context), weight_change is not None)
    return stepped_array(Float32MultiArray, step, values[None].astype(np.float32),
                         (wire_format.CONTEXT_ROW_LABEL, names), stream)


def surprise_msg(step: int, values, stream: int | None = None) -> Float64MultiArray:
    return stepped_array(Float64MultiArray, step, np.asarray(values, dtype=np.float64),
                         (wire_format.SURPRISE_LABEL,), stream)


def belief_from_msg(msg) -> tuple[int | None, np.ndarray, np.ndarray]:
    """(step, mean, logvar) of a belief message (or of a recorded one decoded from MCAP)."""
    data = np.asarray(msg.data, dtype=np.float32).reshape(2, -1)
    return wire_format.answered_step(wire_format.array_label(msg)), data[0], data[1]


def use_fast_discovery_profile(environ) -> str | None:
    """Point Fast DDS at the package's fast-discovery profile (``config/fastdds_fast_discovery.xml``,
    from share/ when installed) unless the user has configured Fast DDS; returns the file set, or None.

    With Fast DDS's built-in discovery a node started after another is often found only at the
    other's next periodic announcement, seconds later (docs/results/loop_speed.md). Left alone: an
    RMW other than Fast DDS, either profiles variable set (even empty), or a profiles file in the
    working directory, which Fast DDS loads by itself.
    """
    names = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")  # Fast DDS 2.x, 3.x
    rmw = environ.get("RMW_IMPLEMENTATION") or "rmw_fastrtps_cpp"  # empty or unset: Jazzy's default
    if (not rmw.startswith("rmw_fastrtps") or any(name in environ for name in names)
            or Path("DEFAULT_FASTRTPS_PROFILES.xml").exists() or Path("DEFAULT_FASTDDS_PROFILES.xml").exists()):
        return None
    profile = shipped_file("config", "fastdds_fast_discovery.xml")
    if not profile.is_file():
        return None
    environ.update(dict.fromkeys(names, str(profile)))
    return str(profile)


def warn_of_undeclared_overrides(node) -> None:
    """rclpy drops a ``-p name:=value`` (or params-file entry) for a parameter the node never
    declares, so a misspelt name would leave the default in force without a word: warn of each,
    with the node's own names (a warning, not a refusal: a params file's ``/**`` section is
    meant for several nodes at once)."""
    # rclpy keeps the overrides and the declared parameters only in these attributes.
    undeclared = sorted(set(node._parameter_overrides) - set(node._parameters))
    for name in undeclared:
        node.get_logger().warning(f"ignoring -p {name}: not a parameter of this node (its parameters: "
                                  f"{', '.join(sorted(node._parameters))})")


def run_node(make_node, args=None, finished=lambda node: False, startup_errors=()) -> None:
    """A node's ``main``: spin until Ctrl-C or SIGTERM, an external shutdown or ``finished(node)``.

    Both signals only set a flag, checked every 0.1 s: an exception raised at an arbitrary point
    could leave a lock held and hang the shutdown, and rclpy's own handler would shut the context
    down at once, so that the node's last log lines could not reach /rosout ("Failed to publish
    log message to rosout"). The node is destroyed, then the context shut down, however the loop
    ends. Arguments rcl cannot parse, or a parameter the node refuses while it is made
    (``ValueError``, rclpy's parameter errors, or one of ``startup_errors``), are a user's
    mistake: one fatal line, exit status 1. Fast DDS gets the fast-discovery profile unless the
    user configured it (``use_fast_discovery_profile``).
    """
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    executor, node = None, None
    try:
        try:
            use_fast_discovery_profile(os.environ)  # Fast DDS reads it as it makes the first participant
            rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
            executor = SingleThreadedExecutor()
            node = make_node()
            warn_of_undeclared_overrides(node)
        except (RCLError, ValueError, ParameterException, *startup_errors) as e:
            # Under the name it was run by: sim_node for `ros2 run` and for `python -m sim_bridge.sim_node`.
            rclpy.logging.get_logger(Path(sys.argv[0]).stem).fatal(f"cannot start: {e}")
            raise SystemExit(1) from None
        executor.add_node(node)
        while rclpy.ok() and not stop.is_set() and not finished(node):
            executor.spin_once(timeout_sec=0.1)
    except ExternalShutdownException:
        pass
    finally:
        if executor is not None:
            executor.shutdown()  # before the node goes, so nothing waits on its entities
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for signum, handler in previous.items():
            signal.signal(signum, handler)
