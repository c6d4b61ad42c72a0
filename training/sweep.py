"""Sweep configs x seeds of ``meta_train`` runs, scheduled as Ray tasks.

    python -m training.sweep SWEEP_DIR --env Gridworld [--env ...] [--algorithm varibad rl2 ...]
        [--set KEY=VALUE ...] [--grid KEY=VALUE ...] [--seeds 5] [--first-seed 0] [--cpus-per-run 1]
        [--cpus N | --address ADDRESS] [--max-retries 3] [--report-every 60] [--dry-run]

The runs are every env x algorithm x grid point x seed. ``--set`` applies to every run; each
``--grid KEY=VALUE`` adds VALUE to KEY's axis (repeat a key for its values; the axes multiply).
A run is an ordinary run directory, ``SWEEP_DIR/ENV-ALGORITHM[-KEY=VALUE...]/seedN`` (its config,
logs and checkpoints; ``meta_train --resume`` continues it), with what ``meta_train`` printed in
``seedN.log`` beside it.

Each run is one Ray task asking for ``--cpus-per-run`` CPUs, which runs ``meta_train`` in a
child process with as many torch threads (unless ``--set num_threads`` says otherwise). Without
``--address`` the sweep starts Ray on this machine, every server on 127.0.0.1, with no dashboard
and no usage reporting; ``--address`` joins a running cluster (docs/cluster.md: the nodes need
this package and a shared SWEEP_DIR). A run that crashes, or whose worker dies, is tried again
from its last save (``--max-retries`` times); the directory lock of ``training.run_control``
keeps two processes from ever training one run. The same command again continues the sweep:
finished runs are skipped, stopped ones resumed. Ctrl-C or SIGTERM stops every run after its
current iteration, saved. ``python -m training.sweep_report SWEEP_DIR`` aggregates over seeds.
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from fastadapt_ros.checkpoint import CheckpointError
from fastadapt_ros.gradient_adaptation import METHODS as GRADIENT_METHODS
from training.config import TABLES, apply_overrides, config_differences
from training.evaluate import positive_int
from training.meta_train import (ALL_ALGORITHMS, TRAINING_STATE, RunConfig, config_class, holds_a_run, new_run_config,
                                 planned_iterations)
from training.run_control import RunBusy, RunLock
from training.ray_runtime import start_ray
from training.run_progress import headline_metric, metric_series, read_rows
from training.sweep_child import PARENT_PID_VARIABLE
from training.training_state import saved_counters
from training.vec_env import refuse_early_ends

ROOT = Path(__file__).resolve().parents[1]
#: The file in SWEEP_DIR that records the sweep's runs and each invocation's wall time.
SWEEP_FILE = "sweep.json"
#: Seconds to wait before trying a run again whose directory is locked (its last worker has been
#: killed but its child not yet reaped, or someone trains in it by hand), and how many such tries
#: before the sweep leaves it alone.
BUSY_RETRY_S, BUSY_RETRIES = 2.0, 30
#: Config fields that say how a run uses its machine, not what it learns: a sweep carried to
#: another machine (other --cpus-per-run) goes on with its runs, resumed with the new values.
RESOURCE_FIELDS = ("num_threads", "env_threads", "rollout_workers")


class SweepError(Exception):
    """The sweep cannot run as asked; nothing was started."""


@dataclass(frozen=True)
class SweepRun:
    """One run of the sweep: a config (``label``) and a seed."""

    label: str
    seed: int
    #: ``meta_train``'s arguments that start this run anew (without ``--out``).
    argv: tuple[str, ...]
    #: The resolved config, as its ``config.json`` holds it.
    config_json: str

    @property
    def name(self) -> str:
        return f"{self.label}/seed{self.seed}"

    def run_dir(self, sweep_dir: Path) -> Path:
        return sweep_dir / self.label / f"seed{self.seed}"

    def log_path(self, sweep_dir: Path) -> Path:
        return sweep_dir / self.label / f"seed{self.seed}.log"

    def resource_overrides(self) -> list[str]:
        """``KEY=VALUE`` of its resource fields, for ``meta_train --resume``."""
        config = json.loads(self.config_json)
        return [f"{key}={config[key]}" for key in RESOURCE_FIELDS if key in config]


def grid_axes(items: list[str]) -> list[tuple[str, list[str]]]:
    """``KEY=VALUE`` items as axes in the order given: [(key, [value, ...]), ...]."""
    axes: dict[str, list[str]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SweepError(f"--grid {item!r} is not of the form KEY=VALUE")
        if value in axes.setdefault(key, []):
            raise SweepError(f"--grid {item!r} is given twice")
        axes[key].append(value)
    return list(axes.items())


def label_of(env_id: str, algorithm: str, point: list[str]) -> str:
    """The config's directory name: what tells it from the sweep's other configs."""
    label = "-".join([env_id, algorithm, *point])
    return re.sub(r"[^A-Za-z0-9._=+,-]", "_", label)


def expand(envs: list[str], algorithms: list[str], table: str | None, fixed: list[str], grid: list[str],
           seeds: list[int], cpus_per_run: int) -> list[SweepRun]:
    """Every run of the sweep, each config resolved (a bad env, algorithm or key raises SweepError)."""
    axes = grid_axes(grid)
    overridden = {item.partition("=")[0] for item in fixed} | {key for key, _ in axes}
    if "seed" in overridden:
        raise SweepError("the sweep sets each run's seed: give --seeds and --first-seed, not seed=")
    # One torch thread per CPU the run is given, unless the user chose otherwise.
    threads = [] if "num_threads" in overridden else [f"num_threads={cpus_per_run}"]
    runs = []
    for env_id, algorithm in itertools.product(envs, algorithms):
        if algorithm in (*GRADIENT_METHODS, "hyperx"):  # before Ray starts, as a run would refuse
            try:
                refuse_early_ends(env_id, algorithm)
            except ValueError as error:
                raise SweepError(str(error)) from None
    for env_id, algorithm in itertools.product(envs, algorithms):
        for values in itertools.product(*(values for _, values in axes)):
            point = [f"{key}={value}" for (key, _), value in zip(axes, values)]
            label = label_of(env_id, algorithm, point)
            for seed in seeds:
                overrides = [*threads, *fixed, *point, f"seed={seed}"]
                try:
                    config = apply_overrides(new_run_config(env_id, algorithm, table), overrides)
                except (ValueError, TypeError) as error:
                    raise SweepError(f"{label}: {error}") from None
                argv = ["--env", env_id, "--algorithm", algorithm, *(["--table", table] if table else [])]
                argv += [arg for item in overrides for arg in ("--set", item)]
                runs.append(SweepRun(label, seed, tuple(argv), config.to_json()))
    names = Counter(run.name for run in runs)
    if max(names.values()) > 1:
        raise SweepError(f"two configs share the directory {names.most_common(1)[0][0]}: give each grid value once")
    return runs


def run_state(run: SweepRun, sweep_dir: Path) -> str:
    """``finished``, ``stopped`` (it has a save to go on from) or ``new``; SweepError if its
    directory holds something else than this run."""
    run_dir = run.run_dir(sweep_dir)
    config_path = run_dir / "config.json"
    if not config_path.is_file():
        if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
            raise SweepError(f"{run_dir} is not an empty directory nor this sweep's run; move it away")
        return "new"
    try:
        held = json.loads(config_path.read_text())
    except ValueError:
        raise SweepError(f"{config_path} is not a run's config; move {run_dir} away") from None
    wanted = json.loads(run.config_json)
    differ = [key for key, _, _ in config_differences(wanted, held) if key not in RESOURCE_FIELDS]
    if differ:
        raise SweepError(f"{run_dir} holds a run of another config ({', '.join(differ[:4])} differ): "
                         "give the sweep its own directory, or move that run away")
    if not (run_dir / TRAINING_STATE).is_file():
        return "new"  # stopped before its first save: nothing to go on from
    try:
        iteration = saved_counters(run_dir / TRAINING_STATE)["iteration"]
    except (CheckpointError, KeyError):
        raise SweepError(f"{run_dir / TRAINING_STATE} is not a readable training state; move {run_dir} away") from None
    return "finished" if iteration >= planned_iterations(_config(run)) else "stopped"


def _config(run: SweepRun) -> RunConfig:
    data = json.loads(run.config_json)
    return config_class(data["algorithm"]).from_dict(data)


def train_in_worker(run_dir: str, log_path: str, new_argv: list[str], resources: list[str], threads: int) -> int:
    """The Ray task: ``meta_train`` on the run, resumed where it has a save (with this sweep's
    ``resources`` overrides); its exit status.

    ``meta_train`` runs in a child (``training.sweep_child``) that dies with this worker.
    Cancelling the task (the driver's Ctrl-C) stops the run as SIGTERM does: saved.
    """
    # Ray cancels a running task as SIGINT would, which does nothing where SIGINT is ignored: so it
    # is in a worker of a sweep started in the background (nohup, &), which inherits that.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    path = Path(run_dir)
    if (path / TRAINING_STATE).is_file():
        argv = ["--resume", run_dir, *[arg for item in resources for arg in ("--set", item)]]
    else:
        argv = [*new_argv, "--out", run_dir, *(["--overwrite"] if holds_a_run(path) else [])]
    env = {**os.environ, PARENT_PID_VARIABLE: str(os.getpid()), "OMP_NUM_THREADS": str(threads),
           "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    with open(log_path, "a") as log:
        log.write(f"--- {_now()} on {os.uname().nodename}: meta_train {' '.join(argv)}\n")
        log.flush()
        child = subprocess.Popen([sys.executable, "-m", "training.sweep_child", *argv], cwd=ROOT, env=env,
                                 stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            while True:  # in short waits: Ray's cancel interrupts the task between them, not inside one
                try:
                    return child.wait(timeout=1.0)
                except subprocess.TimeoutExpired:
                    pass
        except KeyboardInterrupt:
            child.send_signal(signal.SIGTERM)
            return child.wait()


@contextmanager
def stop_on_sigterm(stopped_by: list):
    """SIGTERM stops the sweep as Ctrl-C does, its runs saved (noted in ``stopped_by``)."""
    def handle(signum, frame):
        stopped_by.append(signum)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handle)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def connect(args: argparse.Namespace, parser: argparse.ArgumentParser):
    """Ray, local or the cluster at ``--address``, with room for a run; one line where not."""
    try:
        ray = start_ray(args.address, args.cpus)
    except (ConnectionError, ValueError, RuntimeError) as error:
        where = f"connect to Ray at {args.address}" if args.address else "start Ray on this machine"
        parser.exit(1, f"{parser.prog}: error: cannot {where}: {error}\n")
    cpus = ray.cluster_resources().get("CPU", 0)
    if cpus < args.cpus_per_run:
        ray.shutdown()
        parser.exit(2, f"{parser.prog}: error: a run asks for {args.cpus_per_run} CPUs (--cpus-per-run) and "
                       f"Ray has {cpus:g}: no run could start\n")
    return ray


class Sweep:
    """The driver: submits the runs, retries failures from their saves, reports progress."""

    def __init__(self, ray, runs: list[SweepRun], states: dict[SweepRun, str], sweep_dir: Path, cpus_per_run: int,
                 max_retries: int, report_every: float, echo=print):
        self.ray, self.runs, self.sweep_dir = ray, runs, sweep_dir
        self.max_retries, self.report_every, self.echo = max_retries, report_every, echo
        self.task = ray.remote(num_cpus=cpus_per_run, max_retries=0)(train_in_worker)
        self.state = dict(states)
        self.failures, self.busy = Counter(), Counter()
        self.running: dict = {}  # task ref -> run
        self._log_size: dict[SweepRun, int] = {}

    def _threads(self, run: SweepRun) -> int:
        return int(json.loads(run.config_json)["num_threads"])

    def submit(self, run: SweepRun) -> None:
        log = run.log_path(self.sweep_dir)
        log.parent.mkdir(parents=True, exist_ok=True)
        self._log_size[run] = log.stat().st_size if log.exists() else 0
        ref = self.task.remote(str(run.run_dir(self.sweep_dir)), str(log), list(run.argv), run.resource_overrides(),
                               self._threads(run))
        self.running[ref] = run
        self.state[run] = "queued"

    def run(self) -> list[SweepRun]:
        """Train every run not finished; returns those that failed for good."""
        for run in self.runs:
            if self.state[run] != "finished":
                self.submit(run)
        last_report = time.monotonic()
        while self.running:
            done, _ = self.ray.wait(list(self.running), num_returns=1, timeout=self.report_every)
            for ref in done:
                self._finished(ref, self.running.pop(ref))
            if time.monotonic() - last_report >= self.report_every or not self.running:
                self.report()
                last_report = time.monotonic()
        return self.failed()

    def _finished(self, ref, run: SweepRun) -> None:
        log = run.log_path(self.sweep_dir)
        try:
            status = self.ray.get(ref)
        except self.ray.exceptions.RayError as error:  # the worker died, or its node
            status, why = None, f"its worker died ({type(error).__name__})"
        if status == RunBusy.EXIT_STATUS:
            self.busy[run] += 1
            if self.busy[run] > BUSY_RETRIES:
                self.state[run] = "failed"
                self.echo(f"{run.name}: another process kept training in its directory; left alone")
                return
            time.sleep(BUSY_RETRY_S)
            self.submit(run)
            return
        self.busy[run] = 0
        if status == 0 and self._finished_now(run):
            self.state[run] = "finished"
            self.echo(f"{run.name}: finished")
            return
        if status is not None:
            why = f"meta_train exited with status {status}" if status else "meta_train exited before the end"
        self.failures[run] += 1
        if self.failures[run] > self.max_retries:
            self.state[run] = "failed"
            self.echo(f"{run.name}: {why}; failed {self.failures[run]} times, given up (log: {log})")
            return
        self.echo(f"{run.name}: {why}; retry {self.failures[run]} of {self.max_retries}, from its last save "
                  f"(log: {log})")
        self.submit(run)

    def _finished_now(self, run: SweepRun) -> bool:
        return self._on_disk(run) == "finished"

    def _on_disk(self, run: SweepRun) -> str | None:
        """What its directory holds: a new, stopped or finished run; None (said) where it changed under the sweep."""
        try:
            return run_state(run, self.sweep_dir)
        except SweepError as error:
            self.echo(f"{run.name}: {error}")
            return None

    def failed(self) -> list[SweepRun]:
        return [run for run in self.runs if self.state[run] == "failed"]

    def stop(self) -> None:
        """Stop the running runs after their current iterations, saved; a second Ctrl-C stops at once.
        A run still waiting for a worker is only taken off the queue, and reported as its directory is."""
        waiting = sum(self._shown_state(run) == "queued" for run in self.running.values())
        self.echo(f"stopping {len(self.running) - waiting} run(s) after their current iterations, saved "
                  "(Ctrl-C again to stop at once, from their last saves)"
                  + (f"; {waiting} not started" if waiting else ""))
        for ref in self.running:
            self.ray.cancel(ref)
        self.ray.wait(list(self.running), num_returns=len(self.running), timeout=None)
        for run in self.running.values():  # one that started while the others stopped is stopped too
            self.state[run] = (self._on_disk(run) or "stopped") if self._shown_state(run) == "queued" else "stopped"

    def report(self) -> None:
        counts = Counter(self._shown_state(run) for run in self.runs)
        shown = [f"{counts[s]} {s}" for s in ("finished", "running", "queued", "stopped", "new", "failed")
                 if counts[s]]
        self.echo(f"sweep {self.sweep_dir}: " + ", ".join(shown))
        width = max(len(run.name) for run in self.runs)
        for run in self.runs:
            self.echo(f"  {run.name:<{width}}  {self._shown_state(run):<8}  {progress_summary(run, self.sweep_dir)}")

    def _shown_state(self, run: SweepRun) -> str:
        state = self.state[run]
        if state == "queued":  # a started task has written its header line to the run's log
            log = run.log_path(self.sweep_dir)
            if log.exists() and log.stat().st_size > self._log_size[run]:
                return "running"
        return state


def progress_summary(run: SweepRun, sweep_dir: Path) -> str:
    """Frames, iterations, the latest rate and the latest test return, from the run's progress.csv."""
    rows = read_rows(run.run_dir(sweep_dir))
    if not rows:
        return "no iteration logged yet"
    last = rows[-1]
    text = (f"{int(last['frames']):>12,} frames  iteration {last['iteration']}/{planned_iterations(_config(run))}"
            f"  {float(last['fps']):>7,.0f} frames/s")
    metric = headline_metric(rows)
    series = metric_series(rows, metric) if metric else []
    if series:
        text += f"  {metric} {series[-1][1]:.2f}"
    return text


def record_invocation(sweep_dir: Path, runs: list[SweepRun], argv: list[str], started: str, wall_s: float,
                      failed: list[SweepRun]) -> None:
    """Add this invocation (its command, wall time, outcome) and its runs to SWEEP_DIR/sweep.json."""
    path = sweep_dir / SWEEP_FILE
    record = json.loads(path.read_text()) if path.is_file() else {"runs": {}, "invocations": []}
    for run in runs:
        record["runs"][run.name] = {"label": run.label, "seed": run.seed, "argv": list(run.argv)}
    record["invocations"].append({"argv": argv, "started": started, "wall_s": round(wall_s, 1),
                                  "failed": [run.name for run in failed]})
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(record, indent=2))
    os.replace(partial, path)


