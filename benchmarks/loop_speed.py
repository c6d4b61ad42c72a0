"""How fast the deployed loop runs, on this machine, with the shipped HalfCheetahDir agent.

    python benchmarks/loop_speed.py                # 10,050 steps: latency p50/p99, loop rate, ratio
    python benchmarks/loop_speed.py --soak 600     # 10 min at full rate: memory, missed/duplicated steps

- agent step alone: ``OnlineAgent.step`` (what policy_node runs per message) on recorded
  transitions, no ROS: the limit of the loop.
- policy_node latency: from a transition's arrival at the node's DDS reader to its action
  published, measured by the node itself over its last 10,000 steps (reported on /diagnostics).
- closed loop: sim_node and policy_node as two processes over DDS (loopback), lockstep.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
PROFILE = str(ROOT / "config" / "fastdds_fast_discovery.xml")
os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", FASTRTPS_DEFAULT_PROFILES_FILE=PROFILE,
                  FASTDDS_DEFAULT_PROFILES_FILE=PROFILE, PYTHONPATH=str(ROOT))


def agent_step_alone(steps: int) -> np.ndarray:
    """Seconds per ``OnlineAgent.step`` over ``steps`` messages of a random-action rollout."""
    import torch

    from fastadapt_ros.checkpoint import load_checkpoint
    from fastadapt_ros.online_agent import OnlineAgent
    from fastadapt_ros.policy_node import default_checkpoint
    from fastadapt_ros.wire_format import Transition, encode_transition, transition_label
    from sim_bridge.bamdp import MultiEpisodeEnv
    from sim_bridge.registry import make_env

    torch.set_num_threads(1)
    env = make_env("HalfCheetahDir")
    bamdp = MultiEpisodeEnv(env, 2, seed=0)
    rng = np.random.default_rng(0)
    messages, result = [], bamdp.start_task()
    for step in range(steps):
        messages.append(encode_transition(Transition(
            step, result.task_index, result.episode, result.t, result.reward, result.terminated,
            result.truncated, result.episode_start, result.new_task, result.obs)))
        result = bamdp.next_episode() if result.done else bamdp.step(rng.uniform(-1, 1, size=6))
    agent, _ = load_checkpoint(default_checkpoint())
    online = OnlineAgent(agent)
    label = transition_label(env.observation_spec.names)
    times = np.empty(steps)
    for i, data in enumerate(messages):
        start = time.perf_counter()
        online.step(label, data)
        times[i] = time.perf_counter() - start
    return times


class Monitor:
    """Keeps the policy node's latest /diagnostics values, from this process."""

    def __init__(self, domain: int):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor

        from fastadapt_ros import ros_interface as ri

        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context, domain_id=domain)  # not this script's arguments
        self.node = rclpy.create_node("loop_speed_monitor", context=self.context)
        self.values: dict[str, str] = {}
        self.node.create_subscription(DiagnosticArray, ri.DIAGNOSTICS_TOPIC, self._on_diagnostics,
                                      ri.DIAGNOSTICS_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass  # close() shut the context down

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if status.name.endswith("agent loop"):
                self.values = {kv.key: kv.value for kv in status.values}

    def close(self) -> None:
        import rclpy

        rclpy.try_shutdown(context=self.context)  # ends the spin: joined, no thread outlives the context
        self.thread.join(timeout=10)
        self.executor.shutdown()
        self.node.destroy_node()


def rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def start(module: str, domain: int, *params: str, cpu: int | None = None) -> subprocess.Popen:
    """A node as its own process; its output goes to a file (a pipe nobody reads would fill and block it)."""
    args = [sys.executable, "-m", module, "--ros-args", *sum((["-p", p] for p in params), [])]
    if cpu is not None:
        args = ["taskset", "-c", str(cpu), *args]
    log = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen(args, env={**os.environ, "ROS_DOMAIN_ID": str(domain), "PYTHONUNBUFFERED": "1"},
                            stdout=log, stderr=subprocess.STDOUT, text=True)
    proc.log = log
    return proc


def stop(proc: subprocess.Popen) -> str:
    """Ctrl-C the node, wait for it, and return what it printed."""
    if proc.poll() is None:
        proc.send_signal(2)
    proc.wait(timeout=30)
    proc.log.seek(0)
    return proc.log.read()


def loop_summary(sim_output: str) -> tuple[int, float, dict[str, int]]:
    match = re.search(r"(\d+) actions applied in ([\d.]+) s .*?(\d+) transitions, (\d+) re-sent, (\d+) stale "
                      r"and (\d+) refused", sim_output)
    if not match:
        raise RuntimeError(f"sim_node did not report its loop:\n{sim_output[-2000:]}")
    applied, seconds, transitions, resent, stale, refused = match.groups()
    return int(applied), float(seconds), {"transitions": int(transitions), "re-sent": int(resent),
                                          "stale": int(stale), "refused": int(refused)}


def run_loop(domain: int, episodes: int, soak_s: float, pin: bool, policy_params: list[str]) -> dict:
    monitor = Monitor(domain)
    policy = start("fastadapt_ros.policy_node", domain, "diagnostics_period_s:=0.5", *policy_params,
                   cpu=1 if pin else None)
    sim = start("sim_bridge.sim_node", domain, f"max_episodes:={episodes}", cpu=0 if pin else None)
    memory = []  # (seconds, policy MB, sim MB)
    started = time.monotonic()
    try:
        while sim.poll() is None:
            elapsed = time.monotonic() - started
            if soak_s and elapsed >= soak_s:
                break
            memory.append((elapsed, rss_mb(policy.pid), rss_mb(sim.pid)))
            time.sleep(5.0 if soak_s else 0.5)
        sim_out = stop(sim)
        time.sleep(1.5)  # the node's next diagnostics cover the last steps
        diagnostics = dict(monitor.values)
        stop(policy)
    finally:
        for proc in (sim, policy):
            proc.kill()
        monitor.close()
    applied, seconds, counts = loop_summary(sim_out)
    return {"applied": applied, "seconds": seconds, "sim": counts, "policy": diagnostics, "memory": memory}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=50, help="closed-loop episodes of 201 messages")
    parser.add_argument("--soak", type=float, default=0.0, help="run the loop this many seconds instead")
    parser.add_argument("--domain", type=int, default=87, help="ROS domain of the benchmark's nodes")
    parser.add_argument("--pin", action="store_true", help="pin the sim to CPU 0 and the policy node to CPU 1")
    parser.add_argument("--policy-param", action="append", default=[], metavar="NAME:=VALUE",
                        help="a policy_node parameter, e.g. publish_surprise:=false (repeatable)")
    args = parser.parse_args(argv)

    alone = agent_step_alone(10_000)
    alone_rate = 1.0 / alone.mean()
    print(f"agent step alone: mean {alone.mean() * 1e3:.3f} ms, p50 {np.percentile(alone, 50) * 1e3:.3f} ms, "
          f"p99 {np.percentile(alone, 99) * 1e3:.3f} ms ({alone_rate:.0f} steps/s), 10,000 steps")

    loop = run_loop(args.domain, 0 if args.soak else args.episodes, args.soak, args.pin, args.policy_param)
    rate = loop["applied"] / loop["seconds"]
    d = loop["policy"]
    print(f"closed loop sim_node <-> policy_node over DDS: {loop['applied']} steps in {loop['seconds']:.2f} s "
          f"= {rate:.0f} steps/s, {rate / alone_rate:.0%} of the agent step alone")
    if "latency_p50_us" in d:
        print(f"policy_node latency, transition received -> action published, last {d['latency_samples']} "
              f"steps: p50 {int(d['latency_p50_us']) / 1e3:.3f} ms, p99 {int(d['latency_p99_us']) / 1e3:.3f} ms")
    processed, repeated = int(d.get("processed", -1)), int(d.get("repeated", -1))
    from fastadapt_ros.policy_node import REJECTED

    rejected = sum(int(d.get(k, 0)) for k in REJECTED)
    s = loop["sim"]
    # Transitions the policy node never acted on (a soak stops with one in flight).
    missed = max(0, s["transitions"] - processed - (1 if args.soak else 0))
    print(f"steps: sim published {s['transitions']}, applied {loop['applied']}; policy_node processed "
          f"{processed}, repeated {repeated}, rejected {rejected}; sim re-sent {s['re-sent']}, "
          f"{s['stale']} stale and {s['refused']} refused actions; missed {missed}")
    if args.soak and len(loop["memory"]) > 2:
        memory = np.array(loop["memory"])
        settled = memory[memory[:, 0] >= min(60.0, memory[-1, 0] / 2)]
        for name, col in (("policy_node", 1), ("sim_node", 2)):
            slope = np.polyfit(settled[:, 0] / 60, settled[:, col], 1)[0]
            print(f"{name} memory: {memory[0, col]:.1f} MB at start, {settled[0, col]:.1f} MB at "
                  f"{settled[0, 0]:.0f} s, {memory[-1, col]:.1f} MB at {memory[-1, 0]:.0f} s "
                  f"(trend {slope:+.2f} MB/min after warm-up)")


if __name__ == "__main__":
    main()
