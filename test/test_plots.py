"""The ablation plot: several runs' held-out returns over frames in one figure."""
from __future__ import annotations

import csv

import pytest
from matplotlib import image

from training.plots import main


def fake_run(directory, evals):
    directory.mkdir()
    with open(directory / "progress.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, ["frames", "return/episode_1", "eval/episode_1"])
        writer.writeheader()
        for frames, value in evals:
            writer.writerow({"frames": frames, "return/episode_1": -1.0, "eval/episode_1": value})
    return directory


def test_compare_draws_every_run_and_refuses_a_run_without_evaluations(tmp_path, capsys):
    a = fake_run(tmp_path / "a", [(1000, 0.0), (2000, 5.0)])
    b = fake_run(tmp_path / "b", [(1000, 1.0), (2000, ""), (3000, 9.0)])
    main(["--compare", str(a), str(b), "--out", str(tmp_path / "curves.png")])
    assert capsys.readouterr().out.strip() == str(tmp_path / "curves.png")
    assert image.imread(tmp_path / "curves.png").shape[:2] == (400, 700)
    empty = fake_run(tmp_path / "empty", [(1000, "")])
    with pytest.raises(ValueError, match="empty has no held-out evaluations"):
        main(["--compare", str(a), str(empty), "--out", str(tmp_path / "other.png")])
    with pytest.raises(SystemExit):
        main(["--compare", str(a)])
