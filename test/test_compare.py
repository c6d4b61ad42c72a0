"""``training.compare``: agents of different methods on the same tasks, their paired differences, plots
and one-line refusals."""
from __future__ import annotations

import re

import numpy as np
import pytest
from matplotlib import image

from fastadapt_ros.checkpoint import load_checkpoint, load_pearl_agent
from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
from training.compare import main
from training import evaluate
from training.pearl import posterior_sampling_rollout


def figures(text: str, agent: int) -> list[list[float]]:
    """The numbers on each episode line of agent ``agent``'s block (1-based) in the report."""
    block = text.split(f"[{agent}] ")[1].split("\n[")[0]
    return [[float(v) for v in re.findall(r"-?\d+\.\d+", line)] for line in block.splitlines() if "episode" in line
            and line.startswith("  ")]


def test_a_belief_agent_and_pearl_run_the_same_tasks_and_the_difference_is_paired(tmp_path, capsys):
    belief = make_untrained_checkpoint("HalfCheetahVel", tmp_path / "belief.safetensors", seed=1)
    pearl = make_untrained_checkpoint("HalfCheetahVel", tmp_path / "pearl.safetensors", algorithm="pearl")
    main([str(belief), str(pearl), "--tasks", "5", "--episodes", "2", "--seed", "4",
          "--plot-returns", str(tmp_path / "returns.png")])
    out = capsys.readouterr().out
    ours = evaluate.test_rollout(load_checkpoint(belief)[0], "HalfCheetahVel", 5, 2, 4, deterministic=True)
    theirs = posterior_sampling_rollout(load_pearl_agent(pearl)[0], "HalfCheetahVel", 5, 2, 4)
    np.testing.assert_array_equal(ours.tasks, theirs.tasks)  # the same draws, so a paired comparison holds
    assert len(np.unique(ours.tasks)) == 5
    first, second = figures(out, 1), figures(out, 2)
    for k in range(2):
        assert first[k][0] == pytest.approx(ours.returns[:, k].mean(), abs=0.006)
        assert second[k][0] == pytest.approx(theirs.returns[:, k].mean(), abs=0.006)
        difference = theirs.returns[:, k] - ours.returns[:, k]
        mean, low, high = second[k][3:6]
        assert mean == pytest.approx(difference.mean(), abs=0.006)
        # The paired interval is the differences' own, not one built from the two agents' intervals.
        assert high - low == pytest.approx(2 * 1.96 * difference.std(ddof=1) / np.sqrt(5), abs=0.02)
    assert image.imread(tmp_path / "returns.png").shape[2] in (3, 4)


def test_each_task_once_with_deterministic_belief_agents_is_exact(tmp_path, capsys):
    a = make_untrained_checkpoint("Gridworld", tmp_path / "a.safetensors", seed=0)
    b = make_untrained_checkpoint("Gridworld", tmp_path / "b.safetensors", seed=1)
    main([str(a), str(b), "--episodes", "2", "--labels", "seed 0", "seed 1"])
    out = capsys.readouterr().out
    assert "21 held-out" not in out and "each held-out task once" in out and "CI" not in out
    rollouts = [evaluate.test_rollout(load_checkpoint(path)[0], "Gridworld", None, 2, 0, deterministic=True)
                for path in (a, b)]
    second = figures(out, 2)
    for k in range(2):
        assert second[k] == pytest.approx([rollouts[1].returns[:, k].mean(),
                                           (rollouts[1].returns[:, k] - rollouts[0].returns[:, k]).mean()], abs=6e-4)
    assert out.count("[2] seed 1 (") == 1


def test_posterior_sampling_and_a_belief_agent_draw_their_paths_on_the_sparse_semicircle(tmp_path, capsys):
    belief = make_untrained_checkpoint("SparsePointRobot", tmp_path / "belief.safetensors")
    pearl = make_untrained_checkpoint("SparsePointRobot", tmp_path / "pearl.safetensors", algorithm="pearl")
    main([str(belief), str(pearl), "--tasks", "4", "--episodes", "3", "--plot-paths", str(tmp_path / "paths.png")])
    assert capsys.readouterr().out.strip().endswith("paths.png")
    assert image.imread(tmp_path / "paths.png").shape[2] in (3, 4)


def refusal(capsys, argv) -> str:
    with pytest.raises(SystemExit) as exit:
        main([str(a) for a in argv])
    assert exit.value.code == 2
    return capsys.readouterr().err.strip().splitlines()[-1]


def test_what_cannot_be_compared_is_refused_in_one_line_and_nothing_is_written(tmp_path, capsys):
    cheetah = make_untrained_checkpoint("HalfCheetahVel", tmp_path / "cheetah.safetensors")
    grid = make_untrained_checkpoint("Gridworld", tmp_path / "grid.safetensors")
    cavia = make_untrained_checkpoint("HalfCheetahVel", tmp_path / "cavia.safetensors", algorithm="cavia")
    assert "compare agents of one environment" in refusal(capsys, [cheetah, grid])
    assert "adapts by gradient steps" in refusal(capsys, [cheetah, cavia])
    assert "--plot-paths draws agents of" in refusal(capsys, [cheetah, "--plot-paths", tmp_path / "p.png"])
    assert "1 labels for 2 checkpoints" in refusal(capsys, [cheetah, cheetah, "--labels", "one"])
    assert "no finite task set" in refusal(capsys, [cheetah, "--each-task"])
    assert "no such checkpoint file" in refusal(capsys, [cheetah, tmp_path / "missing.safetensors"])
    kept = tmp_path / "kept.png"
    kept.write_bytes(b"a plot from before")
    assert "exists" in refusal(capsys, [cheetah, "--plot-returns", kept])
    assert "is not a directory" in refusal(capsys, [cheetah, "--plot-returns", tmp_path / "no" / "r.png"])
    assert "not .pngx" in refusal(capsys, [cheetah, "--plot-returns", tmp_path / "r.pngx"])
    point = make_untrained_checkpoint("SparsePointRobot", tmp_path / "point.safetensors")
    same = ["--plot-returns", tmp_path / "p.png", "--plot-paths", tmp_path / "p.png"]
    assert "name the same file" in refusal(capsys, [point, *same])
    assert "give --plot-paths FILE" in refusal(capsys, [point, "--path-episodes", "2"])
    assert kept.read_bytes() == b"a plot from before"
    assert not (tmp_path / "p.png").exists()
