"""ROS 2 node that records a run's topics to an MCAP file (what ``ros2 bag record -s mcap`` writes).

The loop's own topics it subscribes to at once, with the types and QoS the nodes use, so that
a recorder started before the sim sees the run from its first step; ``transition`` only once it
has matched a publisher of each topic in ``wait_for_publishers`` (the policy node's and the
sim's per-step topics), and half a second more for them to match it, so that a sim whose
``min_subscribers`` counts it starts only when every message of the loop reaches the recording.
Any other listed topic it subscribes to once a publisher appears, with the type the graph
reports and a QoS that matches every publisher (like rosbag2: reliable only if all are,
transient-local only if all are). Messages are taken serialized and written unchanged, each
with its publisher's sequence number (so a reader sees a lost message as a gap); each channel
carries the QoS its publishers offer. Stop it with Ctrl-C or SIGTERM: the file is then closed
with its summary, with every message received until then.
"""
from __future__ import annotations

import importlib
import time
from datetime import datetime
from functools import partial
from pathlib import Path

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy

from fastadapt_ros import ros_interface as ri
from fastadapt_ros.mcap_writer import RosMcapWriter
from fastadapt_ros.msg_definitions import full_definition

_ARRAY64, _STRING = "std_msgs/msg/Float64MultiArray", "std_msgs/msg/String"
# The loop's topics (as resolved in the root namespace): type and the QoS their nodes offer.
KNOWN_TOPICS = {
    "/transition": (_ARRAY64, ri.STREAM_QOS), "/action": (_ARRAY64, ri.STREAM_QOS),
    "/belief": ("std_msgs/msg/Float32MultiArray", ri.STREAM_QOS), "/surprise": (_ARRAY64, ri.STREAM_QOS),
    "/task": (_ARRAY64, ri.LATCHED_QOS), "/env_info": (_STRING, ri.LATCHED_QOS),
    "/policy_node/model": (_STRING, ri.LATCHED_QOS), "/clock": ("rosgraph_msgs/msg/Clock", ri.CLOCK_QOS),
    "/joint_states": ("sensor_msgs/msg/JointState", ri.STREAM_QOS),
    "/diagnostics": ("diagnostic_msgs/msg/DiagnosticArray", ri.DIAGNOSTICS_QOS),
}
# The per-step topics of the policy node and the sim: a message published before its publisher
# and the recorder have matched is lost (volatile), so the loop must not start before.
STEP_TOPICS = ["/action", "/belief", "/surprise", "/joint_states", "/clock"]
# How long after it has matched their publishers the recorder gives them to match it in turn.
MATCH_SETTLE_S = 0.5
# Deep enough that the recorder, a Python subscriber, keeps up with bursts of the loop.
RECORD_DEPTH = 1000
_INFINITE_NS = 0x7FFF_FFFF_FFFF_FFFF


def message_class(type_name: str):
    """The Python class of ``pkg/msg/Type``."""
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def _duration_yaml(nanoseconds: int) -> str:
    ns = _INFINITE_NS if nanoseconds <= 0 else nanoseconds  # rmw reports "unset" as 0 or infinite
    return f"\n    sec: {ns // 1_000_000_000}\n    nsec: {ns % 1_000_000_000}"


def qos_profiles_yaml(profiles: list[QoSProfile]) -> str:
    """Offered QoS profiles in rosbag2's (Jazzy) ``offered_qos_profiles`` YAML."""
    out = []
    for p in profiles:
        out.append(
            f"- history: {HistoryPolicy(p.history).name.lower()}\n"
            f"  depth: {p.depth}\n"
            f"  reliability: {ReliabilityPolicy(p.reliability).name.lower()}\n"
            f"  durability: {DurabilityPolicy(p.durability).name.lower()}\n"
            f"  deadline:{_duration_yaml(p.deadline.nanoseconds)}\n"
            f"  lifespan:{_duration_yaml(p.lifespan.nanoseconds)}\n"
            f"  liveliness: {LivelinessPolicy(p.liveliness).name.lower()}\n"
            f"  liveliness_lease_duration:{_duration_yaml(p.liveliness_lease_duration.nanoseconds)}\n"
            f"  avoid_ros_namespace_conventions: {str(p.avoid_ros_namespace_conventions).lower()}"
        )
    return "\n".join(out)


def subscription_qos(offered: list[QoSProfile]) -> QoSProfile:
    """A deep subscription that matches every one of the ``offered`` profiles."""
    reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=RECORD_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


