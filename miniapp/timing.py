"""Per-rank phase timer and the timings CSV (one row per rank, frame and phase).

Every column of the CSV is described once, in COLUMNS below; the README's
table of them is rendered from it (columns_markdown(), checked by the tests).
Phase names are miniapp.registry's PHASES.  `seconds` is a rank's own work
(wall clock read after queue.finish()); `wait_seconds` is the time it spent
waiting for other ranks in a collective, kept apart so that imbalance shows.

The record grows: a column added later (a new option, a light count, a
compositor) is added to COLUMNS with the `default` that a run recorded before
it had, and append_csv() merges headers, so appending to an older file never
fails; miniapp.report reads files with or without it.
"""

from __future__ import annotations

import csv
import io
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

from .atomic import append_text, atomic_path, check_writable, locked
from .errors import OutputError
from .registry import PHASES

__all__ = ["PHASES", "Column", "COLUMNS", "RUN_COLUMNS", "ROW_COLUMNS", "PhaseRecord",
           "PhaseTimer", "append_csv", "check_csv", "columns_markdown", "waiting", "waited"]


@dataclass(frozen=True)
class Column:
    """One CSV column.  `kind`: "run" (a run's parameters, the same on all its
    rows) or "row" (one rank's record of one phase at one frame).  `type`: how
    the report reads it.  `default`: None where every timings CSV has the
    column (the report refuses a file without it); else the value read for a
    file that lacks the column, or for an empty cell (the rows written before
    the column existed)."""
    kind: str
    type: type
    doc: str
    default: object = None


_PHASE_LIST = ", ".join(f"`{p}`" for p in PHASES)

# In the order a new file has them.  Add new columns at the end of their kind,
# with a default.
COLUMNS: dict[str, Column] = {
    "dataset": Column("run", str, "the volume file's name (no folder)"),
    "dims": Column("run", str, "the volume's vertices, `NXxNYxNZ`"),
    "shadow_resolution": Column("run", str, "the shadow grid's vertices per rank, `LxWxH`"),
    "ranks": Column("run", int, "MPI ranks P"),
    "blocks": Column("run", str, "the decomposition, blocks per axis `BXxBYxBZ`"),
    "device": Column("run", str, "the OpenCL device (platform and device name)"),
    "shading": Column("run", str, "`render.shading`: none, shadow, exact or phong"),
    "exchange": Column("run", str, "`shadow.exchange`; empty unless shading is shadow on P > 1"),
    "traversal": Column("run", str, "`shadow.traversal`; empty unless shading is shadow on P > 1"),
    "width": Column("run", int, "image width, pixels"),
    "height": Column("run", int, "image height, pixels"),
    "composite": Column("run", str, "`composite.method`: direct-send, binary-swap or radix-k",
                        default="direct-send"),
    "radix": Column("run", int, "`composite.radix` (k) for radix-k; 0 for the other methods",
                    default=0),
    "lights": Column("run", int, "the scene's lights (`[light]` or `[[light]]` tables)",
                     default=1),
    "shadow_method": Column("run", str, "`shadow.method`, march or sweep; empty unless "
                            "shading is shadow", default=""),
    "sweep_span": Column("run", int, "`shadow.sweep_span`; 0 unless shading is shadow with "
                         "the sweep", default=0),
    "sweep_step": Column("run", float, "`shadow.sweep_step`; 0 unless shading is shadow with "
                         "the sweep (a sweep of a CSV without the column sampled at 1)",
                         default=0.0),
    "tf_table": Column("run", int, "`transfer_function.table`: 0 the exact function, N a "
                       "table of N entries", default=0),
    "skip_empty": Column("run", int, "`render.skip_empty`, 1 or 0", default=1),
    "skip_hidden": Column("run", int, "`shadow.skip_hidden`, 1 or 0; 1 only where it acts "
                          "(shading shadow with the march)", default=0),
    "termination": Column("run", float, "`render.termination`, the transmittance a ray "
                          "stops below", default=1e-6),
    "render_kernel": Column("run", str, "the render kernel that ran: `ray` (one ray per work "
                            "item), `lanes` (eight in float8 lanes) or `spans` (samples "
                            "vectorised along the ray; `render.kernel`)",
                            default="ray"),
    "rank": Column("row", int, "the rank that recorded the row, 0 .. P-1"),
    "frame": Column("row", int, "the frame, 0 .. N-1 (`--frames` x `--repeat`); the set-up "
                                "phases are recorded once, at frame 0"),
    "phase": Column("row", str, f"one of {_PHASE_LIST}; the `shadow.*` phases only where "
                                "shading is shadow (`shadow.exchange` and `shadow.global` "
                                "0 on one rank); frame 0's `total` includes the set-up"),
    "seconds": Column("row", float, "the rank's own work in the phase, wall clock after "
                                    "`queue.finish()`, its waits excluded"),
    "wait_seconds": Column("row", float, "time the rank spent waiting for others in the "
                                         "phase's collectives"),
    "bytes_sent": Column("row", int, "bytes the rank sent in the phase (exchange, compositing: "
                                     "the sparse partial images and its part of the gather)"),
    "bytes_recv": Column("row", int, "bytes the rank received in the phase"),
    "host_peak_bytes": Column("row", int, "the rank's peak resident host memory over the run "
                                          "(getrusage ru_maxrss), the same on all its rows",
                              default=0),
    "device_bytes": Column("row", int, "bytes the run allocated on the rank's OpenCL device "
                                       "(volume, macrocells, shadow grid, images), the same on "
                                       "all its rows", default=0),
    "messages": Column("row", int, "point-to-point messages the rank sent in the phase "
                                   "(`composite`: its partial images and its part of the "
                                   "gather at the root; 0 for the other phases)", default=0),
}

