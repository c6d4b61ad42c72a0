"""The ablation plot: several runs' held-out returns over frames in one figure."""
from __future__ import annotations

import csv

import numpy as np
import pytest
from matplotlib import image

from training import plots
from training.plots import main


def fake_run(directory, evals, success=False):
    directory.mkdir()
    with open(directory / "progress.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, ["frames", "return/episode_1", "eval/episode_1", "eval/success_1"])
        writer.writeheader()
        for frames, value in evals:
            writer.writerow({"frames": frames, "return/episode_1": -1.0, "eval/episode_1": value,
                             "eval/success_1": 0.5 if success and value != "" else ""})
    return directory


def refusal(argv, capsys) -> str:
    """The one line a refused ``--compare`` prints."""
    with pytest.raises(SystemExit) as stopped:
        main(argv)
    err = capsys.readouterr().err
    assert stopped.value.code == 2 and "Traceback" not in err
    return err.strip().splitlines()[-1]


def test_compare_draws_every_run_and_refuses_what_it_cannot_draw_in_one_line(tmp_path, capsys):
    a = fake_run(tmp_path / "a", [(1000, 0.0), (2000, 5.0)])
    b = fake_run(tmp_path / "b", [(1000, 1.0), (2000, ""), (3000, 9.0)])
    main(["--compare", str(a), str(b), "--out", str(tmp_path / "curves.png")])
    assert capsys.readouterr().out.strip() == str(tmp_path / "curves.png")
    assert image.imread(tmp_path / "curves.png").shape[:2] == (400, 700)
    drawn = (tmp_path / "curves.png").read_bytes()
    empty = fake_run(tmp_path / "empty", [(1000, "")])
    assert "empty has no held-out evaluations" in refusal(
        ["--compare", str(a), str(empty), "--out", str(tmp_path / "other.png")], capsys)
    assert "none has no held-out evaluations" in refusal(
        ["--compare", str(a), str(tmp_path / "none"), "--out", str(tmp_path / "other.png")], capsys)
    assert "curves.png exists" in refusal(["--compare", str(a), str(b), "--out", str(tmp_path / "curves.png")],
                                          capsys)
    assert (tmp_path / "curves.png").read_bytes() == drawn and not (tmp_path / "other.png").exists()
    assert "--compare needs --out FILE" in refusal(["--compare", str(a)], capsys)


def gradient_run(directory, evals):
    """A CAVIA or MAML run's rows: its held-out return before and after its steps, every few iterations."""
    directory.mkdir()
    with open(directory / "progress.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, ["iteration", "frames", "return/after", "eval/after_0_steps", "eval/after_1_steps"])
        writer.writeheader()
        for i, value in enumerate(evals):
            writer.writerow({"iteration": i + 1, "frames": 320000 * (i + 1), "return/after": -1.0,
                             "eval/after_0_steps": "" if value == "" else value - 40, "eval/after_1_steps": value})
    return directory


def test_compare_draws_cavia_and_maml_after_one_step_and_refuses_to_mix_them_with_belief_agents(tmp_path, capsys,
                                                                                              monkeypatch):
    cavia = gradient_run(tmp_path / "cavia", [-120.0, "", -100.0])
    maml = gradient_run(tmp_path / "maml", [-110.0, -95.0, ""])
    drawn = {}
    monkeypatch.setattr(plots, "_save", lambda fig, path: drawn.update(
        ylabel=fig.axes[0].get_ylabel(), lines=[line.get_ydata().tolist() for line in fig.axes[0].lines]) or path)
    main(["--compare", str(cavia), str(maml), "--out", str(tmp_path / "figure_5_7.png")])
    assert drawn == {"ylabel": "test return after one step", "lines": [[-120.0, -100.0], [-110.0, -95.0]]}
    varibad = fake_run(tmp_path / "varibad", [(1000, 0.0)])
    line = refusal(["--compare", str(cavia), str(varibad), "--out", str(tmp_path / "mixed.png")], capsys)
    assert "eval/after_1_steps" in line and "eval/episode_1" in line and "compare runs of one kind" in line


def test_compare_adds_the_success_rate_where_every_run_reports_it(tmp_path):
    a = fake_run(tmp_path / "a", [(1000, 0.0), (2000, 5.0)], success=True)
    b = fake_run(tmp_path / "b", [(1000, 1.0), (3000, 9.0)], success=True)
    c = fake_run(tmp_path / "c", [(1000, 1.0)])
    main(["--compare", str(a), str(b), "--out", str(tmp_path / "both.png")])
    assert image.imread(tmp_path / "both.png").shape[:2] == (400, 1200)  # return and success panels
    main(["--compare", str(a), str(c), "--out", str(tmp_path / "returns.png")])
    assert image.imread(tmp_path / "returns.png").shape[:2] == (400, 700)


@pytest.mark.parametrize("episodes, curves", [(1, ["test return, episode 1"]),
                                              (2, ["test return, episodes 1-2", "test return, episode 1"])])
def test_the_learning_curve_sums_test_episodes_only_for_several(tmp_path, monkeypatch, episodes, curves):
    run = tmp_path / "run"
    run.mkdir()
    columns = ["frames", "return/bamdp"] + [f"return/episode_{k + 1}" for k in range(episodes)] + [
        f"eval/episode_{k + 1}" for k in range(episodes + 1)]
    with open(run / "progress.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, columns)
        writer.writeheader()
        for frames in (1000, 2000):
            writer.writerow({c: frames if c == "frames" else 1.0 for c in columns})
    labels = []

    def legend_of(fig, path):
        labels.extend(t.get_text() for t in fig.axes[0].get_legend().get_texts())
        plots.plt.close(fig)

    monkeypatch.setattr(plots, "_save", legend_of)
    plots.plot_learning_curve(run)
    assert labels == ["training BAMDP return (sampled actions)"] + curves


def test_paths_are_drawn_episode_by_episode_each_from_its_start(tmp_path, monkeypatch):
    from fastadapt_ros.agent import Agent
    from fastadapt_ros.architecture import default_architecture
    from sim_bridge.registry import make_env
    from training.evaluate import test_rollout

    env = make_env("SparsePointRobot")
    agent = Agent(default_architecture("SparsePointRobot"), env.observation_spec, env.action_spec)
    rollout = test_rollout(agent, "SparsePointRobot", 2, 3, seed=0, deterministic=False)
    drawn = []
    draw, *layout = plots.PATH_PLOTS["SparsePointRobot"]

    def recording_draw(ax, episodes, task):
        drawn.append((episodes, task))
        draw(ax, episodes, task)

    monkeypatch.setitem(plots.PATH_PLOTS, "SparsePointRobot", (recording_draw, *layout))
    plots.plot_paths("SparsePointRobot", [rollout], tmp_path / "paths.png", ["agent"], episodes=2)
    assert len(drawn) == 2 and (tmp_path / "paths.png").is_file()
    for i, (episodes, task) in enumerate(drawn):
        np.testing.assert_array_equal(task, rollout.tasks[i])
        assert len(episodes) == 2 and all(len(e) == env.horizon + 1 for e in episodes)
        for k, positions in enumerate(episodes):
            np.testing.assert_allclose(positions[0], 0.0, atol=1e-6)  # every episode starts at the origin
            start = k * (env.horizon + 1)
            np.testing.assert_array_equal(positions, rollout.obs[start:start + env.horizon + 1, i, :2])


def test_the_snapshot_plot_draws_the_return_the_sweep_picks_by_where_it_is_not_episode_ones(tmp_path, monkeypatch):
    drawn = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: drawn.append(fig) or path)
    one_episode = [{"frames": f, "return_1": r, "return_trained": r} for f, r in ((1, 2.0), (2, 3.0))]
    four_episodes = [{"frames": f, "return_1": 4.0, "return_trained": r} for f, r in ((1, 36.5), (2, 37.2))]
    plots.plot_snapshot_sweeps({"cheetah": one_episode, "grid": four_episodes}, tmp_path / "sweep.png")
    lines = {line.get_label(): list(line.get_ydata()) for line in drawn[0].axes[0].get_lines()}
    assert lines == {"cheetah": [2.0, 3.0], "grid": [4.0, 4.0], "grid, the trained episodes together": [36.5, 37.2]}
