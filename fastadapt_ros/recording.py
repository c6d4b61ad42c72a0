"""A recorded run read back from MCAP: transitions, actions, beliefs, surprise, env and model.

Messages are decoded with the schemas stored in the file (``mcap_ros2``), so reading needs
no ROS installation. A file whose recorder was killed (no summary) is read as far as it goes.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import MCAP0_MAGIC
from mcap_ros2.decoder import DecoderFactory

from fastadapt_ros.wire_format import (
    Transition, WireFormatError, answered, array_label, decode_transition, is_context_message, obs_names_from_label,
)


class RecordingError(ValueError):
    pass


def recording_parser(module: str, doc: str) -> argparse.ArgumentParser:
    """The argument parser of a tool that reads a recording. Its usage names the tool as it was run:
    ``replay`` installed (``ros2 run fastadapt_ros replay``), ``python -m fastadapt_ros.replay`` from source."""
    prog = f"python -m {module}" if sys.argv[0].endswith(".py") else None
    parser = argparse.ArgumentParser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("recording", type=Path, help="an MCAP file written by recorder_node")
    return parser


@dataclass
class Episode:
    task: int
    episode: int
    steps: int
    ret: float
    complete: bool  # it ended (terminated or truncated) within the recording


@dataclass
class Recording:
    path: Path
    label: str = ""  # the transition stream's element names
    stream: int | None = None  # the run recorded: the id of the stream with the most transitions
    transitions: list[tuple[np.ndarray, Transition]] = field(default_factory=list)  # in order, no re-sends
    # Transitions left out: other streams' (a restarted or second sim, a stray publisher), and
    # the run's own that are malformed or not after its last step (a stray message).
    left_out: int = 0
    actions: dict[int, np.ndarray] = field(default_factory=dict)
    beliefs: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    contexts: dict[int, np.ndarray] = field(default_factory=dict)  # a CAVIA or MAML agent's, on ``belief``
    surprises: dict[int, np.ndarray] = field(default_factory=dict)
    env_info: dict | None = None
    models: list[dict] = field(default_factory=list)  # every ~/model announcement, in order
    message_counts: dict[str, int] = field(default_factory=dict)
    # Per topic, each jump of the publisher's sequence number by more than 1: (last before, first after).
    sequence_gaps: dict[str, list[tuple[int, int]]] = field(default_factory=dict)
    # Per topic, how often the sequence number fell back: a new publisher (a restarted node), not a gap.
    new_publishers: dict[str, int] = field(default_factory=dict)

    @classmethod
    def load(cls, path: str | Path) -> "Recording":
        rec = cls(Path(path))
        last_sequence: dict[str, int] = {}
        env_infos: dict[int | None, dict] = {}  # by stream (None: a sim that names none)
        runs = _Runs()
        answers: dict[str, dict] = {"action": {}, "belief": {}, "surprise": {}}  # by (stream, step)
        for topic, sequence, msg in _decoded_messages(rec.path):
            rec.message_counts[topic] = rec.message_counts.get(topic, 0) + 1
            if sequence:  # 0: no number (MCAP's default)
                previous = last_sequence.get(topic, sequence - 1)  # a topic's first message follows nothing
                if sequence <= previous:
                    rec.new_publishers[topic] = rec.new_publishers.get(topic, 0) + 1
                elif sequence > previous + 1:
                    rec.sequence_gaps.setdefault(topic, []).append((previous, sequence))
                last_sequence[topic] = sequence
            name = topic.rsplit("/", 1)[-1]
            if name == "transition":
                runs.add(msg)
            elif name in ("action", "belief", "surprise"):
                label = array_label(msg)
                step, stream = answered(label)
                key = (stream, step)
                if name == "action":
                    answers[name].setdefault(key, msg)  # a repeat for a re-sent step is the same action
                else:
                    answers[name][key] = msg
            elif name == "env_info":
                info = json.loads(msg.data)
                env_infos.setdefault(info.get("stream"), info)
            elif name == "model":
                rec.models.append(json.loads(msg.data))
        if not runs.by_stream:
            if runs.unreadable:  # e.g. a recording from before transitions carried their stream
                raise RecordingError(f"{rec.path}: none of its {runs.unreadable} transitions is in this build's "
                                     f"layout: {runs.first_problem}")
            raise RecordingError(f"{rec.path}: no transitions recorded")
        # The run recorded is the stream with the most transitions; a stray message or a second sim
        # has fewer. Its answers are those naming it, or naming no stream.
        rec.stream, (rec.label, rec.transitions) = max(runs.by_stream.items(), key=lambda run: len(run[1][1]))
        rec.left_out = runs.messages - len(rec.transitions) - runs.resends
        for (stream, step), msg in answers["action"].items():
            if stream in (None, rec.stream) and step is not None:
                rec.actions.setdefault(step, np.asarray(msg.data, dtype=np.float64))
        for (stream, step), msg in answers["belief"].items():
            if stream in (None, rec.stream):
                values = np.asarray(msg.data, dtype=np.float32)
                if is_context_message(msg):
                    rec.contexts[step] = values
                else:
                    rec.beliefs[step] = (values[: values.size // 2], values[values.size // 2:])
        for (stream, step), msg in answers["surprise"].items():
            if stream in (None, rec.stream):
                rec.surprises[step] = np.asarray(msg.data, dtype=np.float64)
        rec.env_info = env_infos.get(rec.stream, env_infos.get(None, next(iter(env_infos.values()), None)))
        return rec


    @property
    def obs_names(self) -> tuple[str, ...]:
        return obs_names_from_label(self.label)

    def missing_steps(self) -> dict[str, list[int]]:
        """Per step topic, the steps of the loop it has no message for; a complete recording has none.

        The sim numbers its transitions from 0, the policy node answers each with an action and a
        belief, and each with a reward (not an episode start) with a surprise where the agent
        publishes surprises at all (RL² has no reward decoder). A CAVIA or MAML agent publishes a
        context only at task starts and inner steps, so no step lacks a belief there, and the
        average policy, which has no belief, none.
        """
        steps = range(self.transitions[-1][1].step + 1)
        rewarded = [tr.step for _, tr in self.transitions if not tr.episode_start] if self.surprises else []
        expected = {"transition": ({tr.step for _, tr in self.transitions}, steps), "action": (self.actions, steps),
                    "belief": (self.beliefs, steps if self.beliefs and not self.contexts else []),
                    "surprise": (self.surprises, rewarded)}
        missing = {name: [s for s in wanted if s not in have] for name, (have, wanted) in expected.items()}
        return {name: gaps for name, gaps in missing.items() if gaps}

    def episodes(self) -> list[Episode]:
        """Per-episode returns of the recorded run, in order."""
        episodes: list[Episode] = []
        for _, tr in self.transitions:
            if not episodes or (episodes[-1].task, episodes[-1].episode) != (tr.task, tr.episode):
                episodes.append(Episode(tr.task, tr.episode, 0, 0.0, False))
            ep = episodes[-1]
            if not tr.episode_start:
                ep.steps += 1
                ep.ret += tr.reward
            ep.complete = ep.complete or tr.done
        return episodes


class _Runs:
    """The transitions of each stream in a recording, in order, without re-sends."""

    def __init__(self):
        self.by_stream: dict[int, tuple[str, list[tuple[np.ndarray, Transition]]]] = {}
        self.messages = 0  # every transition message read
        self.resends = 0
        self.unreadable = 0  # malformed, or in another layout
        self.first_problem = ""

    def add(self, msg) -> None:
        self.messages += 1
        label = array_label(msg)
        data = np.asarray(msg.data, dtype=np.float64)
        try:
            tr = decode_transition(data, len(obs_names_from_label(label)))
        except WireFormatError as e:
            self.unreadable += 1
            self.first_problem = self.first_problem or str(e)
            return
        run_label, run = self.by_stream.setdefault(tr.stream, (label, []))
        if label != run_label:
            return
        if run:
            last_data, last = run[-1]
            if tr.step == last.step and np.array_equal(data, last_data):
                self.resends += 1  # the sim re-sent it while waiting
                return
            if tr.step <= last.step:  # (a later one may follow a gap: the recorder can miss messages)
                return
        run.append((data, tr))


def _decoded_messages(path: Path):
    if not path.is_file():
        raise RecordingError(f"{path}: no such recording")
    with open(path, "rb") as f:
        if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
            raise RecordingError(f"{path}: not an MCAP file")
        f.seek(0)
        try:
            summary = make_reader(f).get_summary()
        except (McapError, EOFError, ValueError):
            summary = None  # the recorder was killed before it wrote the summary
        f.seek(0)
        if summary is not None:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            yield from ((c.topic, m.sequence, d) for _, c, m, d in reader.iter_decoded_messages(log_time_order=True))
            return
        reader = NonSeekingReader(f, decoder_factories=[DecoderFactory()])
        try:
            yield from ((c.topic, m.sequence, d) for _, c, m, d in reader.iter_decoded_messages(log_time_order=False))
        except (McapError, EOFError, ValueError):
            return  # the recording ends where the killed recorder stopped writing
