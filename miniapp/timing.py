"""Per-rank phase timer and the timings CSV (one row per rank, frame and phase).

Phases: build, load, shadow.local, shadow.exchange, shadow.global, render,
composite, write, total.  `seconds` is a rank's own work (wall clock read
after queue.finish()); `wait_seconds` is the time it spent waiting for other
ranks in a collective, kept apart so that imbalance shows.
"""

from __future__ import annotations

import csv
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

from .atomic import atomic_path

PHASES = ("build", "load", "shadow.local", "shadow.exchange", "shadow.global",
          "render", "composite", "write", "total")

RUN_COLUMNS = ("dataset", "dims", "shadow_resolution", "ranks", "blocks", "device",
               "shading", "exchange", "traversal", "width", "height")
ROW_COLUMNS = ("rank", "frame", "phase", "seconds", "wait_seconds", "bytes_sent", "bytes_recv")


@dataclass
class PhaseRecord:
    rank: int
    frame: int
    phase: str
    seconds: float = 0.0
    wait_seconds: float = 0.0
    bytes_sent: int = 0
    bytes_recv: int = 0


class PhaseTimer:
    """Collects this rank's PhaseRecords."""

    def __init__(self, rank: int):
        self.rank = rank
        self.records: list[PhaseRecord] = []

    def add(self, phase: str, seconds: float, frame: int = 0, **extra) -> PhaseRecord:
        rec = PhaseRecord(self.rank, frame, phase, float(seconds), **extra)
        self.records.append(rec)
        return rec

    @contextmanager
    def phase(self, name: str, frame: int = 0):
        rec = PhaseRecord(self.rank, frame, name)
        t0 = time.perf_counter()
        try:
            yield rec
        finally:
            rec.seconds = time.perf_counter() - t0 - rec.wait_seconds
            self.records.append(rec)

    def rows(self) -> list[dict]:
        return [asdict(r) for r in self.records]


def append_csv(path: str | Path, run: dict, rows: list[dict]) -> None:
    """Append rows (with the run's parameters) to a CSV, atomically: the old
    content plus the new rows go to a temporary file that replaces it."""
    path = Path(path)
    cols = list(RUN_COLUMNS) + list(ROW_COLUMNS)
    old = path.read_text() if path.exists() else ""
    if old and old.splitlines()[0].split(",") != cols:
        raise ValueError(f"{path}: existing CSV has other columns; write to a new file")
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        f.write(old)
        w = csv.DictWriter(f, fieldnames=cols)
        if not old:
            w.writeheader()
        for r in rows:
            w.writerow({**run, **r})
