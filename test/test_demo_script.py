"""scripts/demo.sh as a user runs it: it refuses bad input before starting anything, ends within
seconds when a node fails, leaves no node behind, and records every step of the loop."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import time

import pytest

import conftest
from fastadapt_ros.recording import Recording

DEMO = conftest.ROOT / "scripts" / "demo.sh"


def run_demo(*args: str, timeout: float, **env: str) -> tuple[int, str, float]:
    """(exit status, output, seconds) of the demo; it must end within ``timeout`` and leave no process."""
    started = time.monotonic()
    # A session of its own: whatever it started is found (and, should the test fail, killed) by it.
    proc = subprocess.Popen([str(DEMO), *args], env={**os.environ, **env}, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        out = proc.communicate(timeout=timeout)[0]
        left = subprocess.run(["ps", "-s", str(proc.pid), "-o", "args="], capture_output=True, text=True).stdout
        assert not left, f"processes left behind:\n{left}"
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()
    return proc.returncode, out, time.monotonic() - started


@pytest.mark.parametrize("episodes", ["abc", "0", "-p"])
def test_episodes_that_are_not_a_positive_number_are_refused_before_anything_starts(episodes, ros_domain):
    status, out, _ = run_demo(episodes, timeout=30)
    assert status == 2
    assert out == (f"demo: EPISODES must be a whole number of at least 1, got '{episodes}'; "
                   "usage: scripts/demo.sh [EPISODES (default 4)] [extra sim_node --ros-args ...]\n")


def test_an_existing_recording_is_refused_before_anything_starts(ros_domain, tmp_path):
    earlier = tmp_path / "run.mcap"
    earlier.write_bytes(b"an earlier recording")
    status, out, _ = run_demo("1", timeout=30, RECORD=str(earlier))
    assert status == 1
    assert out == f"demo: {earlier} exists and a recording is never overwritten: remove it or choose another RECORD\n"
    assert earlier.read_bytes() == b"an earlier recording"


def test_a_sim_that_cannot_start_ends_the_demo_within_seconds(ros_domain):
    # The policy node is still importing when the sim gives up: it must be stopped all the same.
    status, out, seconds = run_demo("1", "-p", "episodes_per_task:=abc", timeout=40)
    assert status == 1 and seconds < 20, out
    assert "[sim_node]: cannot start: Trying to set parameter 'episodes_per_task' to 'abc'" in out
    assert "demo: sim_node ended (exit status 1) before the episodes were done; stopping the others" in out
    assert "Traceback" not in out


def test_the_recorded_multistage_demo_holds_every_step_and_explains_the_left_hand_tasks(ros_domain, tmp_path):
    # Seed 2 draws a right-hand task (G1 at (8, 2)), then a left-hand one (G1 at (6, 2)).
    path = tmp_path / "runs" / "demo.mcap"
    status, out, _ = run_demo("2", timeout=120, RECORD=str(path), DEMO_ENV="MultiStageGridworld")
    assert status == 0, out
    assert "note: where G1 is on the left (g1_x=+6)" in out and "-3.90 one step on G1" in out
    assert "(g1_x=+8, g1_y=+2, g2_x=+12, " in out and "over 50 steps, goals reached: G1, G2, G3" in out
    assert "(g1_x=+6, g1_y=+2, g2_x=+0, " in out and "return -3.90 over 50 steps, goals reached: G1\n" in out
    assert "reproduced: the recorded beliefs and actions" in out and "lacks" not in out
    rec = Recording.load(path)
    steps = list(range(102))  # two episodes of 50 steps, each with its reset observation
    assert [tr.step for _, tr in rec.transitions] == steps
    assert sorted(rec.actions) == sorted(rec.beliefs) == steps and rec.missing_steps() == {}


def test_the_chicken_demo_with_a_partner_node_plays_each_game_bayes_optimally(ros_domain):
    # Whatever type the sim draws, the partner node (T4T-2) is the other driver.
    status, out, _ = run_demo("2", timeout=90, DEMO_ENV="GameOfChicken", PARTNER="t4t-2", BELIEF_LOG_PERIOD="1")
    assert status == 0, out
    assert "[partner_node]: playing t4t-2 in GameOfChicken" in out
    assert out.count("episode 1/1: return 33.00 over 13 steps") == 2  # T4T-2's Bayes-optimal return, twice
    assert "belief mean" in out and re.search(r"partner moves: \d+ stale, \d+ for another stream and 0 refused", out)
