"""What a run's ``progress.csv`` says: its rows and the test return that sweeps follow."""
from __future__ import annotations

import csv
import math
from pathlib import Path

#: The held-out return a run is judged by: after one adaptation step for CAVIA and MAML (the
#: thesis's figure 5.7), in the first episode for belief agents (its figure 6.5's first point).
HEADLINE_METRICS = ("eval/after_1_steps", "eval/episode_1")


def read_rows(run_dir: Path) -> list[dict[str, str]]:
    """The run's logged rows (none if it has logged nothing yet)."""
    path = Path(run_dir) / "progress.csv"
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def headline_metric(rows: list[dict[str, str]]) -> str | None:
    columns = rows[0].keys() if rows else ()
    return next((m for m in HEADLINE_METRICS if m in columns), None)


def metric_series(rows: list[dict[str, str]], metric: str) -> list[tuple[int, float]]:
    """(frames, value) of every row where ``metric`` was logged (evaluations are every few rows)."""
    series = []
    for row in rows:
        value = row.get(metric, "")
        if value not in ("", None) and math.isfinite(float(value)):
            series.append((int(row["frames"]), float(value)))
    return series
