"""Copy a run's resumable core to another place (another machine), without its replay buffers.

    python -m training.carry_run RUN_DIR OUT_DIR
    python -m training.carry_run SWEEP_DIR OUT_DIR   # every run of a sweep that has a save, and its logs

A training state is mostly its buffers, the VAE's recent trajectories and HyperX's recent
hyper-states: without them Treasure Mountain's 50 MB is 3.6 MB (sparse HalfCheetahDir's is
380 MB with them); a CAVIA or MAML run has none and is carried whole. This writes OUT_DIR
with the run's config, log and latest agent, and a training state that keeps everything else
(models, optimisers, normalisers, bonus scalers, RNG states, frame count) and empties both
buffers. ``--resume OUT_DIR`` then continues the run as it would have, except that the VAE and
the novelty predictor train on buffers refilling from new rollouts (Treasure Mountain's VAE
buffer, 10,000 trajectories, is full again after 1e6 frames). A PEARL run's replay buffers are
most of its state (HalfCheetahVel's two hold 2e5 transitions each, 77 MB, before training starts);
carried without them, it collects every task's initial steps again with the current policy and goes on
from there: SAC is off-policy, but its replay then holds only data of the later policies.
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from fastadapt_ros.checkpoint import CheckpointError
from training.meta_train import TRAINING_STATE
from training.run_control import run_command
from training.sweep import SWEEP_FILE
from training.training_state import load_training_state, save_training_state, saved_counters

COPIED = ("config.json", "progress.csv", "agent.safetensors")


def _empty_task_buffers(buffers: dict) -> dict:
    return {"data": {k: v[:, :0] for k, v in buffers["data"].items()}, "size": buffers["size"] * 0,
            "next": buffers["next"] * 0}


def without_buffers(state: dict) -> dict:
    """The training state with empty trajectory and hyper-state buffers (PEARL's: every task's replay
    and context buffers), marked as carried (a CAVIA or MAML run has none: it is carried whole)."""
    if "rl_buffers" in state:
        return {**state, "rl_buffers": _empty_task_buffers(state["rl_buffers"]),
                "context_buffers": _empty_task_buffers(state["context_buffers"]), "carried_at_frames": state["frames"]}
    if "buffer" not in state:
        return {**state, "carried_at_frames": state["frames"]}
    buffer = state["buffer"]
    empty = {"data": {k: v[:, :0] for k, v in buffer["data"].items()}, "size": 0, "next": 0, "frames_added": 0}
    if "lengths" in buffer:
        empty["lengths"] = buffer["lengths"][:0]
    carried = {**state, "buffer": empty, "carried_at_frames": state["frames"]}
    exploration = state.get("exploration")
    if exploration and "buffer" in exploration:
        carried["exploration"] = {**exploration, "buffer": {"data": exploration["buffer"]["data"][:0], "next": 0}}
    return carried


def _refuse_to_overwrite(source: Path, out_dir: Path) -> None:
    if out_dir.resolve() == source.resolve():
        raise ValueError("carry the run to another directory: it would overwrite its own buffers")
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise ValueError(f"{out_dir} already holds files: remove it first (an earlier carry of this run is "
                         "replaced only by hand)")


def carry_sweep(sweep_dir: Path, out_dir: Path) -> list[Path]:
    """Every run of ``training.sweep``'s SWEEP_DIR that has a save, carried as ``carry_run`` does
    into the same layout under OUT_DIR, with the sweep's record and the runs' logs: the same sweep
    command on OUT_DIR skips its finished runs and resumes the others (a run not yet saved starts
    anew). Returns the training states written."""
    sweep_dir, out_dir = Path(sweep_dir), Path(out_dir)
    _refuse_to_overwrite(sweep_dir, out_dir)
    names = json.loads((sweep_dir / SWEEP_FILE).read_text())["runs"]
    saved = [name for name in names if (sweep_dir / name / TRAINING_STATE).is_file()]
    for name in saved:  # each one's header readable before anything is written (no tensor loaded twice)
        saved_counters(sweep_dir / name / TRAINING_STATE)
    carried = [carry_run(sweep_dir / name, out_dir / name) for name in saved]
    for name in saved:
        log = (sweep_dir / name).with_suffix(".log")
        if log.is_file():
            shutil.copy2(log, (out_dir / name).with_suffix(".log"))
    shutil.copy2(sweep_dir / SWEEP_FILE, out_dir / SWEEP_FILE)
    return carried


def carry_run(run_dir: Path, out_dir: Path) -> Path:
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    _refuse_to_overwrite(run_dir, out_dir)
    state = load_training_state(run_dir / TRAINING_STATE)
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in COPIED:
        shutil.copy2(run_dir / name, out_dir / name)
    return save_training_state(out_dir / TRAINING_STATE, without_buffers(state))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.carry_run", description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("out_dir", type=Path)
    args = parser.parse_args(argv)
    sweep = (args.run_dir / SWEEP_FILE).is_file()
    try:
        paths = carry_sweep(args.run_dir, args.out_dir) if sweep else [carry_run(args.run_dir, args.out_dir)]
    except (ValueError, CheckpointError) as error:
        parser.error(str(error))
    for path in paths:
        source = args.run_dir / path.parent.relative_to(args.out_dir) / TRAINING_STATE
        print(f"{path}: {path.stat().st_size / 1e6:.1f} MB (was {source.stat().st_size / 1e6:.1f} MB)")
    if sweep:
        print(f"{len(paths)} run(s) of the sweep carried; the same training.sweep command on {args.out_dir} goes on")
    else:
        print(f"--resume {args.out_dir} continues it")


if __name__ == "__main__":
    run_command(main)