RUN_COLUMNS = tuple(n for n, c in COLUMNS.items() if c.kind == "run")
ROW_COLUMNS = tuple(n for n, c in COLUMNS.items() if c.kind == "row")


def columns_markdown(columns: dict[str, Column] | None = None) -> str:
    """COLUMNS as the README's markdown table."""
    columns = COLUMNS if columns is None else columns
    lines = ["| column | kind | description |", "|---|---|---|"]
    for n, c in columns.items():
        doc = c.doc + ("" if c.default is None else f" (absent or empty: `{c.default}`)")
        lines.append(f"| `{n}` | {c.kind} | {doc} |")
    return "\n".join(lines) + "\n"


@dataclass
class PhaseRecord:
    rank: int
    frame: int
    phase: str
    seconds: float = 0.0
    wait_seconds: float = 0.0
    bytes_sent: int = 0
    bytes_recv: int = 0
    host_peak_bytes: int = 0
    device_bytes: int = 0
    messages: int = 0


def host_peak_bytes() -> int:
    """This process's peak resident memory so far (Linux: ru_maxrss in KiB)."""
    import resource
    import sys
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(rss) if sys.platform == "darwin" else int(rss) * 1024


_WAITED = [0.0]        # this process's seconds in `waiting()`, so far


@contextmanager
def waiting():
    """Time inside is waiting for the other ranks: a collective with a small
    message that a rank reaches when its own work is done (pipeline.agree's
    allgather, the field statistics' allreduces).  PhaseTimer.phase books
    what its phase spends here as the record's wait_seconds, not its seconds,
    so that a slow rank's load or build shows as its own and not as every
    rank's."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        _WAITED[0] += time.perf_counter() - t0


def waited() -> float:
    """This process's seconds in `waiting()` so far (differences are a span's)."""
    return _WAITED[0]


class PhaseTimer:
    """Collects this rank's PhaseRecords."""

    def __init__(self, rank: int):
        self.rank = rank
        self.records: list[PhaseRecord] = []

    def add(self, phase: str, seconds: float, frame: int = 0, **extra) -> PhaseRecord:
        rec = PhaseRecord(self.rank, frame, phase, float(seconds), **extra)
        self.records.append(rec)
        return rec

    def book(self, phase: str, seconds: float, frame: int = 0) -> None:
        """`seconds` more work in `phase` (frame `frame`): added to its
        record, or a record of its own where it has none."""
        if seconds:
            rec = next((r for r in self.records if r.phase == phase and r.frame == frame), None)
            if rec is None:
                self.add(phase, seconds, frame)
            else:
                rec.seconds += float(seconds)

    @contextmanager
    def phase(self, name: str, frame: int = 0):
        rec = PhaseRecord(self.rank, frame, name)
        t0, w0 = time.perf_counter(), waited()
        try:
            yield rec
        finally:
            rec.wait_seconds += waited() - w0
            rec.seconds = time.perf_counter() - t0 - rec.wait_seconds
            self.records.append(rec)

    def rows(self) -> list[dict]:
        return [asdict(r) for r in self.records]

    def memory(self, device_bytes: int) -> None:
        """Stamp every record with the rank's memory use at the end of the run."""
        host = host_peak_bytes()
        for r in self.records:
            r.host_peak_bytes, r.device_bytes = host, int(device_bytes)


