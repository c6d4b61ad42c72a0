"""Recording a live run to MCAP, reading it back, replaying it offline and reporting on it."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.parameter import Parameter
from std_msgs.msg import String

from fastadapt_ros.checkpoint import load_checkpoint
from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
from fastadapt_ros.online_agent import OnlineAgent
from fastadapt_ros.policy_node import PolicyNode, default_checkpoint
from fastadapt_ros.recorder_node import KNOWN_TOPICS, RecorderNode
from fastadapt_ros import recording_report, replay
from fastadapt_ros.recording import Recording, RecordingError
import conftest
from probe import Probe
from ros_harness import RosHarness, wait_for
from sim_bridge.sim_node import SimNode

ENV = "HalfCheetahDir"


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    """One recorded run of the shipped agent (two episodes), shared by the tests below."""
    ros = RosHarness(1 + next(conftest._domains) % 100)
    path = tmp_path_factory.mktemp("recording") / "run.mcap"
    try:
        recorder = ros.start(RecorderNode, parameter_overrides=[
            Parameter("output", value=str(path)), Parameter("topics", value=[*KNOWN_TOPICS, "operator_note"])])
        probe = ros.start(Probe)
        note_pub = probe.create_publisher(String, "operator_note", 10)
        policy = ros.start(PolicyNode)
        wait_for(lambda: all(p.get_subscription_count() == 2 for p in (
            policy.action_pub, policy.belief_pub, policy.surprise_pub)), 20, "the recorder on the policy's topics")
        sim = ros.start(SimNode, parameter_overrides=[Parameter("env", value=ENV), Parameter("max_episodes", value=2),
                                                      Parameter("min_subscribers", value=3)])
        wait_for(sim.finished.is_set, 60, "two episodes")
        wait_for(lambda: "/operator_note" in recorder.subscribed, 10, "the recorder to find a new topic")
        note_pub.publish(String(data="cheetah looked fine"))
        wait_for(lambda: recorder.writer.message_counts.get("/operator_note", 0) >= 1
                 and recorder.writer.message_counts.get("/belief", 0) == sim.steps_published, 20,
                 "the recorder to catch up")
        steps, returns = sim.steps_published, list(sim.episode_returns)
        ros.stop(recorder)  # closes the file with its summary
    finally:
        ros.shutdown()
    return path, steps, returns


def test_the_file_is_a_ros2_mcap_whose_every_message_decodes(recorded_run):
    path, steps, _ = recorded_run
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        schemas, channels = summary.schemas, summary.channels
        assert {s.encoding for s in schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in channels.values()} == {"cdr"}
        by_name = {s.name: s.data.decode() for s in schemas.values()}
        assert "MSG: std_msgs/msg/MultiArrayLayout" in by_name["std_msgs/msg/Float64MultiArray"]
        assert "MSG: builtin_interfaces/msg/Time" in by_name["sensor_msgs/msg/JointState"]
        for channel in channels.values():
            (profile, *_) = yaml.safe_load(channel.metadata["offered_qos_profiles"])
            assert profile["reliability"] in ("reliable", "best_effort") and "durability" in profile
        latched = yaml.safe_load(next(c for c in channels.values() if c.topic == "/env_info")
                                 .metadata["offered_qos_profiles"])
        assert latched[0]["durability"] == "transient_local"
        counts: dict[int, int] = {}
        for _, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.id] = counts.get(channel.id, 0) + 1
            assert decoded is not None
        assert summary.statistics.message_count == sum(counts.values())
        assert dict(summary.statistics.channel_message_counts) == counts
    topics = {c.topic for c in channels.values()}
    assert topics == {*KNOWN_TOPICS, "/operator_note"}

    rec = Recording.load(path)
    assert [tr.step for _, tr in rec.transitions] == list(range(steps))
    assert sorted(rec.actions) == sorted(rec.beliefs) == list(range(steps))
    assert rec.models[0]["checkpoint"] == default_checkpoint() and rec.env_info["env_id"] == ENV


def test_every_message_carries_its_publishers_sequence_number(recorded_run):
    path, steps, _ = recorded_run
    sequences: dict[str, list[int]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            sequences.setdefault(channel.topic, []).append(message.sequence)
    for topic, numbers in sequences.items():
        assert numbers[0] > 0 and all(a < b for a, b in zip(numbers, numbers[1:])), topic
    # Recorded from the publishers' first message on, none lost (the fixture waits for every belief).
    # A step the sim re-sent (its action late) is answered with a second action but no new belief.
    assert sequences["/belief"] == list(range(1, steps + 1))
    assert sequences["/action"] == list(range(1, len(sequences["/action"]) + 1)) and len(sequences["/action"]) >= steps
    assert sequences["/transition"] == list(range(1, len(sequences["/transition"]) + 1))
    assert Recording.load(path).new_publishers == {}


def test_replay_reproduces_the_recorded_beliefs_and_actions_and_returns(recorded_run, capsys):
    path, steps, returns = recorded_run
    rec = Recording.load(path)
    assert [round(e.ret, 6) for e in rec.episodes()] == [round(r, 6) for r in returns]
    agent, _ = load_checkpoint(default_checkpoint())
    result = replay.replay(rec, OnlineAgent(agent))
    assert result.steps == list(range(steps)) and result.compared_beliefs == steps and result.missing_actions == 0
    assert result.belief_error <= 1e-6 and result.action_error <= 1e-6
    replay.main([str(path)])
    assert "reproduced: the recorded beliefs and actions" in capsys.readouterr().out


def test_another_checkpoint_on_the_recording_and_the_report(recorded_run, tmp_path, capsys):
    path, steps, returns = recorded_run
    other = make_untrained_checkpoint(ENV, tmp_path / "untrained.safetensors", 5)
    replay.main([str(path), "--checkpoint", str(other), "--plot", str(tmp_path / "other.png")])
    out = capsys.readouterr().out
    assert "the recorded checkpoint" not in out and "reproduced" not in out
    belief_error = float(out.split("belief: ")[1].split("recorded| ")[1].split()[0])
    assert belief_error > 0.1  # another encoder, another belief on the same behaviour
    assert (tmp_path / "other.png").stat().st_size > 10_000

    recording_report.main([str(path), "--plot", str(tmp_path / "report.png")])
    out = capsys.readouterr().out
    assert f"{returns[0]:.2f}" in out and f"{returns[1]:.2f}" in out
    assert (tmp_path / "report.png").stat().st_size > 10_000


def test_a_killed_recorder_leaves_what_it_wrote_readable(tmp_path):
    """The recorder process dies without closing the file: every finished chunk still reads back."""
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import os
        from rclpy.serialization import serialize_message
        from fastadapt_ros import ros_interface as ri
        from fastadapt_ros.mcap_writer import RosMcapWriter
        from fastadapt_ros.wire_format import Transition, transition_label
        import numpy as np
        writer = RosMcapWriter({str(path)!r})
        writer.add_channel("/transition", "std_msgs/msg/Float64MultiArray", {{"offered_qos_profiles": ""}})
        label = transition_label([f"o{{i}}" for i in range(20)])
        rng = np.random.default_rng(0)
        for step in range(5000):
            tr = Transition(step, 0, 0, step, 0.1, False, False, step == 0, step == 0, rng.normal(size=20))
            writer.write("/transition", serialize_message(ri.transition_msg(tr, label)), step, step)
        os._exit(0)  # as if killed: no close, no summary
    """)
    subprocess.run([sys.executable, "-c", script], check=True, env={**os.environ, "PYTHONPATH": str(conftest.ROOT)})
    rec = Recording.load(path)
    steps = [tr.step for _, tr in rec.transitions]
    assert steps == list(range(len(steps))) and 1000 < len(steps) < 5000
    assert np.isfinite(rec.transitions[-1][1].obs).all()


