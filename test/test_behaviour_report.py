"""Classifying sparse-reward behaviour into the thesis's strategies (Treasure Mountain s1/s2, goal
stages, sparse CheetahDir's way out of the zone without reward)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib import image
import pytest

from training.behaviour_report import (
    MULTI_STAGE, SPARSE_CHEETAH, TREASURE_MOUNTAIN, main, multi_stage_stage, sparse_cheetah_exit,
    treasure_mountain_strategy,
)
from training.plots import plot_label


def segment(start, end, steps):
    return np.linspace(start, end, steps)


def test_treasure_mountain_strategies_from_paths():
    treasure = np.array([0.0, 1.0])  # the top of the circle, opposite the start
    up_the_mountain = np.concatenate((segment([0, -1], [0, 0], 11), segment([0, 0], treasure, 11)[1:]))
    strategy, top, found = treasure_mountain_strategy(up_the_mountain, treasure)
    assert strategy == TREASURE_MOUNTAIN[0] and 8 <= top <= 10 and 18 <= found <= 20  # within 0.1 of each
    angles = np.linspace(-np.pi / 2, np.pi / 2, 40)  # round the circle, from the bottom
    around = np.stack((np.cos(angles), np.sin(angles)), 1)
    strategy, top, found = treasure_mountain_strategy(around, treasure)
    assert strategy == TREASURE_MOUNTAIN[1] and top is None and found is not None and found > 30
    assert treasure_mountain_strategy(segment([0, -1], [0, 0], 11), treasure)[0] == TREASURE_MOUNTAIN[2]
    assert treasure_mountain_strategy(segment([0, -1], [1.2, -1.2], 11), treasure)[0] == TREASURE_MOUNTAIN[3]
    # The treasure reached first, the top afterwards: still s1.
    late_top = np.concatenate((around, segment(treasure, [0, 0], 11)))
    assert treasure_mountain_strategy(late_top, treasure)[0] == TREASURE_MOUNTAIN[1]


@pytest.mark.parametrize("rewards,stage", [
    ([0, -0.1, -0.1, 1.0, 1.0, -0.1, 10.0, -0.1, 100.0, 100.0], "G3 reached"),
    ([0, -0.1, 1.0, -0.1, 10.0, 10.0], "G2 reached"),
    ([0, -0.1, 1.0, 1.0, 1.0], "G1 reached"),
    ([0, -0.1, -0.1], "no goal"),
])
def test_multi_stage_goal_reached_from_rewards(rewards, stage):
    assert stage in MULTI_STAGE and multi_stage_stage(np.array(rewards)) == stage


@pytest.mark.parametrize("path,direction,behaviour", [
    ([0, 2, 4.9, 5.1, 9], 1, SPARSE_CHEETAH[0]),
    ([0, -3, -5.2, -9], -1, SPARSE_CHEETAH[0]),
    ([0, -3, -5.5, -2, 3, 5.5, 12], 1, SPARSE_CHEETAH[1]),  # wrong way, turned, out on the right side
    ([0, 5.5, 7, 2], -1, SPARSE_CHEETAH[2]),  # out the wrong side, back in, never out the other
    ([0, 4, -4, 5.0], 1, SPARSE_CHEETAH[3]),  # |x| = 5 is still inside
])
def test_sparse_cheetah_behaviour_from_where_the_zone_is_left(path, direction, behaviour):
    assert sparse_cheetah_exit(np.array(path, dtype=float), direction) == behaviour


@pytest.mark.parametrize("env_id", ["TreasureMountain", "MultiStageGridworld", "SparseHalfCheetahDir"])
def test_the_report_runs_on_a_checkpoint_and_draws_paths_where_it_can(tmp_path, capsys, env_id):
    from fastadapt_ros.make_checkpoint import main as make_checkpoint

    make_checkpoint(["--env", env_id, "--out", str(tmp_path / "agent.safetensors")])
    arguments = [str(tmp_path / "agent.safetensors"), "--tasks", "8", "--plot", str(tmp_path / "paths.png")]
    if env_id == "SparseHalfCheetahDir":
        with pytest.raises(SystemExit, match="--plot draws the checkpoints of one of"):
            main(arguments)
    else:
        main(arguments)
        assert image.imread(tmp_path / "paths.png").shape[1] > 1000  # six tasks side by side
    out = capsys.readouterr().out
    names = {"TreasureMountain": TREASURE_MOUNTAIN, "MultiStageGridworld": MULTI_STAGE,
             "SparseHalfCheetahDir": SPARSE_CHEETAH}[env_id]
    assert "8 held-out tasks" in out and all(name in out for name in names)


def test_plot_labels_name_the_run_and_its_frames_also_for_a_snapshot():
    assert plot_label(Path("runs/tm-8e7/agent.safetensors"), 80_000_000) == "tm-8e7\n8e7 frames"
    assert plot_label(Path("runs/tm-8e7/snapshots/agent-48640000.safetensors"), 48_640_000) == \
        "tm-8e7\n4.86e7 frames"
