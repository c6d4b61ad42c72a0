"""The nodes as processes (`python -m ...`; `ros2 run` runs the same main): a bad start says why in one
line and exits 1; Ctrl-C or SIGTERM stops them cleanly, their last log lines on /rosout."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading

import pytest
import torch
from mcap.reader import make_reader

import conftest
from sim_bridge.registry import ENV_IDS

ROSOUT_FAILURE = "Failed to publish log message to rosout"


def run_node(module: str, *ros_args: str, cwd=None) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(conftest.ROOT), "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", module, "--ros-args", *ros_args], env=env, cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def refusal(module: str, *ros_args: str) -> str:
    """The output of a node that must refuse to start: its one line, after checking it exits 1."""
    proc = run_node(module, *ros_args)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 1 and "Traceback" not in out, out
    (line,) = out.splitlines()
    return line


def test_sim_node_with_an_unknown_env_lists_the_envs_in_one_line(ros_domain):
    line = refusal("sim_bridge.sim_node", "-p", "env:=NoSuchEnv")
    assert "[sim_node]: cannot start: unknown env 'NoSuchEnv'; choose one of Gridworld, " in line
    assert all(env_id in line for env_id in ENV_IDS)


def test_sim_node_with_a_parameter_of_the_wrong_type_says_so_in_one_line(ros_domain):
    line = refusal("sim_bridge.sim_node", "-p", "max_episodes:=abc")
    assert "[sim_node]: cannot start: Trying to set parameter 'max_episodes' to 'abc'" in line


def test_recorder_node_refuses_an_existing_output_in_one_line(ros_domain, tmp_path):
    path = tmp_path / "run.mcap"
    path.write_bytes(b"an earlier recording")
    line = refusal("fastadapt_ros.recorder_node", "-p", f"output:={path}")
    assert line.endswith(f"[recorder_node]: cannot start: {path} exists: a recording is never overwritten; "
                         "give another output")
    assert path.read_bytes() == b"an earlier recording"


class MarkerPayload:
    """Unpickling it creates the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_policy_node_refuses_a_pickled_checkpoint_in_one_line_without_running_it(ros_domain, tmp_path):
    marker, path = tmp_path / "pwned", tmp_path / "agent.safetensors"
    torch.save({"weights": MarkerPayload(marker)}, path)  # a zip archive holding the pickle
    line = refusal("fastadapt_ros.policy_node", "-p", f"checkpoint:={path}")
    assert f"[policy_node]: cannot start: {path}: a zip archive holding a pickle " in line
    assert not marker.exists()


@pytest.mark.parametrize("module, started, stopped, signum", [
    pytest.param("sim_bridge.sim_node", "waiting for actions", "stopping: 0 actions applied", signal.SIGINT,
                 id="sim_node-SIGINT"),
    pytest.param("fastadapt_ros.policy_node", "loaded ", None, signal.SIGINT, id="policy_node-SIGINT"),
    pytest.param("fastadapt_ros.recorder_node", "recording /transition", "wrote 0 messages", signal.SIGINT,
                 id="recorder_node-SIGINT"),
    pytest.param("fastadapt_ros.recorder_node", "recording /transition", "wrote 0 messages", signal.SIGTERM,
                 id="recorder_node-SIGTERM"),
])
def test_a_signal_stops_a_node_cleanly_without_a_rosout_error(ros_domain, tmp_path, module, started, stopped,
                                                              signum):
    recording = tmp_path / "run.mcap"
    proc = run_node(module, *(("-p", f"output:={recording}") if "recorder" in module else ()))
    try:
        seen = []
        for line in proc.stdout:  # until the node says it is up (or dies)
            seen.append(line)
            if started in line:
                break
        assert started in seen[-1], "".join(seen)
        proc.send_signal(signum)
        out = proc.communicate(timeout=20)[0]
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, out
    assert ROSOUT_FAILURE not in out and "Traceback" not in out, out
    assert stopped is None or stopped in out, out
    if "recorder" in module:  # closed with its summary
        with open(recording, "rb") as f:
            assert make_reader(f).get_summary() is not None


def test_a_recorder_told_to_wait_for_no_publisher_records_transition_at_once(ros_domain, tmp_path):
    proc = run_node("fastadapt_ros.recorder_node", "-p", f"output:={tmp_path / 'run.mcap'}",
                    "-p", "wait_for_publishers:=[]")
    try:
        first = proc.stdout.readline()
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=20)
    finally:
        proc.kill()
        proc.wait()
    assert first.endswith(f"/diagnostics to {tmp_path / 'run.mcap'}\n"), first  # not "; /transition once ..."


@pytest.mark.parametrize("module, started", [("sim_bridge.sim_node", "waiting for actions"),
                                             ("fastadapt_ros.policy_node", "loaded ")])
def test_a_misspelt_parameter_is_named_in_a_warning_not_silently_dropped(ros_domain, module, started):
    # rclpy drops an override of a parameter the node never declares: `checkpont:=...` would leave the
    # default checkpoint acting without a word.
    proc = run_node(module, "-p", "checkpont:=elsewhere.safetensors", "-p", "seed:=3")
    watchdog = threading.Timer(30, proc.kill)  # a node that will not stop fails the test, not hangs it
    watchdog.start()
    try:
        seen = []
        for line in proc.stdout:  # to the end, through this one reader: a second one would lose what it holds
            seen.append(line)
            if started in line:
                proc.send_signal(signal.SIGINT)
        out = "".join(seen)
    finally:
        watchdog.cancel()
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, out
    warnings = [line for line in out.splitlines() if "checkpont" in line]
    assert len(warnings) == 1, out
    (warning,) = warnings
    assert "[WARN]" in warning and "ignoring -p checkpont: not a parameter of this node" in warning, warning
    assert "seed" in warning.split("its parameters: ")[1]  # it lists the node's own, to spot the right name
    assert sum("ignoring" in line for line in out.splitlines()) == 1  # seed is declared: no word of it