GRIDWORLD = str(conftest.ROOT / "checkpoints" / "Gridworld-varibad.safetensors")


def test_a_recorder_started_after_the_policy_node_records_every_step_from_step_0(ros, tmp_path):
    """The sim (min_subscribers 2) waits for the policy node and the recorder on transition, so the
    recorder holds off subscribing to it until it has matched the policy node's and the sim's
    publishers. Whether a fresh participant matches in time is a race of discovery, so the loop
    is started afresh three times."""
    for attempt in range(3):
        path = tmp_path / f"late-{attempt}.mcap"
        policy = ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=GRIDWORLD)])
        sim = ros.start(SimNode, parameter_overrides=[Parameter("env", value="Gridworld"),
                                                      Parameter("max_episodes", value=4),
                                                      Parameter("min_subscribers", value=2)])
        wait_for(lambda: sim._transition_pub.get_subscription_count() == 1, 20, "the policy node on transition")
        recorder = ros.start(RecorderNode, parameter_overrides=[Parameter("output", value=str(path))])
        assert "/transition" not in recorder.subscribed  # it has matched nothing yet
        wait_for(sim.finished.is_set, 30, "four episodes")
        steps = sim.steps_published
        counts = recorder.writer.message_counts  # a surprise at every step but the four episode starts
        wait_for(lambda: counts.get("/action", 0) >= sim.actions_applied and counts.get("/belief", 0) >= steps
                 and counts.get("/surprise", 0) >= steps - len(sim.episode_returns), 10,
                 f"the recorder to have every action, belief and surprise (start {attempt})")
        for node in (recorder, policy, sim):
            ros.stop(node)
        rec = Recording.load(path)
        assert [tr.step for _, tr in rec.transitions] == list(range(steps))
        assert sorted(rec.actions) == sorted(rec.beliefs) == list(range(steps)), f"start {attempt}"
        assert rec.missing_steps() == {}


