"""Choosing among a run's snapshots: each evaluated once, as training.evaluate would, best by success."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from fastadapt_ros.checkpoint import load_checkpoint, save_checkpoint
from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
from training import evaluate, snapshot_sweep


def write_snapshot(run_dir, env_id, frames, seed, name=None):
    """An untrained agent (its own seed) saved as the run's snapshot at ``frames``."""
    path = run_dir / (name or f"snapshots/agent-{frames}.safetensors")
    make_untrained_checkpoint(env_id, path, seed)
    agent, info = load_checkpoint(path)
    return save_checkpoint(path, agent, replace(info, frames=frames))


def test_the_sweep_rolls_out_each_snapshot_as_evaluate_does_and_only_once(tmp_path, monkeypatch):
    for frames, seed in ((200, 1), (100, 2)):
        write_snapshot(tmp_path, "Gridworld", frames, seed)
    write_snapshot(tmp_path, "Gridworld", 300, 3, name="agent.safetensors")  # the final agent counts too
    rows = snapshot_sweep.sweep(tmp_path, tasks=6, seed=4, train_tasks=False, log=lambda _: None)

    assert [row["frames"] for row in rows] == [100, 200, 300]
    agent, _ = load_checkpoint(tmp_path / "snapshots" / "agent-200.safetensors")
    # The Gridworld agent is trained on 4 episodes per task.
    returns = evaluate.test_rollout(agent, "Gridworld", 6, 4, 4, deterministic=True).returns
    assert np.isclose(rows[1]["return_1"], returns[:, 0].mean())
    assert np.isclose(rows[1]["return_trained"], returns.sum(1).mean())  # the four episodes together
    assert "success_1" not in rows[1]  # the Gridworld reports no success
    assert snapshot_sweep.read_rows(snapshot_sweep.sweep_file(tmp_path, 6, 4, False)) == rows

    evaluated = []
    monkeypatch.setattr(snapshot_sweep, "evaluate_checkpoint", lambda path, *args: evaluated.append(path) or
                        {"frames": 400, "checkpoint": str(path), "return_1": 0.0, "return_1_low": 0.0,
                         "return_1_high": 0.0, "return_trained": 0.0})
    write_snapshot(tmp_path, "Gridworld", 400, 4)
    again = snapshot_sweep.sweep(tmp_path, tasks=6, seed=4, train_tasks=False, from_frames=200, log=lambda _: None)
    assert evaluated == [tmp_path / "snapshots" / "agent-400.safetensors"]  # the rest came from the file
    assert [row["frames"] for row in again] == [200, 300, 400] and again[:2] == rows[1:]
    # Another task set is another sweep.
    assert not snapshot_sweep.sweep_file(tmp_path, 6, 4, True).exists()
    # A row swept before the trained episodes' return was kept is evaluated again.
    path = snapshot_sweep.sweep_file(tmp_path, 6, 4, False)
    snapshot_sweep.write_rows(path, [{k: v for k, v in row.items() if k != "return_trained" or row["frames"] != 300}
                                     for row in snapshot_sweep.read_rows(path)])
    evaluated.clear()
    snapshot_sweep.sweep(tmp_path, tasks=6, seed=4, train_tasks=False, log=lambda _: None)
    assert evaluated == [tmp_path / "agent.safetensors"]


def test_the_sweep_keeps_meta_world_success_per_episode_and_the_best_is_by_success(tmp_path):
    write_snapshot(tmp_path, "ML1Reach", 100, 0)
    (row,) = snapshot_sweep.sweep(tmp_path, tasks=2, seed=0, train_tasks=True, log=lambda _: None)
    assert {"success_1", "success_2"} <= row.keys() and 0 <= row["success_1"] <= 1

    rows = [{"frames": 1, "return_trained": 9.0, "success_1": 0.2},
            {"frames": 2, "return_trained": 5.0, "success_1": 0.4},
            {"frames": 3, "return_trained": 7.0, "success_1": 0.4}]
    assert snapshot_sweep.best_row(rows)["frames"] == 3  # success first, return among equals
    # Without success, the return over the trained episodes, not episode 1's: Gridworld's agents all
    # earn about 4 in episode 1, and differ in what their search leaves for episode 2.
    gridworld = [{"frames": 1, "return_1": 4.0, "return_trained": 36.586},
                 {"frames": 2, "return_1": 4.0, "return_trained": 37.214},
                 {"frames": 3, "return_1": 4.1, "return_trained": 35.0}]
    assert snapshot_sweep.best_row(gridworld)["frames"] == 2


def test_an_each_task_sweep_runs_the_benchmarks_set_and_keeps_its_own_file(tmp_path, monkeypatch):
    write_snapshot(tmp_path, "ML1Reach", 100, 0)
    held_out = evaluate.task_set("ML1Reach", train_tasks=False)
    # Three of the 50 test goals: fifty Meta-World BAMDPs take half a minute.
    monkeypatch.setattr(evaluate, "task_set", lambda env_id, train_tasks: held_out[:3])
    (row,) = snapshot_sweep.sweep(tmp_path, tasks=None, seed=0, train_tasks=False, log=lambda _: None)
    agent, _ = load_checkpoint(tmp_path / "snapshots" / "agent-100.safetensors")
    rollout = evaluate.test_rollout(agent, "ML1Reach", 3, 2, 0, deterministic=True, fixed_tasks=held_out[:3])
    assert np.isclose(row["return_1"], rollout.returns[:, 0].mean())
    assert "return_1_low" not in row and "(exact)" in snapshot_sweep.describe(row)  # no interval: no draws
    assert snapshot_sweep.read_rows(tmp_path / "snapshot_sweep-held-out-seed0-each-task.csv") == [row]
    assert not snapshot_sweep.sweep_file(tmp_path, 50, 0, False).exists()
