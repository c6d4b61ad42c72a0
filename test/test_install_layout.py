"""``colcon build`` installs the package where ``ros2 run`` looks, and pip installs it too."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import sysconfig
import threading
from pathlib import Path

import pytest
from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ["setup.py", "setup.cfg", "package.xml", "resource", "fastadapt_ros", "sim_bridge",
           "training", "checkpoints", "config"]


def copy_sources(dst: Path) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for name in SOURCES:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dst / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(src, dst / name)
    return dst


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory):
    """``colcon build`` of the package in a fresh workspace; returns the package's install prefix."""
    workspace = tmp_path_factory.mktemp("ws")
    copy_sources(workspace / "src" / "fastadapt_ros")
    colcon = Path(sys.executable).with_name("colcon")
    build = subprocess.run([str(colcon), "build", "--event-handlers", "console_direct-"], cwd=workspace,
                           capture_output=True, text=True)
    assert build.returncode == 0, build.stdout + build.stderr
    return workspace / "install" / "fastadapt_ros"


def site_packages(prefix: Path) -> Path:
    return Path(sysconfig.get_path("purelib", vars={"base": str(prefix), "platbase": str(prefix)}))


def test_executables_and_ament_index_where_ros2_run_looks(colcon_install):
    prefix = colcon_install
    for exe in ("policy_node", "sim_node", "partner_node", "recorder_node", "make_checkpoint", "replay",
                "recording_report"):
        path = prefix / "lib" / "fastadapt_ros" / exe
        assert path.is_file() and os.access(path, os.X_OK), path
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "fastadapt_ros").is_file()
    assert (prefix / "share" / "fastadapt_ros" / "package.xml").is_file()
    assert (prefix / "share" / "fastadapt_ros" / "checkpoints" / "HalfCheetahDir-varibad.safetensors").is_file()
    assert (prefix / "share" / "fastadapt_ros" / "config" / "fastdds_fast_discovery.xml").is_file()
    for package in ("fastadapt_ros", "sim_bridge", "training"):
        assert (site_packages(prefix) / package / "__init__.py").is_file()


@pytest.mark.parametrize("executable", ["policy_node", "sim_node", "partner_node", "recorder_node"])
def test_installed_nodes_start_with_their_defaults_and_stop_on_ctrl_c(colcon_install, ros_domain, executable,
                                                                     tmp_path):
    prefix = colcon_install
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    checkpoint = prefix / "share" / "fastadapt_ros" / "checkpoints" / "HalfCheetahDir-varibad.safetensors"
    expected = {"policy_node": f"loaded {checkpoint}", "sim_node": "HalfCheetahDir (stream ",
                "partner_node": "playing t4t-1 in GameOfChicken", "recorder_node": f"to {tmp_path}/fastadapt_"}
    # As `ros2 run fastadapt_ros <executable>` in a shell that sourced the workspace.
    command = f"source {prefix.parent / 'setup.bash'} && exec {prefix / 'lib' / 'fastadapt_ros' / executable}"
    proc = subprocess.Popen(["bash", "-c", command], env=env, cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    up_or_killed = threading.Timer(60, proc.kill)  # a node that never says it is up must not hang the suite
    up_or_killed.start()
    try:
        seen = []
        for line in proc.stdout:  # until the node says it is up (or dies)
            seen.append(line)
            if expected[executable] in line:
                break
        assert expected[executable] in seen[-1], "".join(seen)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0, proc.stdout.read()
        if executable == "recorder_node":  # Ctrl-C closed the recording with its summary
            (recording,) = tmp_path.glob("fastadapt_*.mcap")
            with open(recording, "rb") as f:
                assert make_reader(f).get_summary() is not None
    finally:
        up_or_killed.cancel()
        proc.kill()
        proc.wait()


def test_pip_installs_it_too(tmp_path):
    src = copy_sources(tmp_path / "src")
    target = tmp_path / "target"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                    "--no-index", "--target", str(target), str(src)], check=True, capture_output=True, text=True)
    assert (target / "fastadapt_ros" / "policy_node.py").is_file()
    assert (target / "sim_bridge" / "sim_node.py").is_file()