def test_a_recorder_refuses_to_overwrite_a_recording(ros, tmp_path):
    path = tmp_path / "earlier.mcap"
    path.write_bytes(b"an earlier recording")
    with pytest.raises(ValueError, match="earlier.mcap exists: a recording is never overwritten"):
        ros.start(RecorderNode, parameter_overrides=[Parameter("output", value=str(path))])
    assert path.read_bytes() == b"an earlier recording"


def _write_recording(path, transitions: set[int], answered: set[int], sequence=lambda topic, step: None) -> None:
    """A Gridworld recording of the ``transitions`` steps, with an action and a belief for the ``answered``;
    ``sequence(topic, step)`` is the publisher's number of the step's message (None: the writer's count)."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float32MultiArray, Float64MultiArray

    from fastadapt_ros import ros_interface as ri
    from fastadapt_ros.mcap_writer import RosMcapWriter
    from fastadapt_ros.wire_format import Transition, step_label, transition_label

    writer = RosMcapWriter(path)
    for topic, type_name in (("/transition", Float64MultiArray), ("/action", Float64MultiArray),
                             ("/belief", Float32MultiArray)):
        writer.add_channel(topic, f"std_msgs/msg/{type_name.__name__}", {"offered_qos_profiles": ""})
    label = transition_label(["x", "y"])
    for step in range(max(transitions) + 1):
        tr = Transition(step, 0, 0, step, -0.1, False, False, step == 0, step == 0, np.zeros(2))
        if step in transitions:
            writer.write("/transition", serialize_message(ri.transition_msg(tr, label)), step, step,
                         sequence("/transition", step))
        if step in answered:
            action = ri.labelled_array(Float64MultiArray, [1.0], step_label(step))
            writer.write("/action", serialize_message(action), step, step, sequence("/action", step))
            writer.write("/belief", serialize_message(ri.belief_msg(step, np.zeros(5), np.zeros(5))), step, step,
                         sequence("/belief", step))
    writer.close()


def test_the_report_says_which_steps_the_recording_lacks(tmp_path, capsys):
    path = tmp_path / "gaps.mcap"
    _write_recording(path, transitions=set(range(2, 20)), answered={*range(4, 12), *range(13, 20)})
    assert Recording.load(path).missing_steps() == {"transition": [0, 1], "action": [0, 1, 2, 3, 12],
                                                    "belief": [0, 1, 2, 3, 12]}
    with open(path, "rb") as f:
        numbered = [m.sequence for _, channel, m in make_reader(f).iter_messages() if channel.topic == "/transition"]
    assert numbered == list(range(1, 19))  # given no publisher's numbers, the writer counts from 1
    recording_report.main([str(path), "--plot", str(tmp_path / "gaps.png")])
    out = capsys.readouterr().out
    assert "warning: the recording lacks transition for 2 of the loop's 20 steps (0-1)" in out
    assert "warning: the recording lacks action for 5 of the loop's 20 steps (0-3, 12)" in out
    assert "warning: the recording lacks belief for 5 of the loop's 20 steps (0-3, 12)" in out


def test_the_report_flags_lost_messages_by_sequence_number_but_not_a_restarted_publisher(tmp_path, capsys):
    def published(topic, step):  # the sim numbers its transitions from 1; the policy node restarts after step 9
        return step + 1 if topic == "/transition" or step < 10 else step - 9

    path = tmp_path / "lost.mcap"
    _write_recording(path, transitions=set(range(20)) - {7, 8, 15}, answered=set(range(20)), sequence=published)
    rec = Recording.load(path)
    assert rec.sequence_gaps == {"/transition": [(7, 10), (15, 17)]}
    assert rec.new_publishers == {"/action": 1, "/belief": 1}
    recording_report.main([str(path), "--plot", str(tmp_path / "lost.png")])
    out = capsys.readouterr().out
    assert "warning: the recording lacks 3 message(s) of /transition in 2 sequence gap(s) (sequence 8-9, 16)" in out
    for topic in ("/action", "/belief"):
        assert f"of {topic} in" not in out
        assert f"note: {topic}'s sequence number fell back 1 time(s): a new publisher (a restarted node), not a gap" \
            in out


def test_messages_without_sequence_numbers_show_no_gap_nor_new_publisher(tmp_path):
    """MCAP's sequence is optional: messages another writer left unnumbered (0) are not read as gaps or restarts."""
    from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
    from mcap.writer import Writer
    from rclpy.serialization import serialize_message

    from fastadapt_ros import ros_interface as ri
    from fastadapt_ros.msg_definitions import full_definition
    from fastadapt_ros.wire_format import Transition, transition_label

    path = tmp_path / "unnumbered.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile=Profile.ROS2)
        type_name = "std_msgs/msg/Float64MultiArray"
        schema = writer.register_schema(type_name, SchemaEncoding.ROS2, full_definition(type_name).encode())
        channel = writer.register_channel("/transition", MessageEncoding.CDR, schema)
        for step in range(5):
            tr = Transition(step, 0, 0, step, -0.1, False, False, step == 0, step == 0, np.zeros(2))
            writer.add_message(channel, step, serialize_message(ri.transition_msg(tr, transition_label(["x", "y"]))),
                               step, sequence=0)
        writer.finish()
    rec = Recording.load(path)
    assert len(rec.transitions) == 5 and rec.sequence_gaps == {} and rec.new_publishers == {}