class RecorderNode(Node):
    def __init__(self, **node_kwargs):
        super().__init__("recorder_node", **node_kwargs)
        output = self.declare_parameter(
            "output", "", ParameterDescriptor(
                description="MCAP file to write (must not exist); empty: fastadapt_<date-time>.mcap here",
                read_only=True),
        ).value or f"fastadapt_{datetime.now():%Y%m%d-%H%M%S}.mcap"
        topics = self.declare_parameter(
            "topics", list(KNOWN_TOPICS),
            ParameterDescriptor(description="topics to record (relative names resolve in this namespace)",
                                read_only=True),
        ).value
        wait_for = self.declare_parameter(
            "wait_for_publishers", STEP_TOPICS,
            ParameterDescriptor(description="subscribe to transition (which the sim's min_subscribers counts) only "
                                            "once a publisher of each of these recorded topics is matched; [] none",
                                read_only=True),
        ).value or []  # rclpy reads `:=[]` as unset
        self._wanted = [self.resolve_topic_name(t) for t in topics]
        self._transition = self.resolve_topic_name(ri.TRANSITION_TOPIC)
        self._wait_for = [t for t in map(self.resolve_topic_name, wait_for) if t in self._wanted]
        self._started_at = time.monotonic()
        self._matched_at: float | None = None  # since when every topic waited for has a matched publisher
        try:
            self.writer = RosMcapWriter(output)
        except FileExistsError:
            raise ValueError(f"{output} exists: a recording is never overwritten; give another output") from None
        try:  # an error while starting up still closes the file
            self._recorded = {}
            self._types: dict[str, str] = {}
            ri.steady_timer(self, 0.2, self._subscribe_to_new_topics)  # topics appear in wall time, sim paused or not
            self._subscribe_to_new_topics()
            held = (f"; {self._transition} once {', '.join(self._wait_for)} have publishers"
                    if self._transition in self._wanted and self._wait_for else "")
            self.get_logger().info(f"recording {', '.join(self._wanted)} to {Path(output).resolve()}{held}")
        except BaseException:
            self.writer.close()
            raise

    @property
    def subscribed(self) -> list[str]:
        return list(self._recorded)

    def _ready_for_transition(self) -> bool:
        """Whether a publisher of each topic of wait_for_publishers is matched, so that the sim may count it.

        This side matching a publisher does not mean that the publisher has matched this side yet
        (each participant processes the other's announcements when it gets to them; on a loaded
        machine tens of ms apart): what it publishes before then is lost. Hence MATCH_SETTLE_S more.
        """
        if not self._wait_for:
            return True
        now = time.monotonic()
        unmatched = [t for t in self._wait_for
                     if t not in self._recorded or (self._recorded[t] and not self._recorded[t].get_publisher_count())]
        if unmatched:
            self._matched_at = None
            if now - self._started_at > 10.0:
                self.get_logger().warn(f"not recording {self._transition} yet: no publisher of {', '.join(unmatched)} "
                                       "(parameter wait_for_publishers)", throttle_duration_sec=10.0)
            return False
        self._matched_at = self._matched_at or now
        if now - self._matched_at < MATCH_SETTLE_S:
            return False
        self.get_logger().info(f"publishers of {', '.join(self._wait_for)} matched: recording {self._transition}")
        return True

    def _subscribe_to_new_topics(self) -> None:
        for topic in self._wanted:
            if topic in self._recorded or (topic == self._transition and not self._ready_for_transition()):
                continue
            if topic in KNOWN_TOPICS:
                type_name, offered = KNOWN_TOPICS[topic][0], [KNOWN_TOPICS[topic][1]]
            else:
                publishers = self.get_publishers_info_by_topic(topic)
                if not publishers:
                    continue
                type_name = publishers[0].topic_type
                if any(p.topic_type != type_name for p in publishers):
                    self.get_logger().error(f"{topic} has publishers of several types; recording {type_name} only")
                offered = [p.qos_profile for p in publishers if p.topic_type == type_name]
            try:
                msg_type = message_class(type_name)
                full_definition(type_name)  # the schema must be writable before anything is taken
            except (ImportError, AttributeError, ValueError, LookupError) as e:
                self.get_logger().error(f"cannot record {topic} ({type_name}): {e}")
                self._recorded[topic] = None  # do not retry every poll
                continue
            self._types[topic] = type_name
            self._recorded[topic] = self.create_subscription(
                msg_type, topic, partial(self._write, topic), subscription_qos(offered), raw=True)

    def _write(self, topic: str, data: bytes, info) -> None:
        if topic not in self.writer.message_counts:
            self._add_channel(topic)
        received = info.get("received_timestamp") or time.time_ns()
        self.writer.write(topic, data, received, info.get("source_timestamp") or received,
                          info.get("publication_sequence_number"))  # None where the rmw does not tell

    def _add_channel(self, topic: str) -> None:
        """Declare the channel at its first message, with the QoS its publishers offer now."""
        type_name = self._types[topic]
        publishers = [p for p in self.get_publishers_info_by_topic(topic) if p.topic_type == type_name]
        offered = [p.qos_profile for p in publishers] or [KNOWN_TOPICS.get(topic, (None, QoSProfile(depth=10)))[1]]
        metadata = {"offered_qos_profiles": qos_profiles_yaml(offered)}
        if publishers:
            metadata["topic_type_hash"] = str(publishers[0].topic_type_hash)
        self.writer.add_channel(topic, type_name, metadata)

    def destroy_node(self):
        # What arrived after the last spin (the loop's last belief, a Ctrl-C mid-run) is written too.
        for topic, sub in self._recorded.items():
            while sub is not None and (taken := sub.handle.take_message(sub.msg_type, sub.raw)) is not None:
                self._write(topic, *taken)
        self.writer.close()
        counts = ", ".join(f"{t} {n}" for t, n in self.writer.message_counts.items())
        self.get_logger().info(f"wrote {sum(self.writer.message_counts.values())} messages to "
                               f"{self.writer.path} ({counts})")
        return super().destroy_node()


def main(args=None) -> None:
    ri.run_node(RecorderNode, args)


if __name__ == "__main__":
    main()
