"""ROS 2 node that runs a task distribution in lockstep with an agent.

It publishes one ``transition`` per step and advances only when an ``action`` arrives: after
each action it steps the simulation (or starts the next episode after a terminal step) and
publishes that step's result. With ``partner`` on, a multi-agent task distribution's other agent
is a node of its own too: the sim also sends it its view of each step on ``partner/transition``
and advances once both the action and the partner's move (``partner/action``) for the pending
step are in, still with exactly one step outstanding. See ``fastadapt_ros.wire_format`` for the message layout and
``fastadapt_ros.ros_interface`` for the QoS of every topic.
"""
from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import replace

import numpy as np
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header, String
from std_srvs.srv import Trigger

from fastadapt_ros import ros_interface as ri
from fastadapt_ros.wire_format import (
    SAFE_ACTION_LABEL, Transition, answered, array_label, new_stream_id, transition_label,
)
from fastadapt_ros.spaces import SpaceSpec
from sim_bridge.bamdp import MultiEpisodeEnv, StepResult
from sim_bridge.registry import ENV_IDS, make_env

AGENT, PARTNER = "agent", "partner"
#: How often the sim checks on a pending step: re-sends, warnings, subscribers to start for.
WAIT_CHECK_PERIOD_S = 0.1

#: Episode log lines name a task of at most this many elements (WalkerRandParams' 58 would fill a screen).
MAX_LOGGED_TASK = 8


def describe_task(names, values) -> str:
    """A task for a log line: its named values, or for a long one where to read them."""
    if len(names) > MAX_LOGGED_TASK:
        return f"{len(names)} elements, on {ri.TASK_TOPIC}"
    return ", ".join(f"{n}={v:+.3g}" for n, v in zip(names, values))


def _describe(text: str, within=None):
    return ri.described(text, read_only=True, within=within)