def test_the_recorder_node_is_named_like_its_executable(ros, tmp_path):
    from rclpy.node import Node

    ros.start(RecorderNode, parameter_overrides=[Parameter("output", value=str(tmp_path / "named.mcap"))])
    observer = ros.start(Node, node_name="observer")
    wait_for(lambda: ("recorder_node", "/") in observer.get_node_names_and_namespaces(), 20,
             "a node /recorder_node in the graph")


@pytest.mark.parametrize("tool", [replay, recording_report])
@pytest.mark.parametrize("content, problem", [(None, "no such recording"), (b"", "not an MCAP file"),
                                              (b"step,reward\n0,1.0\n", "not an MCAP file")])
def test_replay_and_report_refuse_a_file_that_is_not_a_recording_in_one_line(tmp_path, tool, content, problem):
    path = tmp_path / "run.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(SystemExit) as exit_info:
        tool.main([str(path)])
    assert exit_info.value.code == f"error: {path}: {problem}"  # printed on stderr, exit status 1


@pytest.mark.parametrize("module", ["fastadapt_ros.replay", "fastadapt_ros.recording_report"])
def test_replay_and_report_run_with_python_m_and_their_usage_says_so(module, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(conftest.ROOT)}
    help_text = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, env=env,
                               check=True).stdout
    assert help_text.startswith(f"usage: python -m {module} [-h]") and "RUN.mcap" in help_text
    missing = subprocess.run([sys.executable, "-m", module, str(tmp_path / "none.mcap")], capture_output=True,
                             text=True, env=env)
    assert missing.returncode == 1 and missing.stderr == f"error: {tmp_path / 'none.mcap'}: no such recording\n"


