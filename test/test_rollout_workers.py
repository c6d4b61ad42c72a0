"""Rollout workers (``--set rollout_workers=N``): the environments stepped in Ray actors give the
same trajectories and weights as in one process, a resumed run and CAVIA's trainer included."""
from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch

from training import meta_train
from training.config import apply_overrides, default_config
from training.meta_train import train

#: Iterations of 4 HalfCheetahDir BAMDPs, 50 steps each: mid-episode at every iteration end.
TINY = ["ppo.num_processes=4", "ppo.num_steps=50", "log_interval=1", "eval_interval=1000", "num_threads=1",
        "save_period_s=0"]


@pytest.fixture
def ray_instance():
    yield
    import ray

    ray.shutdown()  # the run's own instance goes with the run (here: with the test)


def tiny_run(run_dir: Path, workers: int, frames: int, resume: bool = False):
    config = apply_overrides(default_config("HalfCheetahDir"), TINY + [f"num_frames={frames}",
                                                                      f"rollout_workers={workers}"])
    return train(config, run_dir, plots=False, resume=resume, log=lambda *_: None)


def logged_returns(run_dir: Path) -> list[str]:
    with open(run_dir / "progress.csv", newline="") as f:
        return [row["return/episode_1"] + row["ppo/value_loss"] for row in csv.DictReader(f)]


def test_rollout_workers_train_the_same_weights_as_one_process_also_across_a_resume(tmp_path, ray_instance):
    # A run saved mid-BAMDP resumes with new tasks (not as if uninterrupted): both runs resume.
    tiny_run(tmp_path / "alone", workers=0, frames=400)
    alone = tiny_run(tmp_path / "alone", workers=0, frames=600, resume=True)
    workers = tiny_run(tmp_path / "workers", workers=2, frames=400)
    assert [len(share) for share in workers.envs._split(list(range(4)))] == [2, 2]
    workers = tiny_run(tmp_path / "workers", workers=3, frames=600, resume=True)  # other shares after the resume
    assert alone.frames == workers.frames == 600
    state, other = alone.agent.state_dict(), workers.agent.state_dict()
    assert all(torch.equal(state[k], other[k]) for k in state)
    assert logged_returns(tmp_path / "alone") == logged_returns(tmp_path / "workers")
    untrained = meta_train.Trainer(alone.config).agent.state_dict()
    assert not all(torch.equal(state[k], untrained[k]) for k in state)  # training moved them: a real comparison


def test_rollout_workers_step_cavias_episodes_as_one_process_does(ray_instance):
    from dataclasses import replace

    from training.gradient_meta_rl import GradientMetaTrainer, default_gradient_config

    base = default_gradient_config("Navigation2D", "cavia")
    config = replace(base, tasks_per_batch=3, num_threads=1, policy=replace(base.policy, rollouts_per_step=4))
    trained = []
    for workers in (0, 2):
        trainer = GradientMetaTrainer(replace(config, rollout_workers=workers))
        stats = [trainer.iterate() for _ in range(2)]
        trained.append((stats, [p.detach().clone() for p in trainer.policy.parameters()]))
    (stats, weights), (remote_stats, remote_weights) = trained
    assert stats == remote_stats and all(torch.equal(a, b) for a, b in zip(weights, remote_weights))
    assert stats[0]["trpo/step_fraction"] > 0  # the policy moved: the weights compared are trained ones


def test_too_many_rollout_workers_is_one_line_and_writes_nothing(tmp_path, capsys):
    with pytest.raises(SystemExit) as stopped:
        meta_train.main(["--env", "HalfCheetahDir", "--set", "rollout_workers=17", "--out", str(tmp_path / "run")])
    assert "rollout_workers must be between 0 and the 16 environments, got 17" in str(stopped.value.code)
    assert not (tmp_path / "run").exists()


def test_rollout_workers_step_meta_worlds_goals_and_successes_as_one_process_does(ray_instance):
    from training.rollout_workers import RemoteVecBAMDP
    from training.vec_env import VecBAMDP

    # Each worker builds the benchmark's goal sets itself: its share must draw the same goals.
    env_id = "ML1ReachRewardV1Horizon150FixedObject"  # reach's goals, in short episodes
    local, remote = VecBAMDP(env_id, 5, 2, seed=7), RemoteVecBAMDP(env_id, 5, 2, seed=7, workers=2)
    generator = torch.Generator().manual_seed(0)
    starts = [envs.start_tasks() for envs in (local, remote)]
    torch.testing.assert_close(starts[0], starts[1], rtol=0, atol=0)
    torch.testing.assert_close(local.tasks(), remote.tasks(), rtol=0, atol=0)
    assert len(torch.unique(local.tasks(), dim=0)) == 5
    for episode in range(2):
        for _ in range(local.horizon):
            actions = torch.rand(5, local.action_spec.size, generator=generator) * 2 - 1
            stepped = [envs.step(actions) for envs in (local, remote)]
            torch.testing.assert_close(stepped[0][:2], stepped[1][:2], rtol=0, atol=0)
            assert stepped[0][2] == stepped[1][2]
            assert local.last_infos == remote.last_infos  # success among them
        if episode == 0:
            torch.testing.assert_close(local.next_episodes(), remote.next_episodes(), rtol=0, atol=0)
    torch.testing.assert_close(local.tasks(), remote.tasks(), rtol=0, atol=0)
