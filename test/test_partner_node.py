"""The other agent as a node of its own: sim, partner and policy nodes in lockstep over DDS."""
from __future__ import annotations

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from fastadapt_ros import ros_interface as ri
from fastadapt_ros.package_files import shipped_file
from fastadapt_ros.policy_node import PolicyNode
from fastadapt_ros.wire_format import (
    Transition, array_label, decode_transition, obs_names_from_label, step_label, transition_label,
)
from ros_harness import wait_for
from sim_bridge.game_of_chicken import ROUNDS, STRAIGHT, SWERVE, tit_for_tat
from sim_bridge.partner_node import PartnerNode
from sim_bridge.sim_node import SimNode

MELIBA = shipped_file("checkpoints", "GameOfChicken-meliba.safetensors")


def chicken_sim(ros, task: int):
    return ros.start(SimNode, parameter_overrides=[
        Parameter("env", value="GameOfChicken"), Parameter("partner", value=True),
        Parameter("task", value=[float(task)]), Parameter("max_episodes", value=1)])


def test_the_partner_node_plays_the_other_driver_and_the_agent_adapts_to_it(ros):
    # The sim's own T4T-3 stays out of it: the partner node, playing T4T-1, makes the other's moves.
    policy = ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=str(MELIBA))])
    sim = chicken_sim(ros, task=3)
    wait_for(lambda: policy.transitions_processed >= 1, 20, "the policy node's first answer")
    resends = sim.resends
    wait_for(lambda: sim.resends >= resends + 2, 10, "the sim re-sending the partner's view while it waits")
    assert sim.actions_applied == 0  # no partner yet: the sim waits with the step pending
    partner = ros.start(PartnerNode, parameter_overrides=[Parameter("strategy", value="t4t-1")])
    wait_for(sim.finished.is_set, 60, "a game against the partner node")
    history = sim.env._history
    assert len(history) == ROUNDS and sim.partner_moves_rejected == 0
    run = 0
    for agent_move, other_move in history:  # every move T4T-1's, paired with the agent's of its round
        assert other_move == tit_for_tat(1, run)
        run = run + 1 if agent_move == SWERVE else 0
    assert sim.episode_returns == [49.0]  # the Bayes-optimal play against T4T-1
    assert partner.moves_sent >= ROUNDS + 1


class CountingSim(SimNode):
    """A sim node that counts its waiting loop's ticks."""

    def __init__(self, **kwargs):
        self.ticks = 0
        super().__init__(**kwargs)

    def _while_waiting(self) -> None:
        self.ticks += 1
        super()._while_waiting()


def test_min_subscribers_holds_the_first_step_for_the_partner_node_too(ros):
    ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=str(MELIBA))])
    sim = ros.start(CountingSim, parameter_overrides=[
        Parameter("env", value="GameOfChicken"), Parameter("partner", value=True),
        Parameter("task", value=[1.0]), Parameter("max_episodes", value=1), Parameter("min_subscribers", value=1)])
    wait_for(lambda: sim._transition_pub.get_subscription_count() == 1, 20, "the policy node matched")
    ticks = sim.ticks
    wait_for(lambda: sim.ticks >= ticks + 5, 10, "the sim's waiting loop")
    assert sim.steps_published == 0  # the agent listens, the partner not yet: the first step is held
    ros.start(PartnerNode, parameter_overrides=[Parameter("strategy", value="t4t-1")])
    wait_for(sim.finished.is_set, 60, "a game once the partner node listens")
    assert len(sim.env._history) == ROUNDS