def test_a_stopped_recorder_writes_what_arrived_after_its_last_spin(ros, tmp_path):
    """Messages in the recorder's queue when it stops (the loop's last step's belief) go into the file."""
    from rclpy.duration import Duration
    from rclpy.node import Node
    from std_msgs.msg import Float32MultiArray

    from fastadapt_ros import ros_interface as ri

    recorder = ros.start(RecorderNode, parameter_overrides=[Parameter("output", value=str(tmp_path / "last.mcap"))])
    belief_pub = ros.start(Node, node_name="agent").create_publisher(Float32MultiArray, ri.BELIEF_TOPIC, ri.STREAM_QOS)
    wait_for(lambda: belief_pub.get_subscription_count() == 1, 20, "the recorder on belief")
    ros.stop_spinning(recorder)
    for step in range(5):
        belief_pub.publish(ri.belief_msg(step, np.zeros(5), np.zeros(5)))
    assert belief_pub.wait_for_all_acked(Duration(seconds=10))  # in the recorder's queue, not yet taken
    ros.stop(recorder)
    assert recorder.writer.message_counts["/belief"] == 5


def test_a_recording_keeps_its_run_and_leaves_out_strays_and_a_restarted_sim(tmp_path, capsys):
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray

    from fastadapt_ros import ros_interface as ri
    from fastadapt_ros.mcap_writer import RosMcapWriter
    from fastadapt_ros.wire_format import Transition, step_label, transition_label

    path, label = tmp_path / "two_runs.mcap", transition_label(["x", "y"])
    writer = RosMcapWriter(path)
    for topic in ("/transition", "/action"):
        writer.add_channel(topic, "std_msgs/msg/Float64MultiArray", {"offered_qos_profiles": ""})
    clock = iter(range(1000))

    def run(stream, steps, action):
        for step in steps:
            t = next(clock)
            tr = Transition(step, 0, 0, step % 10, -0.1, False, False, step == 0, step == 0, np.zeros(2), stream)
            writer.write("/transition", serialize_message(ri.transition_msg(tr, label)), t, t)
            answer = ri.labelled_array(Float64MultiArray, [action], step_label(step, stream))
            writer.write("/action", serialize_message(answer), t, t)

    run(44, [5], 4.0)  # a stray before the run starts: it is not the run
    run(11, range(6), 1.0)
    run(22, [10**9], 2.0)  # a stray of another stream
    run(11, [2], 1.0)  # a stray under the recorded stream's id, out of order
    run(11, range(6, 10), 1.0)
    run(33, range(5), 3.0)  # the sim restarted: a new stream from step 0
    writer.close()
    rec = Recording.load(path)
    assert rec.stream == 11 and [tr.step for _, tr in rec.transitions] == list(range(10))
    assert rec.left_out == 8 and all(a.tolist() == [1.0] for a in rec.actions.values()) and len(rec.actions) == 10
    recording_report.main([str(path), "--plot", str(tmp_path / "two_runs.png")])
    assert "note: 8 transition(s) left out" in capsys.readouterr().out


def test_a_recording_in_an_older_transition_layout_is_refused_with_the_reason(tmp_path):
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray

    from fastadapt_ros import ros_interface as ri
    from fastadapt_ros.mcap_writer import RosMcapWriter

    path = tmp_path / "old.mcap"
    writer = RosMcapWriter(path)
    writer.add_channel("/transition", "std_msgs/msg/Float64MultiArray", {"offered_qos_profiles": ""})
    old_label = "step,task,episode,t,reward,terminated,truncated,episode_start,new_task,x,y"  # no stream
    for step in range(3):
        msg = ri.labelled_array(Float64MultiArray, [step, 0, 0, step, 0.0, 0, 0, step == 0, step == 0, 0, 0], old_label)
        writer.write("/transition", serialize_message(msg), step, step)
    writer.close()
    with pytest.raises(RecordingError, match="none of its 3 transitions is in this build's layout: transition label "
                                             "does not start with stream,step"):
        Recording.load(path)
