"""Which transition stream a policy follows, and what each sim said of its own; no ROS.

A stream is one run of a sim, named by the stream id in each of its transitions. The policy
follows one at a time: the first to send, and after that, once the followed one has moved on by
no step for ``quiet_after_s`` (its sim stopped or restarted, or the model cannot act on it), the
next to send. Only a step the agent acted on counts as moving on: a re-send, a refused message or
a stray repeated under the followed stream's id keeps no stream alive. Any other stream's
transitions are refused meanwhile, so a second sim, a replayed recording or a stray message never
moves the loop. The stream left is set aside, so that one that only paused while a stray message
took over gets its belief back when it resumes.
"""
from __future__ import annotations

from dataclasses import dataclass

from fastadapt_ros.online_agent import StreamFollower
from fastadapt_ros.spaces import SpaceSpec
from fastadapt_ros.wire_format import StreamPosition

#: env_info descriptions kept, by stream: the followed one's and a few that may take over.
MAX_STREAM_ENVS = 8


@dataclass(frozen=True)
class StreamEnv:
    """What a sim's ``env_info`` says about its stream."""

    env_id: str
    obs_names: tuple[str, ...]
    action_space: SpaceSpec
    episodes_per_task: int | None = None  # None: not said
    horizon: int | None = None  # the steps of an episode not ended early; None: not said


@dataclass(frozen=True)
class Admission:
    admitted: bool
    switched: bool = False  # a stream other than the one followed until now is followed from here on
    left: int | None = None  # the stream that was followed before the switch, if any
    quiet_for: float | None = None  # how long that one had been silent
    resumed: bool = False  # the new stream is one set aside before: its belief goes on


SAME_STREAM = Admission(True)


class StreamChoice:
    """The followed stream (through its ``StreamFollower``), its observation names and its env."""

    def __init__(self, online: StreamFollower):
        self.online = online
        self.obs_names: tuple[str, ...] | None = None  # the followed stream's, once it has sent
        self._set_aside: StreamFollower | None = None
        self._envs: dict[int | None, StreamEnv] = {}  # by stream id (None: a sim that names none)
        self._moved_at: float | None = None  # when the followed stream last gave a step the agent acted on

    @property
    def stream(self) -> int | None:
        return self.online.stream

    def replace_online(self, online: StreamFollower) -> None:
        """Another model goes on with the followed stream (a swap); a stream set aside is forgotten."""
        self.online, self._set_aside = online, None

    def moved_on(self, now: float) -> None:
        """The agent acted on a new step of the followed stream."""
        self._moved_at = now

    def live(self, now: float, quiet_after_s: float) -> bool:
        return self._moved_at is not None and now - self._moved_at <= quiet_after_s

    def swap_target(self, now: float, quiet_after_s: float) -> tuple[tuple[str, ...] | None, StreamEnv | None]:
        """The observation names and env a new model must fit: the followed stream's while it is
        live; once it is silent, those of the sim announced last, which takes over when it sends."""
        if self.stream is not None and not self.live(now, quiet_after_s) and self._envs:
            stream, latest = next(reversed(self._envs.items()))
            if stream not in (None, self.stream):
                return latest.obs_names, latest
        return self.obs_names, self.env()

    def env(self) -> StreamEnv | None:
        """The followed stream's env (before any stream: the latest announced)."""
        if self.stream is None:
            return next(reversed(self._envs.values()), None)
        return self._envs.get(self.stream, self._envs.get(None))

    def announce(self, stream: int | None, env: StreamEnv) -> bool:
        """Note a sim's env_info; whether it describes the stream followed (or, before any, the next)."""
        self._envs.pop(stream, None)
        self._envs[stream] = env  # the latest last
        while len(self._envs) > MAX_STREAM_ENVS:  # the oldest go, but never the followed stream's
            del self._envs[next(s for s in self._envs if s != self.stream)]
        return self.env() is env

    def admit(self, position: StreamPosition, now: float, quiet_after_s: float) -> Admission:
        """Whether a well-formed transition is of the followed stream, now or from now on."""
        followed = self.stream
        quiet_for = None if self._moved_at is None else now - self._moved_at
        if position.stream == followed:  # every message of the loop: nothing made
            self.obs_names = position.obs_names
            return SAME_STREAM
        if followed is None:
            self.online.follow(position.stream)  # the first stream
            admission = Admission(True, switched=True)
        elif quiet_for is not None and quiet_for > quiet_after_s:
            previous, back = self.online, self._set_aside
            resumed = back is not None and back.stream == position.stream and back.model is previous.model
            if resumed:
                back.deterministic = previous.deterministic
                self.online = back
            else:
                self.online = previous.fresh()
                self.online.follow(position.stream)
            self._set_aside = previous
            admission = Admission(True, True, followed, quiet_for, resumed)
        else:
            return Admission(False, quiet_for=quiet_for)
        self._moved_at, self.obs_names = now, position.obs_names  # it has its quiet_after_s to act on
        return admission