class ScriptedPartner(Node):
    """Answers each partner transition with junk and strays first, then straight, for its step."""

    def __init__(self, **kwargs):
        super().__init__("scripted_partner", **kwargs)
        self.pub = self.create_publisher(Float64MultiArray, ri.PARTNER_ACTION_TOPIC, ri.STREAM_QOS)
        self.create_subscription(Float64MultiArray, ri.PARTNER_TRANSITION_TOPIC, self._on_transition, ri.STREAM_QOS)
        self.answered: set[int] = set()

    def _send(self, values, label):
        self.pub.publish(ri.labelled_array(Float64MultiArray, values, label))

    def _on_transition(self, msg):
        if self.pub.get_subscription_count() == 0:  # the sim cannot hear it yet: wait for the re-send
            return
        label = array_label(msg)
        tr = decode_transition(msg.data, len(obs_names_from_label(label)))
        if tr.step in self.answered:
            self._send([float(STRAIGHT)], step_label(tr.step, tr.stream))
            return
        self.answered.add(tr.step)
        for junk in ([1.0, 0.0], [5.0], [float("nan")], [0.5]):  # refused: not one of the two moves
            self._send(junk, step_label(tr.step, tr.stream))
        if tr.step > 0:
            self._send([float(SWERVE)], step_label(tr.step - 1, tr.stream))  # late: for the step before
        self._send([float(SWERVE)], step_label(tr.step, tr.stream + 1))  # another sim's
        self._send([float(STRAIGHT)], step_label(tr.step, tr.stream))


def test_lockstep_pairs_each_move_with_its_own_step_and_counts_refused_ones(ros):
    ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=str(MELIBA))])
    scripted = ros.start(ScriptedPartner)
    sim = chicken_sim(ros, task=1)
    wait_for(sim.finished.is_set, 60, "a game against the scripted partner")
    assert [other for _, other in sim.env._history] == [STRAIGHT] * ROUNDS  # never a stray swerve
    assert sim.partner_moves_rejected == 4 * len(scripted.answered)
    # The partner's strays are counted as its own, apart from the agent's answers.
    assert sim.partner_other_stream_moves >= len(scripted.answered) and sim.other_stream_actions == 0
    assert sim.partner_stale_moves >= len(scripted.answered) - 1 and sim.actions_rejected == 0


def test_a_sim_without_another_agent_refuses_a_partner(ros):
    with pytest.raises(ValueError, match="partner: Gridworld has no other agent"):
        ros.start(SimNode, parameter_overrides=[Parameter("env", value="Gridworld"), Parameter("partner", value=True)])


def test_a_trained_policy_node_can_be_the_partner_remapped_onto_the_partner_topics(ros):
    remap = ["--ros-args", "-r", f"{ri.TRANSITION_TOPIC}:={ri.PARTNER_TRANSITION_TOPIC}",
             "-r", f"{ri.ACTION_TOPIC}:={ri.PARTNER_ACTION_TOPIC}", "-r", f"{ri.BELIEF_TOPIC}:=partner/belief",
             "-r", "__node:=partner_policy"]
    checkpoint = [Parameter("checkpoint", value=str(MELIBA))]
    agent = ros.start(PolicyNode, parameter_overrides=checkpoint)
    partner = ros.start(PolicyNode, parameter_overrides=checkpoint, cli_args=remap)
    sim = chicken_sim(ros, task=2)
    wait_for(sim.finished.is_set, 60, "a game between two MeLIBA agents")
    assert len(sim.env._history) == ROUNDS
    assert agent.transitions_processed == partner.transitions_processed == ROUNDS + 1
    # Each played from its own side: the partner's first move answers the same empty history.
    first_agent_move, first_partner_move = sim.env._history[0]
    assert first_agent_move == first_partner_move


class Sender(Node):
    def __init__(self, **kwargs):
        super().__init__("sender", **kwargs)
        self.pub = self.create_publisher(Float64MultiArray, ri.PARTNER_TRANSITION_TOPIC, ri.STREAM_QOS)
        self.moves = []
        self.create_subscription(Float64MultiArray, ri.PARTNER_ACTION_TOPIC, self.moves.append, ri.STREAM_QOS)


