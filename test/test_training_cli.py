"""The training and evaluation commands under a user's hands: one clear line for a mistake, no run
lost to a re-run, an exact figure where the task set is finite, a progress rate that is now's."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
from sim_bridge.gridworld import GOAL_CELLS, GOAL_REWARD, STEP_REWARD, Gridworld
from training import evaluate, meta_train
from training.config import TrainConfig, apply_overrides, default_config
from training.run_control import RunBusy, RunLock
from training.run_logger import RunLogger

SMALL = ["ppo.num_processes=2", "ppo.num_steps=60", "num_frames=240", "log_interval=1", "eval_interval=1000",
         "num_threads=1"]


def run_main(main, argv, capsys) -> tuple[int, str, str]:
    """Exit code, stdout and stderr of a command's ``main``."""
    with pytest.raises(SystemExit) as stopped:
        main(argv)
    out, err = capsys.readouterr()
    code = stopped.value.code
    return (code if isinstance(code, int) else 1 if code else 0), out, err + (code if isinstance(code, str) else "")


def one_error_line(err: str) -> str:
    """The message of an argparse-style failure: the last line, the one that says what is wrong."""
    assert "Traceback" not in err
    return err.strip().splitlines()[-1]


@pytest.mark.parametrize("argv,message", [
    (["--env", "NoSuchEnv"], "unknown env 'NoSuchEnv'; choose one of Gridworld, "),
    (["--env", "Gridworld", "--set", "nosuchkey=1"], "unknown config field 'nosuchkey'"),
    (["--env", "Gridworld", "--set", "ppo.nosuchkey=1"], "unknown config field 'ppo.nosuchkey'"),
    (["--env", "Gridworld", "--set", "num_frames=abc"], "num_frames must be of type int, got 'abc'"),
    (["--env", "Gridworld", "--set", "num_frames"], "override 'num_frames' is not of the form key=value"),
    (["--env", "Gridworld", "--set", "num_frames=0"], "num_frames must be positive, got 0"),
    (["--resume", "no/such/run"], "no run to resume in no/such/run (no config.json there)"),
    (["--env", "Gridworld", "--algorithm", "nosuch"], "invalid choice: 'nosuch'"),
    (["--env", "Gridworld", "--algorithm", "meliba"], "meliba models another agent, and Gridworld has none"),
    ([], "give --env to start a run or --resume RUN_DIR to continue one"),
])
def test_a_mistake_on_the_meta_train_command_line_is_one_line_and_leaves_nothing(argv, message, tmp_path,
                                                                                  monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code, _, err = run_main(meta_train.main, argv, capsys)
    assert code == 2
    line = one_error_line(err)
    assert line.startswith("python -m training.meta_train: error: ") and message in line
    assert list(tmp_path.iterdir()) == []  # no empty run directory


def test_a_run_that_cannot_start_says_why_in_one_line_and_writes_nothing(tmp_path, capsys):
    code, _, err = run_main(meta_train.main, ["--env", "Gridworld", "--init-from", str(tmp_path / "none.safetensors"),
                                              "--out", str(tmp_path / "run")], capsys)
    assert code == 1 and "no such checkpoint file" in one_error_line(err)
    assert not (tmp_path / "run").exists()
    code, _, err = run_main(meta_train.main, ["--env", "HalfCheetahDir", "--set", "env_threads=0",
                                              "--out", str(tmp_path / "run")], capsys)
    assert code == 1 and "env_threads must be at least 1, got 0" in one_error_line(err)
    assert not (tmp_path / "run").exists()


def test_help_lists_the_environments_and_algorithms_and_how_to_see_the_config_keys(capsys):
    code, out, _ = run_main(meta_train.main, ["--help"], capsys)
    assert code == 0 and out.startswith("usage: python -m training.meta_train")
    assert "Gridworld, " in out and "ML1ReachRewardV1Horizon150FixedObject" in out
    assert "varibad, hyperx, rl2, oracle, belief_oracle" in out and "--show-config" in out


def test_show_config_prints_the_resolved_typed_config_and_starts_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code, out, _ = run_main(meta_train.main, ["--env", "Gridworld", "--set", "ppo.lr=3e-4", "--show-config"], capsys)
    config = TrainConfig.from_dict(json.loads(out))
    assert code == 0 and config.env_id == "Gridworld" and config.ppo.lr == 3e-4 and config.ppo.gamma == 0.95
    assert list(tmp_path.iterdir()) == []


def test_a_rerun_onto_a_run_directory_is_refused_and_overwrite_replaces_it_whole(tmp_path, capsys):
    run = tmp_path / "run"
    command = ["--env", "Gridworld", "--out", str(run), *[a for item in SMALL for a in ("--set", item)]]
    meta_train.main(command)
    (run / "snapshots").mkdir()
    (run / "snapshots" / "agent-60.safetensors").write_bytes(b"an earlier stage")
    before = {path: path.read_bytes() for path in run.rglob("*") if path.is_file()}
    capsys.readouterr()
    code, _, err = run_main(meta_train.main, command, capsys)
    assert code == 2
    assert one_error_line(err) == (f"python -m training.meta_train: error: {run} holds a run already: continue it "
                                   f"with --resume {run}, choose another --out, or replace it with --overwrite")
    assert {path: path.read_bytes() for path in run.rglob("*") if path.is_file()} == before
    meta_train.main(command + ["--overwrite"])
    assert not (run / "snapshots").exists()  # nothing of the old run is left to mix with the new one
    assert len(list((run / "tensorboard").iterdir())) == 1
    assert [row.split(",")[0] for row in (run / "progress.csv").read_text().splitlines()] == ["iteration", "1", "2"]


def test_overwrite_never_empties_a_directory_that_is_not_a_run(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    code, _, err = run_main(meta_train.main, ["--env", "Gridworld", "--out", str(tmp_path), "--overwrite"], capsys)
    assert code == 2 and "is not an empty directory nor a run's" in one_error_line(err)
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_overwrite_refuses_a_run_directory_that_also_holds_files_of_the_users(tmp_path, capsys):
    run = tmp_path / "run"
    command = ["--env", "Gridworld", "--out", str(run), *[a for item in SMALL for a in ("--set", item)]]
    meta_train.main(command)
    (run / "notes.txt").write_text("mine")
    capsys.readouterr()
    code, _, err = run_main(meta_train.main, command + ["--overwrite"], capsys)
    assert code == 2 and "holds a run and files that are not a run's (notes.txt)" in one_error_line(err)
    assert (run / "notes.txt").read_text() == "mine" and (run / "training_state.safetensors").is_file()


def test_no_second_process_trains_in_a_run_directory_nor_overwrites_it(tmp_path, capsys):
    run = tmp_path / "run"
    command = ["--env", "Gridworld", "--out", str(run), *[a for item in SMALL for a in ("--set", item)]]
    meta_train.main(command)
    before = {path: path.read_bytes() for path in run.rglob("*") if path.is_file()}
    capsys.readouterr()
    with RunLock(run):  # as a live run holds it
        for argv in (["--resume", str(run)], command + ["--overwrite"]):
            code, _, err = run_main(meta_train.main, argv, capsys)
            assert code == RunBusy.EXIT_STATUS
            assert one_error_line(err) == (f"python -m training.meta_train: error: another process is training in "
                                           f"{run}; wait for it to stop, or stop it, first")
            assert {path: path.read_bytes() for path in run.rglob("*") if path.is_file()} == before
    meta_train.main(command + ["--overwrite"])  # the lock went with its holder
    assert (run / "training_state.safetensors").is_file()


def test_resume_refuses_options_that_only_start_runs(tmp_path, capsys):
    run = tmp_path / "run"
    meta_train.main(["--env", "Gridworld", "--out", str(run), *[a for item in SMALL for a in ("--set", item)]])
    code, _, err = run_main(meta_train.main, ["--resume", str(run), "--overwrite"], capsys)
    assert code == 2 and "--overwrite is for a new run" in one_error_line(err)


@pytest.mark.parametrize("argv,message", [
    (["missing.safetensors"], "missing.safetensors: no such checkpoint file"),
    (["notes.txt"], "notes.txt: not a readable safetensors file"),
    (["agent.safetensors", "--tasks", "0"], "argument --tasks: must be at least 1, got 0"),
    (["agent.safetensors", "--episodes", "-1"], "argument --episodes: must be at least 1, got -1"),
    (["agent.safetensors", "--tasks", "x"], "argument --tasks: invalid positive_int value: 'x'"),
])
def test_a_mistake_on_the_evaluate_command_line_is_one_line(argv, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "notes.txt").write_text("not a checkpoint")
    make_untrained_checkpoint("Gridworld", tmp_path / "agent.safetensors", seed=0)
    code, _, err = run_main(evaluate.main, argv, capsys)
    line = one_error_line(err)
    assert code == 2 and line.startswith("python -m training.evaluate: error: ") and message in line


def hand_enumerated_returns_of_always_right(goal) -> list[float]:
    """One episode of Gridworld walking right from (0, 0) along the bottom row, worked out cell by cell."""
    returns, x = 0.0, 0
    for _ in range(Gridworld.horizon):
        x = min(x + 1, 4)
        returns += GOAL_REWARD if (x, 0) == tuple(goal) else STEP_REWARD
    return returns


def test_exact_evaluation_rolls_out_each_task_once_and_equals_a_hand_enumeration(tmp_path):
    agent, _ = evaluate.load_checkpoint(make_untrained_checkpoint("Gridworld", tmp_path / "a.safetensors", seed=0))
    right = torch.full((len(GOAL_CELLS),), 2)  # the action index of "right"
    rollout = evaluate.test_rollout(agent, "Gridworld", None, 2, seed=0, deterministic=True,
                                    override=lambda episode, step, applied: right)
    assert [tuple(task) for task in rollout.tasks.astype(int)] == list(GOAL_CELLS)
    by_hand = np.array([hand_enumerated_returns_of_always_right(goal) for goal in GOAL_CELLS])
    np.testing.assert_allclose(rollout.returns, np.stack([by_hand, by_hand], 1), atol=1e-9)
    # Only the bottom row's three goals are ever met: 11.7 at (4, 0), -0.4 at (2, 0) and (3, 0).
    assert rollout.returns[:, 0].mean() == pytest.approx((11.7 - 0.4 - 0.4 - 18 * 1.5) / 21)


def test_evaluate_reports_the_exact_mean_and_each_task_where_the_set_is_finite(tmp_path, capsys):
    path = make_untrained_checkpoint("Gridworld", tmp_path / "agent.safetensors", seed=0)
    agent, _ = evaluate.load_checkpoint(path)
    exact = evaluate.test_rollout(agent, "Gridworld", None, 4, seed=0, deterministic=True).returns
    evaluate.main([str(path), "--episodes", "4"])
    out = capsys.readouterr().out
    assert "each held-out task once, deterministic actions" in out and "95% CI" not in out
    assert f"first 4 episode(s) together: {exact.sum(1).mean():.3f} (exact" in out
    rows = [line for line in out.splitlines() if line.startswith("    (")]
    assert len(rows) == 21 and rows[0].startswith("    (2, 0): ")
    assert [float(v) for v in rows[0].split(":")[1].split("|")[0].split()] == pytest.approx(exact[0], abs=0.005)
    evaluate.main([str(path), "--tasks", "5"])  # draws, asked for: an estimate with its interval
    assert "5 held-out tasks" in capsys.readouterr().out


def test_evaluate_summarises_several_seeds_across_agents(tmp_path, capsys):
    from scipy import stats

    paths = [make_untrained_checkpoint("Navigation2D", tmp_path / f"seed{s}.safetensors", seed=s) for s in range(3)]
    exact = [evaluate.test_rollout(evaluate.load_checkpoint(p)[0], "Navigation2D", 4, 2, seed=0,
                                   deterministic=True).returns for p in paths]
    assert len({float(r[:, 0].mean()) for r in exact}) == 3  # the seeds differ: there is a spread to measure
    evaluate.main([str(p) for p in paths] + ["--tasks", "4", "--episodes", "2"])
    out = capsys.readouterr().out
    assert out.count("4 held-out tasks, deterministic actions") == 3
    means = [r[:, 0].mean() for r in exact]
    half = stats.t.ppf(0.975, 2) * np.std(means, ddof=1) / np.sqrt(3)
    line = next(line for line in out.splitlines() if line.startswith("  episode 1: ") and "across agents" in line)
    figures = [float(v) for v in re.findall(r"-?\d+\.\d+", line)]
    assert figures == pytest.approx([np.mean(means), np.mean(means) - half, np.mean(means) + half], abs=5e-4)
    assert "first 2 episode(s) together: " in out.split("across the 3 agents")[1]


def test_evaluate_refuses_agents_of_different_configs_before_evaluating_any(tmp_path, capsys):
    grid = make_untrained_checkpoint("Gridworld", tmp_path / "grid.safetensors", seed=0)
    cheetah = make_untrained_checkpoint("HalfCheetahDir", tmp_path / "cheetah.safetensors", seed=0)
    code, out, err = run_main(evaluate.main, [str(grid), str(cheetah)], capsys)
    assert code == 2 and out == "" and "give one config's seeds together" in one_error_line(err)


@pytest.mark.parametrize("argv,env_id,expected", [
    ([], "Gridworld", None), ([], "MultiStageGridworld", None), ([], "SparsePointRobot", 100),
    (["--tasks", "7"], "Gridworld", 7), (["--each-task"], "SparsePointRobot", None),
])
def test_each_task_once_is_the_default_exactly_where_the_set_is_finite(argv, env_id, expected):
    import argparse

    parser = argparse.ArgumentParser()
    evaluate.add_task_arguments(parser, default_tasks=100)
    assert evaluate.resolve_tasks(parser.parse_args(argv), env_id) == expected
    assert evaluate.resolve_tasks(parser.parse_args([]), "Gridworld", deterministic=False) == 100  # sampled
    assert evaluate.task_set_size("MultiStageGridworld") == 48 and evaluate.task_set_size("HalfCheetahDir") is None


def test_the_trainer_evaluates_a_small_finite_task_set_exactly(tmp_path, monkeypatch):
    asked = []
    real = meta_train.test_rollout
    monkeypatch.setattr(meta_train, "test_rollout", lambda agent, env_id, tasks, *a, **k: asked.append(tasks) or
                        real(agent, env_id, tasks, *a, **k))
    config = meta_train.apply_overrides(meta_train.default_config("Gridworld"), SMALL)
    meta_train.train(config, tmp_path / "grid", log=lambda line: None, plots=False)
    meta_train.train(meta_train.apply_overrides(config, ["eval_tasks=20"]), tmp_path / "draws", log=lambda line: None,
                     plots=False)
    assert asked == [None, 20]  # the 21 goals once each; with fewer tasks asked for than that, draws


def test_the_progress_line_measures_the_rate_over_the_latest_rows_not_since_the_start(tmp_path):
    lines = []
    logger = RunLogger(tmp_path, ["iteration", "frames", "fps", "wall_s"], total_frames=1_000_000, echo=lines.append)
    # A slow start (60 s for the first 1,000 frames), then 1,000 frames/s.
    for i, (frames, wall) in enumerate([(1000, 60.0), (11000, 70.0), (21000, 80.0), (31000, 90.0)]):
        logger.log({"iteration": i + 1, "frames": frames, "fps": round(frames / wall, 1), "wall_s": wall})
    logger.close()
    assert "17 frames/s" in lines[0]  # only the start to go on
    assert "1,000 frames/s  ETA 16.1 min" in lines[-1]  # (1e6 - 31,000) / 1,000 per s


def test_a_resumed_runs_earlier_rows_are_on_disk_before_its_first_new_row(tmp_path):
    """A resumed run killed during its first iteration (before it logs) keeps the rows it had."""
    columns = ["iteration", "frames", "fps", "wall_s"]
    logger = RunLogger(tmp_path, columns, total_frames=1_000, echo=lambda line: None)
    for i in range(1, 4):
        logger.log({"iteration": i, "frames": 10 * i, "fps": 1.0, "wall_s": float(i)})
    logger.close()
    resumed = RunLogger(tmp_path, columns, total_frames=1_000, resume_after=2, echo=lambda line: None)
    rows = (tmp_path / "progress.csv").read_text().splitlines()  # read while it is open, as a kill leaves it
    assert [r.split(",")[0] for r in rows] == ["iteration", "1", "2"]
    resumed.log({"iteration": 3, "frames": 30, "fps": 1.0, "wall_s": 3.5})
    resumed.close()
    assert (tmp_path / "progress.csv").read_text().splitlines()[-1] == "3,30,1.0,3.5"


def test_a_mistake_on_the_carry_run_command_line_is_one_line_and_overwrites_nothing(tmp_path, capsys):
    from training import carry_run

    run = tmp_path / "run"
    meta_train.train(apply_overrides(default_config("Gridworld", "varibad"), SMALL), run, log=lambda line: None,
                     plots=False)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / meta_train.TRAINING_STATE).write_bytes(b"not a training state")
    earlier = tmp_path / "earlier"
    earlier.mkdir()
    (earlier / "config.json").write_text("an earlier carried run's")
    for argv, message in [([str(tmp_path / "none"), str(tmp_path / "out")], "no training state to resume from"),
                          ([str(tmp_path / "junk"), str(tmp_path / "out")], "not a readable training state"),
                          ([str(run), str(run)], "carry the run to another directory"),
                          ([str(run), str(earlier)], f"{earlier} already holds files: remove it first")]:
        code, _, err = run_main(carry_run.main, argv, capsys)
        line = one_error_line(err)
        assert code == 2 and line.startswith("python -m training.carry_run: error: ") and message in line, line
    assert not (tmp_path / "out").exists()
    assert [p.name for p in earlier.iterdir()] == ["config.json"]
    assert (earlier / "config.json").read_text() == "an earlier carried run's"
    carry_run.main([str(run), str(tmp_path / "out")])
    assert "--resume" in capsys.readouterr().out and (tmp_path / "out" / meta_train.TRAINING_STATE).is_file()


@pytest.mark.parametrize("module,agents", [("training.evaluate", 1), ("training.compare", 2)])
def test_ctrl_c_ends_an_evaluation_with_one_line_not_a_traceback(module, agents, tmp_path):
    paths = [str(make_untrained_checkpoint("HalfCheetahDir", tmp_path / f"agent{seed}.safetensors", seed=seed))
             for seed in range(agents)]
    # 300 tasks take half a minute (0.4 GB), far longer than a signal takes. SIGINT as in a terminal: a shell's
    # background job, which this test may be, ignores it, and so would the command.
    process = subprocess.Popen([sys.executable, "-m", module, *paths, "--tasks", "300"],
                               cwd=Path(__file__).resolve().parents[1], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert "HalfCheetahDir" in process.stdout.readline()  # its header: it is rolling out now
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 130
    assert "Traceback" not in err and err.strip() == f"python -m {module}: interrupted"
