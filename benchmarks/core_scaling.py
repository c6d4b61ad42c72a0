"""What a second core gives on this machine: the same work in one process, then in N at once.

    python benchmarks/core_scaling.py [--copies 2] [--env Gridworld] [--env HalfCheetahDir] [--iterations 20]

Two CPU-bound probes first, each a few seconds on one thread: float32 matrix products (256 x 256,
the arithmetic of a PPO minibatch) and a pure-Python loop (the interpreter work around every
environment and agent step); then what a step's round trip to another process costs over a pipe,
straight after the last one and after 300 us of work in between (a waiting process must be woken
up, which on a VM can cost more than the message). Then ``benchmarks/trainer_speed.py`` for each ``--env`` at its thesis
settings, one torch thread. Each is run alone, then ``--copies`` at once in separate processes;
the line printed is the rate alone, each copy's rate beside the others, and the copies' sum
against the rate alone. Two processes that share nothing reaching only k x one process bound what
any split of one run over two cores can reach. Run it with the machine to itself.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROBE_SECONDS = 5.0
TRAINER_RATE = re.compile(r"^trainer \(.*\): ([\d,]+) frames/s", re.MULTILINE)


def matmul_probe() -> float:
    """256 x 256 float32 products per second on one thread."""
    import numpy as np
    from threadpoolctl import threadpool_limits

    a = np.random.default_rng(0).standard_normal((256, 256), dtype=np.float32)
    with threadpool_limits(1):
        done, start = 0, time.perf_counter()
        while time.perf_counter() - start < PROBE_SECONDS:
            for _ in range(100):
                a @ a
            done += 100
    return done / (time.perf_counter() - start)


def python_probe() -> float:
    """Iterations per second of a loop of small-object Python work."""
    done, start = 0, time.perf_counter()
    while time.perf_counter() - start < PROBE_SECONDS:
        for i in range(10_000):
            {"step": i, "reward": i * 0.5}.get("reward")
        done += 10_000
    return done / (time.perf_counter() - start)


PROBES = {"matmul": (matmul_probe, "products/s"), "python": (python_probe, "loop iterations/s")}


def _echo(connection) -> None:
    while (message := connection.recv()) is not None:
        connection.send(message)


def pipe_round_trip(idle_s: float, calls: int = 2000) -> float:
    """Microseconds for a step-sized message (16 x 20 floats) to go to another process over a
    pipe and back, with ``idle_s`` of work here between calls (as the agent's step between two
    environment steps), during which the other process waits."""
    import multiprocessing

    import numpy as np

    context = multiprocessing.get_context("spawn")
    here, there = context.Pipe()
    echo = context.Process(target=_echo, args=(there,), daemon=True)
    echo.start()
    message, total = ("step", np.zeros((16, 20))), 0.0
    for _ in range(calls):
        busy = time.perf_counter()
        while time.perf_counter() - busy < idle_s:
            pass
        start = time.perf_counter()
        here.send(message)
        here.recv()
        total += time.perf_counter() - start
    here.send(None)
    echo.join()
    return total / calls * 1e6


def run_at_once(commands: list[list[str]], parse) -> list[float]:
    """Start every command together and return each one's rate, parsed from its output."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    processes = [subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
                 for command in commands]
    rates = []
    for process, command in zip(processes, commands):
        output, _ = process.communicate()
        if process.returncode != 0:
            sys.exit(f"{' '.join(command)} failed with exit status {process.returncode}")
        rates.append(parse(output))
    return rates


def report(name: str, unit: str, command: list[str], parse, copies: int) -> None:
    alone = run_at_once([command], parse)[0]
    together = run_at_once([command] * copies, parse)
    each = ", ".join(f"{rate:,.0f}" for rate in together)
    print(f"{name}: alone {alone:,.0f} {unit}; {copies} at once {each} (sum {sum(together) / alone:.2f}x alone)",
          flush=True)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--copies", type=int, default=2, help="processes at once (default 2, this machine's cores)")
    parser.add_argument("--env", action="append", help="a trainer_speed distribution (repeatable; default "
                        "Gridworld and HalfCheetahDir)")
    parser.add_argument("--iterations", type=int, default=20, help="trainer iterations timed per process")
    parser.add_argument("--probe", choices=PROBES, help=argparse.SUPPRESS)  # one probe process
    args = parser.parse_args(argv)
    if args.probe:
        print(PROBES[args.probe][0]())
        return
    if args.copies < 2:
        parser.error("--copies must be at least 2")
    sys.path.insert(0, str(ROOT))
    from sim_bridge.registry import ENV_IDS

    unknown = [env_id for env_id in args.env or [] if env_id not in ENV_IDS]
    if unknown:  # before minutes of probes
        parser.error(f"unknown env {unknown[0]!r}; choose one of {', '.join(ENV_IDS)}")
    print(f"{os.cpu_count()} CPUs, {args.copies} copies at once", flush=True)
    for name, (_, unit) in PROBES.items():
        report(f"{name} probe", unit, [sys.executable, __file__, "--probe", name], float, args.copies)
    trips = ", ".join(f"{pipe_round_trip(idle):.0f} us after {idle * 1e6:.0f} us" for idle in (0.0, 300e-6))
    print(f"pipe round trip to another process (what stepping environments elsewhere costs per step): {trips}",
          flush=True)
    for env_id in args.env or ["Gridworld", "HalfCheetahDir"]:
        command = [sys.executable, "benchmarks/trainer_speed.py", "--env", env_id,
                   "--iterations", str(args.iterations)]
        report(f"trainer on {env_id}", "frames/s", command,
               lambda output: float(TRAINER_RATE.search(output).group(1).replace(",", "")), args.copies)


if __name__ == "__main__":
    main()
