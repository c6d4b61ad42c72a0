"""How fast the deployed loop runs, on this machine, with the shipped HalfCheetahDir agent.

    python benchmarks/loop_speed.py                # 10,050 steps: latency p50/p99, loop rate, ratio; start-up
    python benchmarks/loop_speed.py --soak 600     # 10 min at full rate: memory, missed/duplicated steps
    python benchmarks/loop_speed.py --pin 0,1      # the sim on CPU 0, the policy node on CPU 1
    chrt -f 50 python benchmarks/loop_speed.py     # the nodes inherit SCHED_FIFO priority 50 (needs CAP_SYS_NICE)

- agent step alone: ``OnlineAgent.step`` (what policy_node runs per message) on recorded
  transitions, no ROS: the limit of the loop.
- policy_node latency: from a transition's arrival at the node's DDS reader to its action
  published, measured by the node itself over its last 10,000 steps (reported on /diagnostics).
- closed loop: sim_node and policy_node as two processes over DDS (loopback), lockstep, with
  the CPU time other processes took meanwhile (the load the figures were measured under).
- time to first action: from spawning both nodes (as two ``ros2 run``s) to the first action the
  sim applies, with the nodes' defaults, with Fast DDS's built-in discovery settings and with any
  ``--startup-profile``, split by the nodes' own log lines (stamped with the system clock, as this
  process's spawn time is).
"""
from __future__ import annotations

import argparse
import os
import re
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONPATH=str(ROOT))
# Taken before the monitor sets a profile in this process: the nodes choose their own, as for a user.
NODE_ENV = {**os.environ, "PYTHONUNBUFFERED": "1",
            "RCUTILS_CONSOLE_OUTPUT_FORMAT": "[{severity}] [{time}] [{name}]: {message}"}
# A participant profile that is not the default: Fast DDS's built-in discovery, the nodes' defaults
# before they chose the fast-discovery profile themselves.
BUILTIN_DISCOVERY_XML = """<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"><profiles>
  <participant profile_name="fastdds_builtin_defaults"><rtps/></participant>
</profiles></dds>
"""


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

        ri.use_fast_discovery_profile(os.environ)  # the nodes' discovery settings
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