def parse_arguments(argv=None):
    parser = argparse.ArgumentParser(prog="python -m training.sweep", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[5:]))
    parser.add_argument("sweep_dir", type=Path, metavar="SWEEP_DIR", help="directory of the sweep's runs")
    parser.add_argument("--env", dest="envs", action="append", required=True, metavar="ENV",
                        help="task distribution (repeatable)")
    parser.add_argument("--algorithm", dest="algorithms", nargs="+", default=["varibad"], metavar="ALGORITHM",
                        help=f"one or more of {', '.join(ALL_ALGORITHMS)} (default: varibad)")
    parser.add_argument("--table", choices=TABLES, help="Meta-World ML1's thesis table (meta_train --table)")
    parser.add_argument("--set", dest="fixed", action="append", default=[], metavar="KEY=VALUE",
                        help="a config field for every run (repeatable)")
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=VALUE",
                        help="one value of a swept config field (repeat for its values and for more fields)")
    parser.add_argument("--seeds", type=positive_int, default=1, help="seeds per config (default 1)")
    parser.add_argument("--first-seed", type=int, default=0, help="the first seed (default 0)")
    parser.add_argument("--cpus-per-run", type=positive_int, default=1,
                        help="CPUs each run asks Ray for, and its torch threads (default 1)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--cpus", type=positive_int,
                       help="CPUs of the local Ray instance (default: this machine's)")
    where.add_argument("--address", help="join this running Ray cluster (ray start --head prints it) instead")
    parser.add_argument("--max-retries", type=int, default=3,
                        help="times a crashed run is tried again from its last save (default 3)")
    parser.add_argument("--report-every", type=float, default=60.0, metavar="SECONDS",
                        help="seconds between progress tables (default 60)")
    parser.add_argument("--dry-run", action="store_true", help="list the runs and their state; start nothing")
    args = parser.parse_args(argv)
    if args.max_retries < 0 or not args.report_every > 0:
        parser.error("--max-retries must be at least 0 and --report-every positive")
    return parser, args