def test_the_partner_node_refuses_malformed_transitions_and_counts_them(ros):
    partner = ros.start(PartnerNode, parameter_overrides=[Parameter("strategy", value="t4t-2")])
    sender = ros.start(Sender)
    wait_for(lambda: sender.pub.get_subscription_count() == 1 and partner._move_pub.get_subscription_count() == 1,
             20, "sender matched to partner_node")
    names = ("agent_swerved", "agent_straight", "other_swerved", "other_straight", "rounds_played")
    good = ri.transition_msg(Transition(0, 0, 0, 0, 0.0, False, False, True, True, np.zeros(5), 7),
                             transition_label(names))
    sender.pub.publish(ri.labelled_array(Float64MultiArray, list(good.data)[:-1], array_label(good)))  # short
    sender.pub.publish(ri.labelled_array(Float64MultiArray, list(good.data), transition_label(("x",) * 5)))
    sender.pub.publish(ri.labelled_array(Float64MultiArray, list(good.data), "no,header"))
    sender.pub.publish(good)
    wait_for(lambda: len(sender.moves) == 1, 10, "the partner's one move")
    assert partner.transitions_rejected == 3 and partner.moves_sent == 1
    assert list(sender.moves[0].data) == [float(STRAIGHT)] and array_label(sender.moves[0]) == step_label(0, 7)


class TransitionCapture(Node):
    """Every step's (reward, observation) the sim sends the agent, by step (a re-send overwrites it alike)."""

    def __init__(self, obs_size: int, **kwargs):
        super().__init__("transition_capture", **kwargs)
        self.seen: dict[int, tuple] = {}
        self.create_subscription(Float64MultiArray, ri.TRANSITION_TOPIC, lambda msg: self._keep(msg, obs_size),
                                 ri.STREAM_QOS)

    def _keep(self, msg, obs_size):
        tr = decode_transition(msg.data, obs_size)
        self.seen[tr.step] = (tr.reward, tuple(tr.obs))


def test_a_treasure_hunt_partner_node_plays_the_game_its_built_in_twin_plays(ros, tmp_path):
    from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
    from sim_bridge.registry import make_env
    from sim_bridge.treasure_hunt import HORIZON, PARTNER_TYPES

    kind = "alternating"  # the partner with the most memory: which colour it banked last
    checkpoint = make_untrained_checkpoint("TreasureHunt", tmp_path / "agent.safetensors", seed=2)
    obs_size = make_env("TreasureHunt").observation_spec.size
    games = []
    for sim_partner, node_partner in ((kind, None), (PARTNER_TYPES[0], kind)):  # built in, then the node's
        policy = ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=str(checkpoint))])
        capture = ros.start(TransitionCapture, obs_size=obs_size)
        partner = None if node_partner is None else ros.start(
            PartnerNode, parameter_overrides=[Parameter("env", value="TreasureHunt"),
                                              Parameter("strategy", value=node_partner)])
        sim = ros.start(SimNode, parameter_overrides=[
            Parameter("env", value="TreasureHunt"), Parameter("partner", value=partner is not None),
            Parameter("task", value=[float(PARTNER_TYPES.index(sim_partner))]), Parameter("seed", value=5),
            Parameter("max_episodes", value=1), Parameter("min_subscribers", value=2)])
        wait_for(sim.finished.is_set, 60, f"a Treasure Hunt game against {node_partner or sim_partner}")
        assert sim.partner_moves_rejected == 0 and sim.actions_rejected == 0
        wait_for(lambda: len(capture.seen) == HORIZON + 1, 10, "every transition captured")
        games.append((sim.episode_returns, [capture.seen[step] for step in sorted(capture.seen)]))
        for node in (sim, partner, capture, policy):
            if node is not None:
                ros.stop(node)
    (built_in_returns, built_in), (node_returns, node_game) = games
    assert node_game == built_in and node_returns == built_in_returns
    # The partner moved and the game is not a standstill: the comparison saw its moves.
    assert len({obs for _, obs in built_in}) > HORIZON // 2