def start(module: str, domain: int, *params: str, prefix=(), env=None) -> subprocess.Popen:
    """A node as its own process, run under ``prefix`` (taskset); its output goes to a file (a pipe
    nobody reads would fill and block it)."""
    args = [*prefix, sys.executable, "-m", module, "--ros-args", *sum((["-p", p] for p in params), [])]
    log = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen(args, env={**(env or NODE_ENV), "ROS_DOMAIN_ID": str(domain)},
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
    match = re.search(r"(\d+) actions applied in ([\d.]+) s .*?; (.*)", sim_output)
    if not match:
        raise RuntimeError(f"sim_node did not report its loop:\n{sim_output[-2000:]}")
    # "1005 transitions, 11 re-sent, 0 stale, 0 for another stream and 0 refused actions"
    agent = match.group(3).split("; partner moves:")[0]  # a partner's counts follow the agent's
    counts = {name: int(n) for n, name in re.findall(r"(\d+) ([a-z -]+?)(?:,| and| actions|$)", agent)}
    return int(match.group(1)), float(match.group(2)), counts


def cpu_seconds() -> tuple[np.ndarray, float]:
    """Busy seconds of each CPU so far (/proc/stat), and those of this process and its reaped children."""
    busy = [sum(int(v) for i, v in enumerate(line.split()[1:8]) if i not in (3, 4))  # not idle, iowait
            for line in open("/proc/stat") if re.match(r"cpu\d", line)]
    own = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    return np.array(busy) / os.sysconf("SC_CLK_TCK"), sum(r.ru_utime + r.ru_stime for r in own)


def run_loop(domain: int, episodes: int, soak_s: float, prefixes: dict[str, list[str]],
             policy_params: list[str]) -> dict:
    monitor = Monitor(domain)
    cpu_before, own_before, wall_before = *cpu_seconds(), time.monotonic()
    policy = start("fastadapt_ros.policy_node", domain, "diagnostics_period_s:=0.5", *policy_params,
                   prefix=prefixes["policy"])
    sim = start("sim_bridge.sim_node", domain, f"max_episodes:={episodes}", prefix=prefixes["sim"])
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
            proc.wait()  # reaped: its CPU time is in RUSAGE_CHILDREN
        monitor.close()
    cpu_after, own_after = cpu_seconds()
    wall = time.monotonic() - wall_before
    busy = (cpu_after - cpu_before) / wall
    applied, seconds, counts = loop_summary(sim_out)
    return {"applied": applied, "seconds": seconds, "sim": counts, "policy": diagnostics, "memory": memory,
            "wall": wall, "busy": busy, "others": busy.sum() - (own_after - own_before) / wall}


def log_time(output: str, node: str, message: str) -> float:
    """System time of ``node``'s first log line whose message matches ``message``."""
    match = re.search(rf"^\[\w+\] \[([\d.]+)\] \[{node}\]: {message}", output, re.M)
    if not match:
        raise RuntimeError(f"no {node} line matching {message!r}:\n{output[-2000:]}")
    return float(match.group(1))


def time_to_first_action(domain: int, profile: str | None, prefixes: dict[str, list[str]]) -> dict[str, float]:
    """Seconds from spawning both nodes to each start-up mark, with ``profile`` as the Fast DDS
    profiles file (None: the nodes' defaults, no profile variable set)."""
    env = {k: v for k, v in NODE_ENV.items() if k not in PROFILE_VARIABLES}
    if profile is not None:
        env.update(dict.fromkeys(PROFILE_VARIABLES, profile))
    spawned = time.time()
    sim = start("sim_bridge.sim_node", domain, "max_episodes:=1", prefix=prefixes["sim"], env=env)
    # Its step-0 belief line is logged as it publishes the action.
    policy = start("fastadapt_ros.policy_node", domain, "belief_log_period:=1000", prefix=prefixes["policy"],
                   env=env)
    try:
        sim.wait(timeout=60)
    finally:
        sim_out, policy_out = stop(sim), stop(policy)
    # The sim's closing line gives the loop's duration from the first action it applied (to 10 ms).
    finished = re.search(r"^\[\w+\] \[([\d.]+)\] \[sim_node\]: finished .*? actions applied in ([\d.]+) s",
                         sim_out, re.M)
    if not finished:
        raise RuntimeError(f"sim_node did not finish its episode:\n{sim_out[-2000:]}\n{policy_out[-2000:]}")
    return {"sim up": log_time(sim_out, "sim_node", ".*waiting for actions") - spawned,
            "policy up": log_time(policy_out, "policy_node", "loaded ") - spawned,
            "policy acts": log_time(policy_out, "policy_node", "step 0 ") - spawned,
            "first action": float(finished.group(1)) - float(finished.group(2)) - spawned}


def import_seconds(module: str, prefix: list[str]) -> float:
    """Wall time of a process that only starts Python and imports ``module``."""
    started = time.monotonic()
    subprocess.run([*prefix, sys.executable, "-c", f"import {module}"], env=NODE_ENV, check=True)
    return time.monotonic() - started


def report_startup(domain: int, runs: int, prefixes: dict[str, list[str]], profiles: list[str]) -> None:
    with tempfile.NamedTemporaryFile("w", suffix=".xml") as builtin:
        builtin.write(BUILTIN_DISCOVERY_XML)
        builtin.flush()
        variants = {"defaults": None, "Fast DDS built-in discovery": builtin.name,
                    **{f"profile {profile}": profile for profile in profiles}}
        # Interleaved, so that a change in the machine's load falls on every variant alike.
        marks = {name: [] for name in variants}
        cpu_before, own_before, wall_before = *cpu_seconds(), time.monotonic()
        for _ in range(runs):
            for name, profile in variants.items():
                marks[name].append(time_to_first_action(domain, profile, prefixes))
        cpu_after, own_after = cpu_seconds()
        wall = time.monotonic() - wall_before
    others = ((cpu_after - cpu_before).sum() - (own_after - own_before)) / wall
    print(f"time to first action, from spawning sim_node and policy_node to the first action the sim "
          f"applies (median [min-max] of {runs} runs; the marks are medians; other processes used "
          f"{others:.2f} CPUs over these {wall:.0f} s):")
    for name, runs_marks in marks.items():
        first = np.array([m["first action"] for m in runs_marks])
        medians = ", ".join(f"{mark} {np.median([m[mark] for m in runs_marks]):.2f}" for mark in runs_marks[0])
        print(f"  {name}: {np.median(first):.2f} s [{first.min():.2f}-{first.max():.2f}]; {medians} s")
    imports = {role: import_seconds(module, prefixes[role])
               for role, module in (("sim", "sim_bridge.sim_node"), ("policy", "fastadapt_ros.policy_node"))}
    print(f"  of which process start and imports alone: sim_node {imports['sim']:.2f} s, "
          f"policy_node {imports['policy']:.2f} s")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=50, help="closed-loop episodes of 201 messages")
    parser.add_argument("--soak", type=float, default=0.0, help="run the loop this many seconds instead")
    parser.add_argument("--domain", type=int, default=87, help="ROS domain of the benchmark's nodes")
    parser.add_argument("--pin", nargs="?", const="0,1", metavar="SIM_CPU,POLICY_CPU",
                        help="pin the nodes with taskset (default 0,1: the sim to CPU 0, the policy node to CPU 1)")
    parser.add_argument("--startup-runs", type=int, default=3,
                        help="time-to-first-action runs per variant (0: skip)")
    parser.add_argument("--startup-profile", action="append", default=[], metavar="XML",
                        help="also time the first action with this Fast DDS profiles file (repeatable)")
    parser.add_argument("--policy-param", action="append", default=[], metavar="NAME:=VALUE",
                        help="a policy_node parameter, e.g. publish_surprise:=false (repeatable)")
    args = parser.parse_args(argv)
    prefixes = {"sim": [], "policy": []}
    if args.pin:
        for role, cpu in zip(prefixes, args.pin.split(",")):
            prefixes[role] = ["taskset", "-c", cpu]

    alone = agent_step_alone(10_000)
    alone_rate = 1.0 / alone.mean()
    print(f"agent step alone: mean {alone.mean() * 1e3:.3f} ms, p50 {np.percentile(alone, 50) * 1e3:.3f} ms, "
          f"p99 {np.percentile(alone, 99) * 1e3:.3f} ms ({alone_rate:.0f} steps/s), 10,000 steps")

    loop = run_loop(args.domain, 0 if args.soak else args.episodes, args.soak, prefixes, args.policy_param)
    rate = loop["applied"] / loop["seconds"]
    d = loop["policy"]
    print(f"closed loop sim_node <-> policy_node over DDS: {loop['applied']} steps in {loop['seconds']:.2f} s "
          f"= {rate:.0f} steps/s, {rate / alone_rate:.0%} of the agent step alone")
    per_cpu = ", ".join(f"CPU {i} {b:.0%}" for i, b in enumerate(loop["busy"]))
    print(f"load over the run's {loop['wall']:.1f} s (start-up included): other processes used "
          f"{loop['others']:.2f} CPUs; busy in all: {per_cpu}")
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
          f"{s['stale']} stale, {s.get('for another stream', 0)} for another stream and {s['refused']} "
          f"refused actions; missed {missed}")
    if args.soak and len(loop["memory"]) > 2:
        memory = np.array(loop["memory"])
        settled = memory[memory[:, 0] >= min(60.0, memory[-1, 0] / 2)]
        for name, col in (("policy_node", 1), ("sim_node", 2)):
            slope = np.polyfit(settled[:, 0] / 60, settled[:, col], 1)[0]
            print(f"{name} memory: {memory[0, col]:.1f} MB at start, {settled[0, col]:.1f} MB at "
                  f"{settled[0, 0]:.0f} s, {memory[-1, col]:.1f} MB at {memory[-1, 0]:.0f} s "
                  f"(trend {slope:+.2f} MB/min after warm-up)")
    if args.startup_runs:
        report_startup(args.domain, args.startup_runs, prefixes, args.startup_profile)


if __name__ == "__main__":
    main()