def main(argv=None) -> None:
    command = list(sys.argv[1:] if argv is None else argv)
    parser, args = parse_arguments(command)
    sweep_dir = args.sweep_dir.resolve()
    try:
        runs = expand(args.envs, args.algorithms, args.table, args.fixed, args.grid,
                      list(range(args.first_seed, args.first_seed + args.seeds)), args.cpus_per_run)
        states = {run: run_state(run, sweep_dir) for run in runs}
    except SweepError as error:
        parser.error(str(error))
    counts = Counter(states.values())
    print(f"{len(runs)} run(s) in {sweep_dir}: " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())))
    if args.dry_run:
        for run in runs:
            print(f"  {run.name}: {states[run]}")
        return
    if counts["finished"] == len(runs):
        print(f"nothing to train; aggregate with: python -m training.sweep_report {args.sweep_dir}")
        return
    started, start = _now(), time.monotonic()
    try:
        with RunLock(sweep_dir, doing="running this sweep"):
            ray = connect(args, parser)
            sweep = Sweep(ray, runs, states, sweep_dir, args.cpus_per_run, args.max_retries, args.report_every)
            stopped_by = []
            try:
                with stop_on_sigterm(stopped_by):
                    failed = sweep.run()
            except KeyboardInterrupt:
                try:
                    sweep.stop()
                except KeyboardInterrupt:
                    print("stopped at once: the runs go on from their last saves")
                sweep.report()
                record_invocation(sweep_dir, runs, command, started, time.monotonic() - start, sweep.failed())
                raise SystemExit(128 + (stopped_by or [signal.SIGINT])[0]) from None
            finally:
                ray.shutdown()
            record_invocation(sweep_dir, runs, command, started, time.monotonic() - start, failed)
    except RunBusy as error:
        parser.exit(RunBusy.EXIT_STATUS, f"{parser.prog}: error: {error}\n")
    print(f"{len(runs) - len(failed)} of {len(runs)} run(s) finished in {(time.monotonic() - start) / 60:.1f} min; "
          f"aggregate with: python -m training.sweep_report {args.sweep_dir}")
    if failed:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