class SimNode(Node):
    def __init__(self, **node_kwargs):
        super().__init__("sim_node", **node_kwargs)
        env_id = self.declare_parameter(
            "env", "HalfCheetahDir", _describe(f"task distribution: one of {', '.join(ENV_IDS)}")
        ).value
        self.env = make_env(env_id)
        seed = self.declare_parameter("seed", 0, _describe("seed of task sampling and resets", (0, 2**32 - 1))).value
        episodes = self.declare_parameter(
            "episodes_per_task", self.env.default_episodes_per_task,
            _describe("episodes per task (k of the BAMDP); default: the thesis's value for env", (1, 10_000)),
        ).value
        task = self.declare_parameter(
            "task", [float("nan")],
            _describe(f"fixed task {list(self.env.task_names)} for every task; [nan] samples each task"),
        ).value
        held_out = self.declare_parameter(
            "held_out_tasks", False,
            _describe("sample the benchmark's held-out test tasks (Meta-World's test goals); "
                      "other distributions have one task set")).value
        if held_out:
            self.env.use_held_out_tasks()
        outside_support = self.declare_parameter(
            "allow_task_outside_support", False,
            _describe("accept a fixed task outside the training distribution (to test generalisation)"),
        ).value
        self._min_subscribers = self.declare_parameter(
            "min_subscribers", 0,
            _describe("hold the first transition until this many subscribers (the policy node, a recorder) "
                      "match 'transition' (and, with partner, a partner node 'partner/transition'), so that "
                      "none misses the start", (0, 1_000)),
        ).value
        self.declare_parameter("max_episodes", 0,
                               ri.described("stop after this many episodes (0 runs forever)", within=(0, 2**31 - 1)))
        self.declare_parameter(
            "resend_period_s", 0.25,
            ri.described(f"re-send the pending transition this often while no action comes (the wait is checked "
                         f"every {WAIT_CHECK_PERIOD_S} s)", within=(WAIT_CHECK_PERIOD_S, 60.0)))
        self.declare_parameter("wait_warning_s", 5.0,
                               ri.described("warn when no action came for this long", within=(0.1, 3600.0)))
        self._partner = self.declare_parameter(
            "partner", False,
            _describe("the other agent of a multi-agent env is a partner node: wait for its move on "
                      "partner/action at every step, sending it its view on partner/transition"),
        ).value
        if self._partner and not self.env.other_agent_actions:
            raise ValueError(f"partner: {env_id} has no other agent")
        fixed_task = None if any(math.isnan(v) for v in task) else list(task)
        self.bamdp = MultiEpisodeEnv(self.env, episodes, seed, fixed_task, outside_support)

        self._obs_label = transition_label(self.env.observation_spec.names)
        self.stream_id = new_stream_id()  # tells this run's transitions from any other's
        self._action_spec = self.env.action_spec
        self._specs = {AGENT: self._action_spec}
        self._awaited = (AGENT, PARTNER) if self._partner else (AGENT,)
        self._answers: dict[str, object] = {}
        self._transition_pub = self.create_publisher(Float64MultiArray, ri.TRANSITION_TOPIC, ri.STREAM_QOS)
        self._task_pub = self.create_publisher(Float64MultiArray, ri.TASK_TOPIC, ri.LATCHED_QOS)
        self._clock_pub = self.create_publisher(Clock, "/clock", ri.CLOCK_QOS)
        self._joint_pub = self.create_publisher(JointState, ri.JOINT_STATES_TOPIC, ri.STREAM_QOS)
        env_info_pub = self.create_publisher(String, ri.ENV_INFO_TOPIC, ri.LATCHED_QOS)
        env_info_pub.publish(String(data=json.dumps(self.env_info())))
        self.create_subscription(Float64MultiArray, ri.ACTION_TOPIC, self._on_action, ri.STREAM_QOS)
        if self._partner:
            self._specs[PARTNER] = SpaceSpec.discrete([f"move_{i}" for i in range(self.env.other_agent_actions)])
            self._partner_pub = self.create_publisher(Float64MultiArray, ri.PARTNER_TRANSITION_TOPIC, ri.STREAM_QOS)
            self.create_subscription(Float64MultiArray, ri.PARTNER_ACTION_TOPIC, self._on_partner_action,
                                     ri.STREAM_QOS)
        self.create_service(Trigger, "~/reset_episode", self._on_reset_episode)
        self.create_service(Trigger, "~/new_task", self._on_new_task)
        ri.steady_timer(self, WAIT_CHECK_PERIOD_S, self._while_waiting)

        self.finished = threading.Event()
        self.episode_returns: list[float] = []
        #: Whether each finished episode succeeded (``success`` at any step), where the env reports it.
        self.episode_successes: list[bool] = []
        self.steps_published = 0
        self.actions_applied = 0
        self.actions_rejected = 0
        self.partner_moves_rejected = 0
        self.stale_actions = 0
        self.other_stream_actions = 0
        self.partner_stale_moves = 0  # the partner's answers, counted apart from the agent's
        self.partner_other_stream_moves = 0
        self.resends = 0
        self._first_action_at: float | None = None
        self._restart_request: str | None = None
        self._episode_return = 0.0
        self._episode_success = False
        self._sim_steps = 0
        self._pending: StepResult | None = None
        self._pending_msg: Float64MultiArray | None = None
        self._pending_partner_msg: Float64MultiArray | None = None
        self._published_at = self._sent_at = time.monotonic()
        self._first_result = self.bamdp.start_task()
        if not self._min_subscribers:
            self._publish(self._first_result)
        tasks_said = (f"fixed at {fixed_task}" if fixed_task
                      else "sampled from the held-out tasks" if held_out else "sampled")
        self.get_logger().info(
            f"{env_id} (stream {self.stream_id}): {episodes} episode(s) per task of {self.env.horizon} steps, "
            f"task {tasks_said}; waiting for actions on "
            f"'{self.resolve_topic_name(ri.ACTION_TOPIC)}'"
            + (f" and the partner's moves on '{self.resolve_topic_name(ri.PARTNER_ACTION_TOPIC)}'"
               if self._partner else "")
            + (f" once {self._min_subscribers} subscriber(s) listen" + (" and a partner node" if self._partner else "")
               if self._min_subscribers else "")
        )

    def destroy_node(self):
        if not self.finished.is_set():
            self.get_logger().info(f"stopping: {self.loop_summary()}")
        self.env.close()
        return super().destroy_node()

    def loop_summary(self) -> str:
        """How the loop went: its rate, and every re-send, late repeat or refused action."""
        now = time.monotonic()
        seconds = now - (self._first_action_at or now)
        rate = self.actions_applied / seconds if seconds > 0 else 0.0
        return (f"{self.actions_applied} actions applied in {seconds:.2f} s ({rate:.0f} steps/s); "
                f"{self.steps_published} transitions, {self.resends} re-sent, {self.stale_actions} stale, "
                f"{self.other_stream_actions} for another stream and {self.actions_rejected} refused actions"
                + (f"; partner moves: {self.partner_stale_moves} stale, {self.partner_other_stream_moves} for "
                   f"another stream and {self.partner_moves_rejected} refused" if self._partner else ""))

    def env_info(self) -> dict:
        return {
            "env_id": self.env.env_id,
            "observation_space": self.env.observation_spec.to_dict(),
            "action_space": self._action_spec.to_dict(),
            "task_names": list(self.env.task_names),
            "horizon": self.env.horizon,
            "episodes_per_task": self.bamdp.episodes_per_task,
            "dt": self.env.dt,
            "stream": self.stream_id,
            "partner": self._partner,
        }

    # -- the lockstep loop -------------------------------------------------------------------

    def _on_action(self, msg: Float64MultiArray) -> None:
        self._on_answer(msg, AGENT)

    def _on_partner_action(self, msg: Float64MultiArray) -> None:
        self._on_answer(msg, PARTNER)

    def _on_answer(self, msg: Float64MultiArray, who: str) -> None:
        """An action (or the partner's move) for the pending step; the step goes once all are in."""
        if self.finished.is_set():
            return
        label = array_label(msg)
        step, stream = answered(label)
        partner = who == PARTNER
        if stream is not None and stream != self.stream_id:  # a node's answer to another sim
            if partner:
                self.partner_other_stream_moves += 1
            else:
                self.other_stream_actions += 1
            return
        late = step is not None and step != self.steps_published - 1  # for a step already applied
        if self._pending is None or label == SAFE_ACTION_LABEL or late:
            if partner:  # nothing to answer yet, a late repeat, or a stall's stand-in
                self.partner_stale_moves += 1
            else:
                self.stale_actions += 1
            return
        answer = self._parse_action(msg.data, who)
        if answer is None:
            return
        self._answers[who] = answer  # a repeat for the same step (after a re-send) replaces it
        if len(self._answers) < len(self._awaited):
            return
        action, partner_move = self._answers[AGENT], self._answers.get(PARTNER)
        self.actions_applied += 1
        if self._first_action_at is None:
            self._first_action_at = time.monotonic()
        pending = self._pending
        if self._restart_request is not None:
            request, self._restart_request = self._restart_request, None
            self._log_episode_end(pending, note=f" (cut short: {request} requested)")
            result = self.bamdp.start_task() if request == "new task" else self.bamdp.restart_episode()
        elif pending.done:
            self._log_episode_end(pending)
            max_episodes = self.get_parameter("max_episodes").value
            if max_episodes and len(self.episode_returns) >= max_episodes:
                self.finished.set()
                succeeded = f" ({sum(self.episode_successes)} succeeded)" if self.env.reports_success else ""
                self.get_logger().info(f"finished {max_episodes} episodes{succeeded}: {self.loop_summary()}")
                return
            result = self.bamdp.next_episode()
        else:
            result = self.bamdp.step(action, partner_move)
            self._sim_steps += 1
            self._episode_return += result.reward
            self._episode_success |= bool(result.info.get("success", False))
        self._publish(result)

    def _parse_action(self, data, who: str = AGENT) -> np.ndarray | int | None:
        action = np.asarray(data, dtype=np.float64)
        spec = self._specs[who]
        problem = None
        if action.shape != (spec.size,):
            problem = f"{action.size} elements, expected {spec.size}"
        elif not np.all(np.isfinite(action)):
            problem = "non-finite elements"
        elif spec.is_discrete and (action[0] != round(action[0]) or not 0 <= action[0] < spec.n):
            problem = f"discrete action {action[0]} is not an index in [0, {spec.n})"
        if problem:
            if who == PARTNER:
                self.partner_moves_rejected += 1
            else:
                self.actions_rejected += 1
            what = "action" if who == AGENT else "partner move"
            self.get_logger().warn(f"ignoring {what} with {problem}; still waiting", throttle_duration_sec=1.0)
            return None
        return int(action[0]) if spec.is_discrete else np.clip(action, spec.low, spec.high)

    def _publish(self, result: StepResult) -> None:
        if result.new_task:
            task = self.bamdp.task
            self._task_pub.publish(ri.labelled_array(Float64MultiArray, task, ",".join(self.env.task_names)))
        if result.episode_start:
            self._episode_return, self._episode_success = 0.0, False
        self._pending = result
        stamp = self._publish_sim_time()
        joints = self.env.joint_state()
        if joints is not None:
            names, positions, velocities = joints
            self._joint_pub.publish(JointState(name=names, position=positions, velocity=velocities,
                                               header=Header(stamp=stamp)))
        tr = Transition(self.steps_published, result.task_index, result.episode, result.t, result.reward,
                        result.terminated, result.truncated, result.episode_start, result.new_task, result.obs,
                        self.stream_id)
        self._pending_msg = ri.transition_msg(tr, self._obs_label)
        self._answers = {}
        self._transition_pub.publish(self._pending_msg)
        if self._partner:  # the same step from the other agent's side: its view, its reward
            partner_reward = 0.0 if result.episode_start else float(result.info["other_reward"])
            self._pending_partner_msg = ri.transition_msg(
                replace(tr, reward=partner_reward, obs=self.env.other_observation()), self._obs_label)
            self._partner_pub.publish(self._pending_partner_msg)
        self.steps_published += 1
        self._published_at = self._sent_at = time.monotonic()

    def _publish_sim_time(self):
        seconds = self._sim_steps * self.env.dt
        clock = Clock()
        clock.clock.sec = int(seconds)
        clock.clock.nanosec = int(round((seconds - int(seconds)) * 1e9)) % 1_000_000_000
        self._clock_pub.publish(clock)
        return clock.clock

    def _log_episode_end(self, result: StepResult, note: str = "") -> None:
        if result.episode_start:
            return  # nothing was done in this episode yet
        self.episode_returns.append(self._episode_return)
        outcome = ""
        if self.env.reports_success:
            self.episode_successes.append(self._episode_success)
            outcome = ", success" if self._episode_success else ", no success"
        if "goals_reached" in result.info:  # goals that open in order (MultiStageGridworld's G1, G2, G3)
            outcome += ", goals reached: " + (", ".join(f"G{k + 1}" for k in range(result.info["goals_reached"]))
                                              or "none")
        # With a partner node the other agent is whoever that node plays, not the task drawn.
        task = ("the other agent a partner node" if self._partner
                else describe_task(self.env.task_names, self.bamdp.task))
        self.get_logger().info(
            f"task {result.task_index} ({task}) episode {result.episode + 1}/{self.bamdp.episodes_per_task}: "
            f"return {self._episode_return:.2f} over {result.t} steps{outcome}{note}"
        )

    def _all_subscribed(self) -> bool:
        """``min_subscribers`` match 'transition', and a partner node its topic where one plays."""
        return (self._transition_pub.get_subscription_count() >= self._min_subscribers
                and not (self._partner and self._partner_pub.get_subscription_count() == 0))

    def _while_waiting(self) -> None:
        if self.finished.is_set():
            return
        if self._pending is None:
            if self._all_subscribed():
                self._publish(self._first_result)
            return
        now = time.monotonic()
        # A policy node that starts (or restarts) after a transition was sent never saw it:
        # send the same step again. One that did see it ignores the repeat.
        if now - self._sent_at > self.get_parameter("resend_period_s").value:
            if AGENT not in self._answers:
                self._transition_pub.publish(self._pending_msg)
            if self._partner and PARTNER not in self._answers:
                self._partner_pub.publish(self._pending_partner_msg)
            self._sent_at = now
            self.resends += 1
        waited = now - self._published_at
        if waited > self.get_parameter("wait_warning_s").value and AGENT in self._answers:
            self.get_logger().warn(
                f"no partner move for step {self.steps_published - 1} for {waited:.0f} s "
                f"({self.count_subscribers(ri.PARTNER_TRANSITION_TOPIC)} subscriber(s) on "
                f"'{self.resolve_topic_name(ri.PARTNER_TRANSITION_TOPIC)}'); is a partner node running?",
                throttle_duration_sec=5.0,
            )
        elif waited > self.get_parameter("wait_warning_s").value:
            self.get_logger().warn(
                f"no action for step {self.steps_published - 1} for {waited:.0f} s "
                f"({self.count_subscribers(ri.TRANSITION_TOPIC)} subscriber(s) on "
                f"'{self.resolve_topic_name(ri.TRANSITION_TOPIC)}'); is a policy node running?"
                + (f" {self.other_stream_actions} action(s) came for another stream: a policy node follows another "
                   "sim, and takes this one up once that one stops" if self.other_stream_actions else ""),
                throttle_duration_sec=5.0,
            )

    # -- services ------------------------------------------------------------------------------

    def _request(self, what: str, response: Trigger.Response) -> Trigger.Response:
        if self.finished.is_set():
            response.success, response.message = False, "the simulation has finished"
            return response
        # Applied when the action for the pending step arrives, so that exactly one transition
        # is ever outstanding and no in-flight action is paired with the wrong step.
        self._restart_request = what
        response.success = True
        response.message = (f"{what} starts at the next action (step {self.steps_published - 1} pending)"
                            if self.steps_published else
                            f"{what} starts at the first action (the first transition waits for "
                            f"{self._min_subscribers} subscriber(s))")
        return response

    def _on_reset_episode(self, request, response):
        return self._request("episode reset", response)

    def _on_new_task(self, request, response):
        return self._request("new task", response)


def main(args=None) -> None:
    ri.run_node(SimNode, args, finished=lambda node: node.finished.is_set())


if __name__ == "__main__":
    main()