def _new_columns(run: dict, rows: list[dict]) -> list[str]:
    """The columns of these rows: COLUMNS' order, then (undocumented, kept
    rather than lost) any other key in the order first seen."""
    cols = list(COLUMNS)
    for d in (run, *rows):
        cols += [k for k in d if k not in cols]
    return cols


# The columns without which a file is not a timings CSV to append to.
_REQUIRED = ("rank", "frame", "phase", "seconds")


def _timings_header(path: Path, header) -> list[str]:
    """`path`'s header, refused unless it is a timings CSV's."""
    header = list(header or [])
    if not header or len(set(header)) != len(header) or not set(_REQUIRED) <= set(header):
        raise OutputError(f"{path}: not a timings CSV (its header is empty, repeats a column or "
                          f"lacks one of {', '.join(_REQUIRED)}); not appending to it")
    return header


def _csv_header(path: Path) -> list[str] | None:
    """An existing file's header (None: no file, or an empty one), refused
    unless it is a timings CSV's."""
    if not path.exists() or path.stat().st_size == 0:
        return None
    with open(path, newline="") as f:
        return _timings_header(path, next(csv.reader(f), []))


def check_csv(path: str | Path) -> Path:
    """Before a run: `path` can take append_csv's rows (its folder exists and
    is writable, it is not a folder, and a file there is a timings CSV), so
    that no run's rows are lost at its end."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder, not a timings CSV")
    if not path.parent.is_dir():
        raise OutputError(f"{path}: folder {path.parent} does not exist")
    check_writable(path)
    _csv_header(path)
    return path


def append_csv(path: str | Path, run: dict, rows: list[dict]) -> None:
    """Append rows (with the run's parameters) to a CSV under an exclusive
    lock (atomic.locked), so runs appending to one CSV at once (a study's
    batch jobs) each keep their rows, atomically (a temporary file that
    replaces it): the old bytes copied and the rows after them where the
    header has every column (atomic.append_text), else the file rewritten.

    Where the existing header lacks some of the new columns, the file is
    rewritten with the union of the columns (the old ones in their order, the
    new ones after) and its old rows empty in the new columns; a new row that
    lacks an old column has it empty."""
    path = check_csv(path)
    with locked(path):
        _append_csv(path, run, rows)


def _append_csv(path: Path, run: dict, rows: list[dict]) -> None:
    new = _new_columns(run, rows)
    header = _csv_header(path)                    # as read, under the lock
    if header is not None and all(c in header for c in new):
        # The usual case, every column there: the old bytes copied and the
        # rows after them (atomic.append_text), not the file parsed again.
        buf = io.StringIO(newline="")
        w = csv.DictWriter(buf, fieldnames=header, restval="")
        for r in rows:
            w.writerow({**run, **r})
        append_text(path, buf.getvalue())
        return
    old = ""
    if path.exists():
        with open(path, newline="") as f:      # as written: keep its line ends
            old = f.read()
    old_rows = None
    if old:
        reader = csv.DictReader(io.StringIO(old, newline=""))
        header = _timings_header(path, reader.fieldnames)     # as read, under the lock
        added = [c for c in new if c not in header]
        cols = header + added
        if added:
            old_rows = list(reader)
            if any(None in r or any(v is None for v in r.values()) for r in old_rows):
                raise ValueError(f"{path}: a row has more or fewer fields than the header; "
                                 "not merging into it")
    else:
        cols = new
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, restval="")
        if old_rows is not None:
            w.writeheader()
            w.writerows(old_rows)
        else:
            f.write(old)
            if old and not old.endswith(("\n", "\r")):
                f.write("\r\n")
            if not old:
                w.writeheader()
        for r in rows:
            w.writerow({**run, **r})
