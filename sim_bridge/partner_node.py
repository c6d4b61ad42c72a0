"""ROS 2 node that plays the other agent of a multi-agent task distribution beside the sim node.

    ros2 run fastadapt_ros partner_node --ros-args -p env:=GameOfChicken -p strategy:=t4t-2
    ros2 run fastadapt_ros sim_node --ros-args -p env:=GameOfChicken -p partner:=true

It answers every ``partner/transition`` (the sim's step from the other agent's side) with its
move on ``partner/action``, labelled with the step and stream it answers, as a policy node
answers ``transition``; a step sent again gets the same move. Its strategies are those of
``sim_bridge.partners``; a trained agent can play the partner instead, as a policy node remapped
onto the two partner topics.
"""
from __future__ import annotations

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from fastadapt_ros import ros_interface as ri
from fastadapt_ros.wire_format import WireFormatError, array_label, decode_transition, obs_names_from_label, step_label
from sim_bridge.partners import STRATEGIES, PartnerFollower, make_partner
from sim_bridge.registry import make_env


class PartnerNode(Node):
    def __init__(self, **node_kwargs):
        super().__init__("partner_node", **node_kwargs)
        env_id = self.declare_parameter(
            "env", "GameOfChicken",
            ri.described(f"the multi-agent task distribution the sim runs: {', '.join(STRATEGIES)}", read_only=True),
        ).value
        strategy = self.declare_parameter(
            "strategy", "t4t-1",
            ri.described("how the partner plays: " + "; ".join(f"{env}: {', '.join(names)}"
                                                              for env, names in STRATEGIES.items()), read_only=True),
        ).value
        self.follower = PartnerFollower(make_partner(env_id, strategy))
        self._obs_names = make_env(env_id).observation_spec.names
        self.moves_sent = 0
        self.transitions_rejected = 0
        self._move_pub = self.create_publisher(Float64MultiArray, ri.PARTNER_ACTION_TOPIC, ri.STREAM_QOS)
        self.create_subscription(Float64MultiArray, ri.PARTNER_TRANSITION_TOPIC, self._on_transition, ri.STREAM_QOS)
        self.get_logger().info(f"playing {strategy} in {env_id}: answering "
                               f"'{self.resolve_topic_name(ri.PARTNER_TRANSITION_TOPIC)}' on "
                               f"'{self.resolve_topic_name(ri.PARTNER_ACTION_TOPIC)}'")

    def _on_transition(self, msg: Float64MultiArray) -> None:
        try:
            names = obs_names_from_label(array_label(msg))
            if names != self._obs_names:
                raise WireFormatError(f"its observations are {list(names)}, not this env's")
            tr = decode_transition(msg.data, len(self._obs_names))
        except WireFormatError as error:
            self.transitions_rejected += 1
            self.get_logger().warn(f"ignoring a partner transition: {error}", throttle_duration_sec=5.0)
            return
        try:
            move = self.follower.answer(tr)
        except ValueError as error:
            self.transitions_rejected += 1
            self.get_logger().warn(f"not answering: {error}", throttle_duration_sec=5.0)
            return
        self._move_pub.publish(ri.labelled_array(Float64MultiArray, [float(move)], step_label(tr.step, tr.stream)))
        self.moves_sent += 1


def main(args=None) -> None:
    ri.run_node(PartnerNode, args)


if __name__ == "__main__":
    main()
