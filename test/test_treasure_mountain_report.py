"""Classifying Treasure Mountain behaviour into the thesis's strategies s1 and s2."""
from __future__ import annotations

import numpy as np

from training.treasure_mountain_report import STRATEGIES, classify, main


def segment(start, end, steps):
    return np.linspace(start, end, steps)


def test_strategies_from_paths():
    treasure = np.array([0.0, 1.0])  # the top of the circle, opposite the start
    up_the_mountain = np.concatenate((segment([0, -1], [0, 0], 11), segment([0, 0], treasure, 11)[1:]))
    strategy, top, found = classify(up_the_mountain, treasure)
    assert strategy == STRATEGIES[0] and 8 <= top <= 10 and 18 <= found <= 20  # within 0.1 of each
    angles = np.linspace(-np.pi / 2, np.pi / 2, 40)  # round the circle, clockwise from the bottom
    around = np.stack((np.cos(angles), np.sin(angles)), 1)
    strategy, top, found = classify(around, treasure)
    assert strategy == STRATEGIES[1] and top is None and found is not None and found > 30
    assert classify(segment([0, -1], [0, 0], 11), treasure)[0] == STRATEGIES[2]
    assert classify(segment([0, -1], [1.2, -1.2], 11), treasure)[0] == STRATEGIES[3]
    # The treasure reached first, the top afterwards: still s1.
    assert classify(np.concatenate((around, segment(treasure, [0, 0], 11))), treasure)[0] == STRATEGIES[1]


def test_the_report_runs_on_a_checkpoint(tmp_path, capsys):
    from fastadapt_ros.make_checkpoint import main as make_checkpoint

    make_checkpoint(["--env", "TreasureMountain", "--out", str(tmp_path / "agent.safetensors")])
    main([str(tmp_path / "agent.safetensors"), "--tasks", "8", "--plot", str(tmp_path / "paths.png")])
    out = capsys.readouterr().out
    assert "8 held-out tasks" in out and all(name in out for name in STRATEGIES)
    assert (tmp_path / "paths.png").stat().st_size > 10_000
