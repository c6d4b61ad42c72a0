"""The iteration loop every trainer runs: log, evaluate, save on time and on a signal, snapshot.

``meta_train`` (the PPO-trained methods), ``gradient_meta_rl`` (CAVIA, MAML) and ``pearl`` give
it their trainer, which has ``iterate()`` (returning its stats), ``iteration`` and ``frames``,
and say what a row adds, how the run evaluates, saves and snapshots.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

from training.run_control import StopOnSignal, TrainingStopped
from training.run_logger import RunLogger


@dataclass(frozen=True)
class LoopSchedule:
    iterations: int
    #: Iterations between rows of progress.csv (and the last), and between evaluations among them.
    log_interval: int
    eval_interval: int
    #: Wall-clock seconds between saves (and at the end and on a signal).
    save_period_s: float
    #: Iterations between snapshots (0: none).
    snapshot_interval: int = 0


def run_iterations(trainer, schedule: LoopSchedule, logger: RunLogger, save: Callable[[float], None],
                   evaluate: Callable[[], dict], row_extras: Callable[[], dict] = dict,
                   snapshot: Callable[[], None] | None = None, previous_wall: float = 0.0, log=print) -> None:
    """Iterate until ``schedule.iterations``. ``save(wall_s)`` saves the run with its total wall
    time; ``evaluate()`` and ``row_extras()`` give a logged row's evaluation and other figures.
    Closes ``logger``; raises ``TrainingStopped`` after the save that SIGINT or SIGTERM asked for."""
    start, start_frames = time.monotonic(), trainer.frames
    last_save = start
    with StopOnSignal(log) as stop:
        try:
            while trainer.iteration < schedule.iterations:
                stats = trainer.iterate()
                last = trainer.iteration == schedule.iterations
                if trainer.iteration % schedule.log_interval == 0 or last:
                    elapsed = time.monotonic() - start
                    row = {"iteration": trainer.iteration, "frames": trainer.frames,
                           "fps": round((trainer.frames - start_frames) / elapsed, 1),
                           "wall_s": round(previous_wall + elapsed, 1), **row_extras(), **stats}
                    if trainer.iteration % schedule.eval_interval == 0 or last:
                        row.update(evaluate())
                    logger.log(row)
                if last or stop.signum is not None or time.monotonic() - last_save >= schedule.save_period_s:
                    save(previous_wall + time.monotonic() - start)
                    last_save = time.monotonic()
                if snapshot is not None and schedule.snapshot_interval \
                        and trainer.iteration % schedule.snapshot_interval == 0:
                    snapshot()
                if stop.signum is not None:
                    break
        finally:
            logger.close()
    if stop.signum is not None:
        raise TrainingStopped(stop.signum, trainer.frames)
