"""Seed sweeps on Ray (``training.sweep``) and their aggregation (``training.sweep_report``): a
local sweep finishes and a re-run skips it, a killed worker's run resumes from its save, Ray
listens and talks on loopback only, and a user's mistake is one line."""
from __future__ import annotations

import ipaddress
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from training import sweep, sweep_report
from training.config import default_config
from training.run_control import RunLock
from training.run_progress import read_rows
from training.training_state import saved_counters

ROOT = Path(__file__).resolve().parents[1]
#: Runs of a few seconds: 120 frames an iteration, a save after each.
TINY = ["ppo.num_processes=2", "ppo.num_steps=60", "log_interval=1", "eval_interval=2", "save_period_s=0"]


def sweep_command(sweep_dir: Path, frames: int, *extra: str) -> list[str]:
    return [sys.executable, "-m", "training.sweep", str(sweep_dir), "--env", "Gridworld", "--cpus", "2",
            "--report-every", "1", *[a for item in TINY + [f"num_frames={frames}"] for a in ("--set", item)], *extra]


#: Runs a command with SIGINT ignored, as a shell starts a background job (``&``, nohup).
IN_THE_BACKGROUND = [sys.executable, "-c", "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                     "os.execv(sys.argv[1], sys.argv[1:])"]


def start_sweep(command: list[str], out: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(IN_THE_BACKGROUND + command, cwd=ROOT, env=env, stdout=open(out, "w"),
                            stderr=subprocess.STDOUT, start_new_session=True)


def driver_running(driver: subprocess.Popen, seconds: float) -> bool:
    """Wait on the driver for up to ``seconds``; whether it is still running."""
    try:
        driver.wait(timeout=seconds)
        return False
    except subprocess.TimeoutExpired:
        return True


def wait_for(predicate, what: str, driver: subprocess.Popen, out: Path, timeout: float = 120) -> None:
    """Until ``predicate`` holds, waiting on the driver between looks: it fails at once if the driver ends."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline or not driver_running(driver, 0.2):
            pytest.fail(f"no {what} while the sweep ran ({timeout:.0f} s at most): {out.read_text()}")


def descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found | {pid}


def _address(hex_address: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    host = bytes.fromhex(hex_address.split(":")[0])
    if len(host) == 4:
        return ipaddress.IPv4Address(host[::-1])
    return ipaddress.IPv6Address(b"".join(host[i:i + 4][::-1] for i in range(0, 16, 4)))


def inet_sockets(pids: set[int]) -> list[tuple[str, str]]:
    """(local, remote) addresses of the IP sockets these processes hold."""
    inodes = set()
    for pid in pids:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                target = os.readlink(fd)
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:
            continue  # the process ended
    sockets = []
    for table in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[9] in inodes:
                sockets.append((fields[1], fields[2]))
    return sockets


def loopback_only(sockets: list[tuple[str, str]]) -> list[str]:
    """The addresses among ``sockets`` that are neither loopback nor (for the remote end) unset."""
    wrong = []
    for local, remote in sockets:
        local_ip, remote_ip = _address(local), _address(remote)
        mapped = lambda ip: getattr(ip, "ipv4_mapped", None) or ip  # noqa: E731
        if not mapped(local_ip).is_loopback:
            wrong.append(f"listening or bound on {local_ip}")
        if not (mapped(remote_ip).is_loopback or remote_ip.is_unspecified):
            wrong.append(f"connected to {remote_ip}")
    return wrong


def test_a_local_sweep_of_two_configs_by_two_seeds_finishes_on_loopback_and_a_rerun_skips_it(tmp_path):
    sweep_dir, out = tmp_path / "sweep", tmp_path / "sweep.out"
    command = sweep_command(sweep_dir, 480, "--grid", "vae.lr=0.001", "--grid", "vae.lr=0.0003", "--seeds", "2")
    driver = start_sweep(command, out)
    seen = []
    while driver.poll() is None:
        seen += inet_sockets(descendants(driver.pid))
        driver_running(driver, 0.2)
    log = out.read_text()
    assert driver.returncode == 0, log
    assert seen, "the sweep's Ray processes held no IP sockets: the check looked at nothing"
    assert loopback_only(seen) == []
    labels = ["Gridworld-varibad-vae.lr=0.001", "Gridworld-varibad-vae.lr=0.0003"]
    for label in labels:
        for seed in (0, 1):
            run_dir = sweep_dir / label / f"seed{seed}"
            config = json.loads((run_dir / "config.json").read_text())
            lr = float(label.split("=")[-1])
            assert (config["seed"], config["vae"]["lr"], config["num_threads"]) == (seed, lr, 1)
            assert saved_counters(run_dir / "training_state.safetensors")["iteration"] == 4
            assert (run_dir / "agent.safetensors").is_file() and f"{label}/seed{seed}: finished" in log
    agents = {path: path.stat().st_mtime_ns for path in sweep_dir.rglob("agent.safetensors")}

    rerun = subprocess.run(command, cwd=ROOT, capture_output=True, text=True,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert rerun.returncode == 0 and "4 run(s) in" in rerun.stdout and ": 4 finished" in rerun.stdout
    assert "nothing to train" in rerun.stdout
    assert {path: path.stat().st_mtime_ns for path in sweep_dir.rglob("agent.safetensors")} == agents
    assert json.loads((sweep_dir / "sweep.json").read_text())["invocations"][0]["failed"] == []

    report = subprocess.run([sys.executable, "-m", "training.sweep_report", str(sweep_dir), "--compare", *labels],
                            cwd=ROOT, capture_output=True, text=True)
    assert report.returncode == 0, report.stderr
    configs, metrics = sweep_report.load_sweep(sweep_dir, None)
    assert metrics == {label: "eval/episode_1" for label in labels} and sorted(configs) == sorted(labels)
    for label in labels:
        assert f"{label}: eval/episode_1, seeds 0, 1" in report.stdout
        assert [frames for frames, *_ in sweep_report.curve(configs[label])] == [240, 480]
    assert (sweep_dir / "sweep_report.png").stat().st_size > 0


def test_a_run_whose_worker_is_killed_resumes_from_its_training_state(tmp_path):
    sweep_dir, out = tmp_path / "sweep", tmp_path / "sweep.out"
    run_dir = sweep_dir / "Gridworld-varibad" / "seed0"
    driver = start_sweep(sweep_command(sweep_dir, 120 * 60), out)
    state = run_dir / "training_state.safetensors"
    try:
        wait_for(lambda: state.is_file() and saved_counters(state)["iteration"] >= 3, "save", driver, out)
        child = next(pid for pid in descendants(driver.pid)
                     if b"training.sweep_child" in Path(f"/proc/{pid}/cmdline").read_bytes())
        worker = int(Path(f"/proc/{child}/stat").read_text().rsplit(")", 1)[1].split()[1])
        os.kill(worker, signal.SIGKILL)
        assert driver.wait(timeout=180) == 0, out.read_text()
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
    assert "Gridworld-varibad/seed0: its worker died" in out.read_text()
    run_log = (sweep_dir / "Gridworld-varibad" / "seed0.log").read_text()
    resumed = re.search(r"resuming \S+ at iteration (\d+)", run_log)
    assert resumed and int(resumed[1]) >= 3  # from its save, not from scratch
    iterations = [int(line.split(",")[0]) for line in (run_dir / "progress.csv").read_text().splitlines()[1:]]
    assert iterations == list(range(1, 61))  # every iteration once: nothing lost, nothing twice
    assert saved_counters(run_dir / "training_state.safetensors")["iteration"] == 60


def test_sigterm_stops_a_background_sweep_with_its_runs_saved_and_the_same_command_continues_it_or_a_carry(
        tmp_path):
    sweep_dir, out = tmp_path / "sweep", tmp_path / "sweep.out"
    run_dir = sweep_dir / "Gridworld-varibad" / "seed0"
    command = sweep_command(sweep_dir, 120 * 60, "--set", "save_period_s=3600")  # no save but the stop's
    driver = start_sweep(command, out)
    try:
        wait_for(lambda: len(read_rows(run_dir)) >= 3, "third iteration", driver, out)
        driver.send_signal(signal.SIGTERM)
        assert driver.wait(timeout=120) == 128 + signal.SIGTERM, out.read_text()
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
    saved = saved_counters(run_dir / "training_state.safetensors")["iteration"]
    assert saved >= 3 and "stopped by SIGTERM" in (run_dir.parent / "seed0.log").read_text()
    assert "1 stopped" in out.read_text()
    # Carried to another machine without its buffers (training.carry_run SWEEP_DIR), it goes on there too.
    from training import carry_run

    carried = tmp_path / "carried"
    carry_run.main([str(sweep_dir), str(carried)])
    assert (carried / sweep.SWEEP_FILE).read_text() == (sweep_dir / sweep.SWEEP_FILE).read_text()
    assert (carried / "Gridworld-varibad" / "seed0.log").read_text() == (run_dir.parent / "seed0.log").read_text()
    assert saved_counters(carried / "Gridworld-varibad" / "seed0" / "training_state.safetensors")["iteration"] == saved
    for where, run in ((carried, carried / "Gridworld-varibad" / "seed0"), (sweep_dir, run_dir)):
        again = subprocess.run([str(where) if arg == str(sweep_dir) else arg for arg in command], cwd=ROOT,
                               capture_output=True, text=True,
                               env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)})
        assert again.returncode == 0 and "1 stopped" in again.stdout, again.stdout
        assert f"resuming {run} at iteration {saved}," in (run.parent / "seed0.log").read_text()
        assert [int(row["iteration"]) for row in read_rows(run)] == list(range(1, 61))


class QueueOnlyRay:
    """Ray as the driver sees it while its tasks wait for CPUs: submitted, cancelled, none started."""

    def remote(self, **options):
        return lambda function: type("Task", (), {"remote": staticmethod(lambda *args: object())})

    def cancel(self, ref):
        pass

    def wait(self, refs, num_returns, timeout):
        return refs, []


def test_a_stop_counts_only_the_runs_that_started_and_reports_the_others_as_their_directories_are(tmp_path):
    runs = sweep.expand(["Gridworld"], ["varibad"], None, [], [], [0, 1, 2], cpus_per_run=1)
    said = []
    driver = sweep.Sweep(QueueOnlyRay(), runs, {run: "new" for run in runs}, tmp_path, cpus_per_run=1,
                         max_retries=0, report_every=60, echo=said.append)
    for run in runs:
        driver.submit(run)
    runs[0].log_path(tmp_path).write_text("--- started\n")  # a worker took seed 0 up; 1 and 2 still wait
    driver.stop()
    assert said == ["stopping 1 run(s) after their current iterations, saved (Ctrl-C again to stop at once, "
                    "from their last saves); 2 not started"]
    assert [driver.state[run] for run in runs] == ["stopped", "new", "new"]
    driver.report()
    assert said[1] == f"sweep {tmp_path}: 1 stopped, 2 new"


def test_the_sweep_expands_env_algorithm_grid_and_seeds_into_run_directories():
    runs = sweep.expand(["Gridworld"], ["varibad", "rl2"], None, ["num_frames=480"],
                        ["ppo.lr=0.001", "vae.lr=0.01", "ppo.lr=0.0003"], [3, 4], cpus_per_run=2)
    assert [run.name for run in runs] == [
        f"Gridworld-{algorithm}-ppo.lr={lr}-vae.lr=0.01/seed{seed}"
        for algorithm in ("varibad", "rl2") for lr in ("0.001", "0.0003") for seed in (3, 4)]
    configs = [json.loads(run.config_json) for run in runs]
    assert {(c["algorithm"], c["ppo"]["lr"], c["vae"]["lr"], c["seed"], c["num_threads"], c["num_frames"])
            for c in configs} == {(a, lr, 0.01, s, 2, 480) for a in ("varibad", "rl2") for lr in (1e-3, 3e-4)
                                  for s in (3, 4)}
    assert len({run.config_json for run in runs}) == 8
    explicit = sweep.expand(["Gridworld"], ["varibad"], None, ["num_threads=1"], [], [0], cpus_per_run=2)
    assert json.loads(explicit[0].config_json)["num_threads"] == 1  # the user's choice stands


@pytest.mark.parametrize("extra,message", [
    (["--set", "nosuchkey=1"], "Gridworld-varibad: unknown config field 'nosuchkey'"),
    (["--grid", "ppo.lr"], "--grid 'ppo.lr' is not of the form KEY=VALUE"),
    (["--grid", "ppo.lr=1", "--grid", "ppo.lr=1"], "--grid 'ppo.lr=1' is given twice"),
    (["--set", "seed=3"], "the sweep sets each run's seed: give --seeds and --first-seed"),
    (["--algorithm", "nosuch"], "unknown algorithm 'nosuch'"),
    (["--seeds", "0"], "argument --seeds: must be at least 1, got 0"),
])
def test_a_mistake_on_the_sweep_command_line_is_one_line_and_starts_nothing(extra, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as stopped:
        sweep.main([str(tmp_path / "sweep"), "--env", "Gridworld", *extra])
    err = capsys.readouterr().err
    assert stopped.value.code == 2 and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("python -m training.sweep: error: ")
    assert message in err.strip().splitlines()[-1]
    assert not (tmp_path / "sweep").exists()


def test_a_sweep_refuses_a_run_directory_of_another_config_and_a_second_driver(tmp_path, capsys):
    run = sweep.expand(["Gridworld"], ["varibad"], None, ["num_frames=480"], [], [0], cpus_per_run=1)[0]
    run_dir = run.run_dir(tmp_path)
    run_dir.mkdir(parents=True)
    other = json.loads(run.config_json)
    other["num_frames"], other["ppo"]["lr"] = 960, 0.5
    (run_dir / "config.json").write_text(json.dumps(other))
    with pytest.raises(sweep.SweepError, match=r"holds a run of another config \(num_frames, ppo.lr differ\)"):
        sweep.run_state(run, tmp_path)
    assert json.loads((run_dir / "config.json").read_text()) == other  # untouched
    other = {**json.loads(run.config_json), "num_threads": 2}  # how it used a machine, not what it learns
    (run_dir / "config.json").write_text(json.dumps(other))
    assert sweep.run_state(run, tmp_path) == "new"
    assert run.resource_overrides() == ["num_threads=1", "env_threads=1", "rollout_workers=0"]
    (run_dir / "config.json").unlink()
    with RunLock(tmp_path, doing="running this sweep"):
        with pytest.raises(SystemExit) as stopped:
            sweep.main([str(tmp_path), "--env", "Gridworld", "--set", "num_frames=480"])
    assert stopped.value.code == 75
    assert "another process is running this sweep in" in capsys.readouterr().err


def test_the_documented_cluster_config_is_one_ray_up_accepts():
    import jsonschema
    import yaml
    from ray.autoscaler._private.util import prepare_config, validate_config

    config = yaml.safe_load((ROOT / "docs" / "ray_cluster.yaml").read_text())
    validate_config(prepare_config(config))
    assert any("ray start --head" in command and "--disable-usage-stats" in command
               for command in config["head_start_ray_commands"])
    with pytest.raises(jsonschema.ValidationError):  # the check reads the file: a misspelt key fails it
        validate_config(prepare_config({**config, "setup_comands": config["setup_commands"]}))


def write_progress(run_dir: Path, columns: list[str], rows: list[list]) -> None:
    run_dir.mkdir(parents=True)
    lines = [",".join(["iteration", "frames", "wall_s", *columns])]
    lines += [",".join(str(v) for v in [i + 1, frames, 60.0 * (i + 1), *values]) for i, (frames, *values) in
              enumerate(rows)]
    (run_dir / "progress.csv").write_text("\n".join(lines) + "\n")


def test_the_report_aggregates_each_configs_own_metric_across_seeds_and_pairs_only_like_with_like(tmp_path):
    from scipy import stats

    for seed, values in enumerate([(1.0, 4.0), (2.0, 6.0), (3.0, 11.0)]):
        write_progress(tmp_path / "Nav-varibad" / f"seed{seed}", ["eval/episode_1"],
                       [[100, values[0]], [150, ""], [200, values[1]]])
    write_progress(tmp_path / "Nav-cavia" / "seed0", ["eval/after_0_steps", "eval/after_1_steps"], [[100, -5, -2]])
    configs, metrics = sweep_report.load_sweep(tmp_path, None)
    assert metrics == {"Nav-cavia": "eval/after_1_steps", "Nav-varibad": "eval/episode_1"}
    frames, mean, low, high, seeds = sweep_report.curve(configs["Nav-varibad"]).T
    half = stats.t.ppf(0.975, 2) * np.std([4.0, 6.0, 11.0], ddof=1) / np.sqrt(3)
    assert list(frames) == [100, 200] and list(seeds) == [3, 3] and mean[1] == pytest.approx(7.0)
    assert (low[1], high[1]) == pytest.approx((7.0 - half, 7.0 + half))
    assert sweep_report.finals(configs["Nav-cavia"]) == {0: (100, -2.0)}
    with pytest.raises(ValueError, match="give both one --metric"):
        sweep_report.paired_seeds("Nav-varibad", "Nav-cavia", configs, metrics)
    assert sweep_report.paired_seeds("Nav-varibad", "Nav-varibad", configs, metrics) == [0, 1, 2]


def test_the_paired_comparison_prints_each_seeds_difference_its_t_interval_and_the_seeds_above(tmp_path):
    from scipy import stats

    for label, finals in (("A", (5.0, 9.0, 4.0, 7.0)), ("B", (3.0, 9.5, 1.0, 4.0))):
        for seed, final in enumerate(finals):
            write_progress(tmp_path / label / f"seed{seed}", ["eval/episode_1"], [[100, 0.0], [200, final]])
    write_progress(tmp_path / "B" / "seed7", ["eval/episode_1"], [[200, 100.0]])  # no partner: left out
    configs, metrics = sweep_report.load_sweep(tmp_path, None)
    seeds = sweep_report.paired_seeds("A", "B", configs, metrics)
    assert seeds == [0, 1, 2, 3]
    lines = []
    sweep_report.compare("A", "B", seeds, configs, echo=lines.append)
    differences = np.array([2.0, -0.5, 3.0, 3.0])
    half = stats.t.ppf(0.975, 3) * differences.std(ddof=1) / 2
    assert lines[1] == "  per seed: +2.000, -0.500, +3.000, +3.000"
    assert lines[2] == (f"  mean difference {differences.mean():.3f}  95% CI [{differences.mean() - half:.3f}, "
                        f"{differences.mean() + half:.3f}] over 4 seed(s); A above on 3 of 4")


def test_a_config_of_one_seed_is_reported_without_an_interval_rather_than_nan(tmp_path):
    write_progress(tmp_path / "A" / "seed0", ["eval/episode_1"], [[100, -5.0], [200, -2.5]])
    configs, metrics = sweep_report.load_sweep(tmp_path, None)
    lines = []
    sweep_report.report_config("A", configs["A"], metrics["A"], echo=lines.append)
    assert not any("nan" in line for line in lines)
    assert lines[3:6] == ["           200     -2.500             no interval  1",
                          "  last evaluation per seed: seed 0 -2.500 (200 frames)",
                          "  last evaluations: -2.500 on one seed: no interval across seeds"]


def test_the_progress_line_gives_frames_iterations_rate_and_the_latest_test_return(tmp_path):
    run = sweep.expand(["Gridworld"], ["varibad"], None, ["num_frames=4800"], [], [0], cpus_per_run=1)[0]
    assert sweep.progress_summary(run, tmp_path) == "no iteration logged yet"
    write_progress(run.run_dir(tmp_path), ["fps", "eval/episode_1"], [[1200, 900.0, -3.5], [2400, 1100.0, ""]])
    ppo = default_config("Gridworld").ppo
    planned = math.ceil(4800 / (ppo.num_processes * ppo.num_steps))
    assert sweep.progress_summary(run, tmp_path) == \
        f"       2,400 frames  iteration 2/{planned}    1,100 frames/s  eval/episode_1 -3.50"
