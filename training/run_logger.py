"""A run's log: rows to progress.csv and TensorBoard, and a progress line on the terminal."""
from __future__ import annotations

import csv
import math
import os
from collections import deque
from pathlib import Path

from torch.utils.tensorboard import SummaryWriter


#: Log rows the progress line's frames/s and ETA are measured over.
RATE_WINDOW_ROWS = 5


class RunLogger:
    def __init__(self, run_dir: Path, columns: list[str], total_frames: int, resume_after: int | None = None,
                 echo=print):
        """``resume_after``: continue a run saved at that iteration, dropping the rows logged
        after it (a resumed run logs those iterations again)."""
        path = Path(run_dir) / "progress.csv"
        kept = []
        if resume_after is not None and path.exists():
            with open(path, newline="") as previous:
                kept = [row for row in csv.DictReader(previous) if int(row["iteration"]) <= resume_after]
        # The header and the kept rows replace the file whole, so that a kill at any point leaves
        # either the old file or all of them; new rows are appended after.
        partial = path.with_name(path.name + ".partial")
        with open(partial, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=columns, restval="", extrasaction="ignore")
            writer.writeheader()
            writer.writerows(kept)
        os.replace(partial, path)
        self._file = open(path, "a", newline="")
        self._csv = csv.DictWriter(self._file, fieldnames=columns, restval="", extrasaction="ignore")
        self._tensorboard = SummaryWriter(str(Path(run_dir) / "tensorboard"))
        self.total_frames = total_frames
        self.echo = echo
        # (wall_s, frames) of the latest rows: the rate the run goes at now, not one that still
        # counts its start-up (the first iterations, the first evaluation) as a since-start one does.
        self._recent = deque(maxlen=RATE_WINDOW_ROWS + 1)

    def log(self, row: dict) -> None:
        self._csv.writerow(row)
        self._file.flush()  # a killed run keeps every row written so far
        frames = int(row["frames"])
        for key, value in row.items():
            if key not in ("iteration", "frames") and isinstance(value, (int, float)) and math.isfinite(value):
                self._tensorboard.add_scalar(key, value, frames)
        self._tensorboard.flush()
        self._recent.append((float(row["wall_s"]), frames))
        self.echo(self.progress_line(row))

    def progress_line(self, row: dict) -> str:
        """The row's frames, the rate over the latest rows logged (since the start at the first) and the ETA."""
        frames, fps = int(row["frames"]), float(row["fps"])
        (first_wall, first_frames), (last_wall, last_frames) = self._recent[0], self._recent[-1]
        if last_wall > first_wall:
            fps = (last_frames - first_frames) / (last_wall - first_wall)
        done = min(frames / self.total_frames, 1.0)
        bar = "#" * round(24 * done) + "-" * (24 - round(24 * done))
        eta_min = (self.total_frames - frames) / max(fps, 1e-9) / 60
        line = (f"[{bar}] {100 * done:5.1f}%  {frames:,}/{self.total_frames:,} frames  "
                f"{fps:,.0f} frames/s  ETA {eta_min:.1f} min")
        if "return/bamdp" in row:
            line += f"  return {row['return/bamdp']:.2f}"
        if "eval/episode_1" in row:
            line += f"  eval ep1 {row['eval/episode_1']:.2f}"
        if "eval/success_1" in row:
            line += f" (success {row['eval/success_1']:.0%})"
        return line

    def close(self) -> None:
        self._file.close()
        self._tensorboard.close()
