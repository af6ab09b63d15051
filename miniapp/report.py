"""Reading the timings CSV (miniapp.timing) and drawing the paper's figures.

A *run* is one `miniapp-render --timings` invocation: a contiguous group of
rows with the same run parameters (timing.COLUMNS' run columns) holding each rank's
records for frames 0 .. N-1.  One CSV may hold several runs with the same
parameters (repeats, e.g. `scaling/sweep.sh` run twice into one file): a new
run starts where the parameters change or where a (rank, frame, phase) that
the current run already holds appears again.

Definitions used throughout (the README of reports/scaling repeats them):

- *slowest rank* of a phase: the largest `seconds` over the ranks, a rank's
  own work (its `wait_seconds` excluded).  The paper's Figure 5 bars.
- *elapsed* of a rank: `seconds + wait_seconds`; the largest over the ranks is
  the frame's wall time as a user sees it.  The Figure 6 lines.
- *steady frames*: frames 1 .. N-1 of a run (frame 0 holds the set-up and the
  first kernel launches); a run with one frame uses frame 0.  Per-frame
  phases (render, composite, write, total) are reported as the median over a
  run's steady frames of the per-frame value; frame 0's total is reported
  apart (`frame0_s`).
- every per-run value is then reduced over the repeats of a configuration by
  the median.

No printing here; bad input raises ReportError (a MiniappError).
"""

from __future__ import annotations

import csv
import io
import math
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

from .atomic import atomic_write
from .errors import MiniappError, report_extra
from .scene import parse_resolution as scene_parse_resolution
from . import timing
from .registry import COMPOSITORS, EXCHANGE_MODES, FRAME_PHASES, SETUP_PHASES, SHADOW_PHASES
from .timing import ROW_COLUMNS, RUN_COLUMNS  # noqa: F401  (re-exported)

EXCHANGE_ORDER = EXCHANGE_MODES
IMBALANCE_PHASES = (SHADOW_PHASES[0], SHADOW_PHASES[2], *FRAME_PHASES[:2])  # local, global, render, composite
WAIT_PHASES = (SHADOW_PHASES[1], FRAME_PHASES[1])                          # exchange, composite


class ReportError(MiniappError):
    """A timings CSV cannot be read or summarised."""


@dataclass
class Run:
    """One run's rows.  `params` holds timing.COLUMNS' run columns (typed as
    COLUMNS says; a column the CSV lacks, or an empty cell, as its default)."""

    params: dict
    source: str
    line: int                      # CSV line of the run's first row
    records: dict = field(default_factory=dict)   # (rank, frame, phase) -> row dict

    extra: dict = field(default_factory=dict)     # columns unknown to timing.COLUMNS

    @property
    def key(self) -> tuple:
        """The run's parameters: timing.COLUMNS' run columns, then any unknown
        columns (a change of them starts a new run in a CSV)."""
        return _run_key(self.params, self.extra)

    @property
    def config_key(self) -> tuple:
        """The configuration's: the key without REPEAT_COLUMNS (runs differing
        only there are repeats; any other unknown column parts them), and
        the frame count (runs of --frames 2 and 4 are not repeats of one
        measurement: a summary row's `frames` is each of its runs')."""
        return (*_run_key(self.params, {k: v for k, v in self.extra.items()
                                        if k not in REPEAT_COLUMNS}), len(self.frames))

    @property
    def ranks(self) -> int:
        return self.params["ranks"]

    @property
    def frames(self) -> list[int]:
        return sorted({f for (_, f, _) in self.records})

    @property
    def steady_frames(self) -> list[int]:
        fr = self.frames
        return fr[1:] if len(fr) > 1 else fr

    def has(self, phase: str, frame: int = 0) -> bool:
        return (0, frame, phase) in self.records

    def values(self, phase: str, frame: int = 0, column: str = "seconds") -> list:
        """`column` of `phase` at `frame`, one value per rank (rank order)."""
        return [self.records[(r, frame, phase)][column] for r in range(self.ranks)]

    def slowest(self, phase: str, frame: int = 0) -> float:
        return max(self.values(phase, frame))

    def elapsed(self, phase: str, frame: int = 0) -> float:
        """Largest seconds + wait_seconds over the ranks."""
        return max(self.records[(r, frame, phase)]["seconds"] + self.records[(r, frame, phase)]["wait_seconds"]
                   for r in range(self.ranks))

    def imbalance(self, phase: str, frame: int = 0) -> float:
        """Slowest rank / median rank of `phase` (nan where the median is 0)."""
        v = self.values(phase, frame)
        med = statistics.median(v)
        return max(v) / med if med > 0 else math.nan


# -- reading -------------------------------------------------------------------

def _run_key(params: dict, extra: dict) -> tuple:
    return (*(params[c] for c in params), *sorted(extra.items()))


# Columns a study writes that differ between the repeats of one
# configuration (miniapp.sweep's CONFIG_COLUMNS: the repeat's key and number,
# and what the machine measured after it): they part one run from the next
# but not one configuration from another, so the median over repeats takes
# such runs together (without it every repeat of a sweep CSV was a row).
REPEAT_COLUMNS = ("config", "repeat", "host_peak_rss_bytes", "load_average")


def _cell(name: str, col, raw: dict):
    """One cell, typed; a lacking column or an empty cell of an optional one
    is its default."""
    v = raw.get(name)
    if (v is None or v == "") and col.default is not None:
        v = col.default
    if v is None:
        raise ValueError(f"no value for {name}")
    return col.type(v) if col.type is not str else str(v)


def _parse_row(raw: dict, where: str, extra_names=()) -> tuple[dict, dict, dict]:
    params, row = {}, {}
    try:
        for c, col in timing.COLUMNS.items():
            (params if col.kind == "run" else row)[c] = _cell(c, col, raw)
    except (TypeError, ValueError) as e:
        raise ReportError(f"{where}: not a timings row ({e})") from None
    if params["ranks"] < 1 or not 0 <= row["rank"] < params["ranks"] or row["frame"] < 0:
        raise ReportError(f"{where}: rank {row['rank']} / frame {row['frame']} out of range "
                          f"for {params['ranks']} ranks")
    return params, row, {c: raw[c] for c in extra_names}


def read_runs(path: str | Path) -> list[Run]:
    """The runs of one timings CSV, in file order.  The file may lack the
    columns that timing.COLUMNS gives a default (an older file) and may hold
    columns it does not know (a newer one): those are kept in Run.extra."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ReportError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ReportError(f"{path}: is a directory, not a timings CSV") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ReportError(f"{path}: cannot read ({e})") from None
    reader = csv.DictReader(io.StringIO(text, newline=""))
    header = reader.fieldnames
    if not header:
        raise ReportError(f"{path}: empty file, no timings")
    missing = [c for c, col in timing.COLUMNS.items() if col.default is None and c not in header]
    if missing:
        raise ReportError(f"{path}: not a miniapp-render --timings CSV "
                          f"(no column {', '.join(missing)})")
    extra_names = [c for c in header if c not in timing.COLUMNS]
    runs: list[Run] = []
    cur: Run | None = None
    last_rank = -1
    for raw in reader:
        where = f"{path}:{reader.line_num}"
        if None in raw or any(raw[c] is None for c in header):
            raise ReportError(f"{where}: {len(header)} columns expected")
        params, row, extra = _parse_row(raw, where, extra_names)
        rk = (row["rank"], row["frame"], row["phase"])
        # A run's rows come rank by rank, each rank's set-up before its
        # frames; so a new run starts where its parameters change, a row
        # repeats, the rank goes back, or a rank's set-up follows its frames
        # (in situ calls that render the camera alone hold no set-up rows,
        # and a call after one begins with them).
        if (cur is None or _run_key(params, extra) != cur.key or rk in cur.records
                or row["rank"] < last_rank
                or (row["phase"] in SETUP_PHASES and (row["rank"], 0, "total") in cur.records)):
            cur = Run(params, str(path), reader.line_num, extra=extra)
            runs.append(cur)
        cur.records[rk] = row
        last_rank = row["rank"]
    if not runs:
        raise ReportError(f"{path}: no timing rows (header only)")
    for run in runs:
        _check_complete(run)
    return runs


def _check_complete(run: Run) -> None:
    """Every (frame, phase) a run holds is held by all its ranks."""
    seen: dict[tuple, set] = {}
    for (r, f, p) in run.records:
        seen.setdefault((f, p), set()).add(r)
    for (f, p), ranks in sorted(seen.items()):
        if len(ranks) != run.ranks:
            lack = sorted(set(range(run.ranks)) - ranks)
            raise ReportError(f"{run.source}:{run.line}: incomplete run: phase {p} frame {f} "
                              f"lacks rank(s) {', '.join(map(str, lack))} of {run.ranks}")
    if not run.has("total", 0):
        raise ReportError(f"{run.source}:{run.line}: run has no frame 0 total")


def load_timings(paths: Iterable[str | Path]) -> list[Run]:
    """All runs of all the given CSVs, in order."""
    paths = list(paths)
    if not paths:
        raise ReportError("no timings CSV given")
    runs: list[Run] = []
    for p in paths:
        runs.extend(read_runs(p))
    return runs


# -- summarising ---------------------------------------------------------------

def parse_resolution(text: str) -> tuple[int, int, int]:
    """'64x64x64' (as the CSV holds it) -> (64, 64, 64)."""
    try:
        return scene_parse_resolution(text)
    except ValueError as e:
        raise ReportError(str(e)) from None


def paper_face_values(resolution) -> int:
    """The paper's equation 2: N = 2 (LW + WH + HL) attenuation values per rank."""
    L, W, H = parse_resolution(resolution) if isinstance(resolution, str) else resolution
    return 2 * (L * W + W * H + H * L)


def group_runs(runs: Sequence[Run]) -> dict[tuple, list[Run]]:
    """Runs by their configuration (Run.config_key), in order of first
    appearance."""
    groups: dict[tuple, list[Run]] = {}
    for r in runs:
        groups.setdefault(r.config_key, []).append(r)
    return groups


def _median(values) -> float:
    v = [x for x in values if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return statistics.median(v) if v else math.nan


def _steady(run: Run, fn) -> float:
    return statistics.median(fn(f) for f in run.steady_frames)


def run_metrics(run: Run) -> dict:
    """One run's numbers (before the median over repeats)."""
    m: dict = {"frames": len(run.frames)}
    for p in SETUP_PHASES:
        m[f"{p}_s"] = run.slowest(p, 0) if run.has(p, 0) else math.nan
    shadow = [m[f"{p}_s"] for p in SHADOW_PHASES]
    m["shadow_s"] = sum(shadow) if not any(math.isnan(x) for x in shadow) else math.nan
    for p in FRAME_PHASES:
        m[f"{p}_s"] = _steady(run, lambda f, p=p: run.slowest(p, f))
    m["frame0_s"] = run.elapsed("total", 0)
    later = run.frames[1:]
    m["frame_s"] = statistics.median(run.elapsed("total", f) for f in later) if later else math.nan

    def rc(f):      # each rank's render and composite, work and waits
        return max(sum(run.records[(r, f, p)][c] for p in ("render", "composite")
                       for c in ("seconds", "wait_seconds")) for r in range(run.ranks))
    m["render_composite_s"] = _steady(run, rc)
    if run.has("shadow.exchange", 0) and run.ranks > 1:
        sent = run.values("shadow.exchange", 0, "bytes_sent")
        recv = run.values("shadow.exchange", 0, "bytes_recv")
        m.update(exchange_bytes_sent_median=statistics.median(sent), exchange_bytes_sent_max=max(sent),
                 exchange_bytes_recv_median=statistics.median(recv), exchange_bytes_recv_max=max(recv))
    else:
        m.update(exchange_bytes_sent_median=math.nan, exchange_bytes_sent_max=math.nan,
                 exchange_bytes_recv_median=math.nan, exchange_bytes_recv_max=math.nan)
    m["composite_bytes_sent_max"] = _steady(run, lambda f: max(run.values("composite", f, "bytes_sent")))
    # Compositing per rank (issue 11): own work median / max, elapsed max,
    # bytes moved (sent + received) and messages sent, median / max over ranks.
    m["composite_median_s"] = _steady(run, lambda f: statistics.median(run.values("composite", f)))
    m["composite_elapsed_s"] = _steady(run, lambda f: run.elapsed("composite", f))

    def moved(f):
        return [a + b for a, b in zip(run.values("composite", f, "bytes_sent"),
                                      run.values("composite", f, "bytes_recv"))]
    m["composite_bytes_median"] = _steady(run, lambda f: statistics.median(moved(f)))
    m["composite_bytes_max"] = _steady(run, lambda f: max(moved(f)))
    m["composite_messages_median"] = _steady(
        run, lambda f: statistics.median(run.values("composite", f, "messages")))
    m["composite_messages_max"] = _steady(run, lambda f: max(run.values("composite", f, "messages")))
    for p in IMBALANCE_PHASES:
        key = f"imbalance_{p}"
        if p in SETUP_PHASES:
            m[key] = run.imbalance(p, 0) if run.has(p, 0) else math.nan
        else:
            m[key] = _steady(run, lambda f, p=p: run.imbalance(p, f))
    for p in WAIT_PHASES:
        key = f"wait_{p}_s"
        if p in SETUP_PHASES:
            m[key] = max(run.values(p, 0, "wait_seconds")) if run.has(p, 0) else math.nan
        else:
            m[key] = _steady(run, lambda f, p=p: max(run.values(p, f, "wait_seconds")))
    m["wait_total0_s"] = max(run.values("total", 0, "wait_seconds"))
    return m


SUMMARY_COLUMNS = (
    "dataset", "dims", "resolution", "ranks", "blocks", "exchange", "traversal", "shading",
    "width", "height", "device", "composite", "radix", "variant", "runs", "frames",
    *(f"{p}_s" for p in SETUP_PHASES), "shadow_s",
    *(f"{p}_s" for p in FRAME_PHASES), "frame0_s", "frame_s", "render_composite_s",
    "exchange_bytes_sent_median", "exchange_bytes_sent_max",
    "exchange_bytes_recv_median", "exchange_bytes_recv_max",
    "paper_N", "paper_values_bytes", "paper_values_positions_bytes",
    "composite_bytes_sent_max", "composite_median_s", "composite_elapsed_s",
    "composite_bytes_median", "composite_bytes_max", "composite_messages_median",
    "composite_messages_max",
    *(f"imbalance_{p}" for p in IMBALANCE_PHASES),
    *(f"wait_{p}_s" for p in WAIT_PHASES), "wait_total0_s",
)


def _sort_key(row: dict):
    ex = row["exchange"]
    return (row["dataset"], row["dims"], row["shading"], parse_resolution(row["resolution"]),
            row["ranks"], EXCHANGE_ORDER.index(ex) if ex in EXCHANGE_ORDER else -1 if not ex else 99,
            ex, row["traversal"], row["width"], row["height"], row["device"], row["blocks"],
            COMPOSITORS.index(row["composite"]) if row["composite"] in COMPOSITORS else 99,
            row["composite"], row["radix"])


# The run parameters a summary row shows in columns of their own, and the
# one whose column has another name.
_SHOWN = ("dataset", "dims", "shadow_resolution", "ranks", "blocks", "exchange", "traversal",
          "shading", "width", "height", "device", "composite", "radix")
_SHOWN_AS = {"shadow_resolution": "resolution"}


def _variants(groups: dict[tuple, list[Run]]) -> dict[tuple, str]:
    """Per configuration, where other configurations share every shown
    column with it: `name=value` of each other parameter that differs among
    them (shadow.method, the table, skipping, an unknown column...), so that
    such rows are told apart; empty where the shown columns already do."""
    params = {k: {**g[0].params, **{c: v for c, v in g[0].extra.items()
                                    if c not in REPEAT_COLUMNS}} for k, g in groups.items()}
    alike: dict[tuple, list[tuple]] = {}
    for k, p in params.items():
        alike.setdefault(tuple(str(p[c]) for c in _SHOWN), []).append(k)
    out = {}
    for keys in alike.values():
        names = sorted({n for k in keys for n in params[k]} - set(_SHOWN))
        varying = [n for n in names if len({str(params[k].get(n, "")) for k in keys}) > 1]
        for k in keys:
            out[k] = " ".join(f"{n}={params[k].get(n, '')}" for n in varying)
    return out


def summarize(runs: Sequence[Run]) -> list[dict]:
    """One row per configuration (SUMMARY_COLUMNS): the median over its runs of
    each run's slowest-rank (or elapsed, see the module's doc) seconds."""
    if not runs:
        raise ReportError("no runs to summarise")
    out = []
    groups = group_runs(runs)
    variant = _variants(groups)
    for key, group in groups.items():
        p = group[0].params
        metrics = [run_metrics(r) for r in group]
        row = {_SHOWN_AS.get(c, c): p[c] for c in _SHOWN}
        row.update(variant=variant[key], runs=len(group))
        for k in metrics[0]:
            row[k] = _median(m[k] for m in metrics)
        row["frames"] = int(row["frames"])
        N = paper_face_values(p["shadow_resolution"])
        shadowed = p["shading"] == "shadow" and p["ranks"] > 1
        row["paper_N"] = N if shadowed else math.nan
        row["paper_values_bytes"] = 4 * N if shadowed else math.nan
        row["paper_values_positions_bytes"] = 16 * N if shadowed else math.nan
        out.append({c: row[c] for c in SUMMARY_COLUMNS})
    out.sort(key=_sort_key)
    return out


# -- writing -------------------------------------------------------------------

def _atomic_write(path: Path, write) -> Path:
    return atomic_write(path, write)


def _fmt(v) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return ""
        if v.is_integer() and abs(v) < 2**53:
            return str(int(v))
        return repr(v)
    return str(v)


def write_summary_csv(rows: Sequence[dict], path: str | Path) -> Path:
    buf = io.StringIO(newline="")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(SUMMARY_COLUMNS)
    for r in rows:
        w.writerow([_fmt(r[c]) for c in SUMMARY_COLUMNS])
    data = buf.getvalue().encode()
    return _atomic_write(Path(path), lambda f: f.write(data))


def read_summary_csv(path: str | Path) -> list[dict]:
    """summary.csv back as dicts (numbers as int/float, empty as nan)."""
    out = []
    with open(path, newline="") as f:
        for raw in csv.DictReader(f):
            row = {}
            for k, v in raw.items():
                if k in ("dataset", "dims", "resolution", "blocks", "exchange", "traversal",
                         "shading", "device", "composite"):
                    row[k] = v
                elif v == "":
                    row[k] = math.nan
                else:
                    row[k] = float(v) if any(c in v for c in ".eEn") else int(v)
            out.append(row)
    return out


def _ms(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{1e3 * v:.1f}"


def _bytes(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    for unit, s in (("MiB", 2**20), ("KiB", 2**10)):
        if v >= s:
            return f"{v / s:.1f} {unit}"
    return f"{int(v)} B"


# The columns summary.md's tables show only where they vary among the rows
# (heading, value of a row): without them two configurations that differ only
# there would be two rows that look the same.
_MD_COLUMNS = {
    "dataset": ("dataset", lambda r: r["dataset"] + (f" ({r['variant']})" if r["variant"] else "")),
    "dims": ("dims", lambda r: r["dims"]),
    "blocks": ("blocks", lambda r: r["blocks"]),
    "exchange": ("exchange", lambda r: r["exchange"] or "-"),
    "traversal": ("traversal", lambda r: r["traversal"] or "-"),
    "shading": ("shading", lambda r: r["shading"]),
    "image": ("image", lambda r: f"{r['width']}x{r['height']}"),
    "device": ("device", lambda r: r["device"]),
    "method": ("composite", lambda r: _method(r)),
    "frames": ("frames", lambda r: str(r["frames"])),      # runs of another frame count
}


def _varying(rows: Sequence[dict], names) -> list[tuple[str, Callable]]:
    return [_MD_COLUMNS[n] for n in names if len({_MD_COLUMNS[n][1](r) for r in rows}) > 1]


def summary_markdown(rows: Sequence[dict], title: str | None = None) -> str:
    """A short Markdown table (milliseconds, slowest rank, median over runs);
    the parameters its tables do not always show get a column where they
    vary among the rows, so that every row is told apart."""
    lines = [f"# {title}" if title else "# Timings summary", ""]
    devices = sorted({r["device"] for r in rows})
    lines.append("Device: " + "; ".join(f"`{d}`" for d in devices) + ".")
    lines.append("")
    lines.append("Milliseconds, slowest rank's own work, median over runs (frame 0 total and "
                 "render+composite are elapsed, waits included; render+composite from the "
                 "frames after the first). Bytes: shadow.exchange `bytes_sent` per rank "
                 "(median / max over ranks); the paper's N = 2(LW+WH+HL) values per rank "
                 "are 4N bytes (and 16N with the 3N vertex positions the paper's allreduce sends).")
    lines.append("")
    more = _varying(rows, ("dims", "blocks", "traversal", "shading", "image", "device", "method",
                           "frames"))
    head = ("| dataset | res | ranks | exchange | " + "".join(f"{h} | " for h, _ in more)
            + "runs | local | exchange | global | shadow "
            "| render | composite | frame 0 total | render+composite | sent (median / max) | paper 4N |")
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        sent = ("-" if math.isnan(r["exchange_bytes_sent_max"]) else
                f"{_bytes(r['exchange_bytes_sent_median'])} / {_bytes(r['exchange_bytes_sent_max'])}")
        name = _MD_COLUMNS["dataset"][1](r)
        lines.append(
            f"| {name} | {r['resolution']} | {r['ranks']} | {r['exchange'] or '-'} | "
            + "".join(f"{v(r)} | " for _, v in more) + f"{r['runs']} "
            f"| {_ms(r['shadow.local_s'])} | {_ms(r['shadow.exchange_s'])} | {_ms(r['shadow.global_s'])} "
            f"| {_ms(r['shadow_s'])} | {_ms(r['render_s'])} | {_ms(r['composite_s'])} "
            f"| {_ms(r['frame0_s'])} | {_ms(r['render_composite_s'])} | {sent} "
            f"| {_bytes(r['paper_values_bytes'])} |")
    lines.append("")
    lines += ["Compositing: the composite phase per rank, own work (median / slowest rank), "
              "elapsed with waits (slowest), bytes sent + received and messages sent per rank "
              "(median / max over ranks).", ""]
    more = _varying(rows, ("dataset", "dims", "blocks", "exchange", "traversal", "shading",
                           "device", "frames"))
    head = ("| " + "".join(f"{h} | " for h, _ in more) + "ranks | image | res | method "
            "| composite median / max | elapsed max "
            "| bytes (median / max) | messages (median / max) |")
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        lines.append(
            "| " + "".join(f"{v(r)} | " for _, v in more)
            + f"{r['ranks']} | {r['width']}x{r['height']} | {r['resolution']} | {_method(r)} "
            f"| {_ms(r['composite_median_s'])} / {_ms(r['composite_s'])} "
            f"| {_ms(r['composite_elapsed_s'])} "
            f"| {_bytes(r['composite_bytes_median'])} / {_bytes(r['composite_bytes_max'])} "
            f"| {r['composite_messages_median']:g} / {r['composite_messages_max']:g} |")
    lines.append("")
    return "\n".join(lines)


def write_text(path: str | Path, text: str) -> Path:
    data = text.encode()
    return _atomic_write(Path(path), lambda f: f.write(data))


# -- figures -------------------------------------------------------------------

PHASE_COLOURS = dict(zip((*SHADOW_PHASES, *FRAME_PHASES[:2]),
                         ("#4c72b0", "#dd8452", "#55a868", "#8c8c8c", "#c7c7c7")))
EXCHANGE_STYLE = {"allreduce": ("#c44e52", "o", ""), "allgather": ("#4c72b0", "s", "//"),
                  "exit-faces": ("#55a868", "^", ".."), "": ("#333333", "D", "")}


def _figure(w, h):
    report_extra("matplotlib")
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    return Figure(figsize=(w, h), layout="constrained")


def _save(fig, path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    data = buf.getvalue()
    return _atomic_write(Path(path), lambda f: f.write(data))


def _datasets(rows):
    out = []
    for r in rows:
        k = (r["dataset"], r["dims"])
        if k not in out:
            out.append(k)
    return out


def _shadow_rows(rows):
    return [r for r in rows if r["shading"] == "shadow"]


def _res_n(r) -> int:
    return max(parse_resolution(r["resolution"]))


def default_resolution(rows: Sequence[dict]) -> str:
    """The resolution of the Figure 6 analogue: the paper's 64^3 if measured,
    else the one measured at the most rank counts (the largest of those)."""
    rows = _shadow_rows(rows) or list(rows)
    if not rows:
        raise ReportError("no configurations")
    res = {r["resolution"] for r in rows}
    if "64x64x64" in res:
        return "64x64x64"
    return max(res, key=lambda s: (len({r["ranks"] for r in rows if r["resolution"] == s}),
                                   parse_resolution(s)))


def _title(t, fig):
    if t:
        fig.suptitle(t, fontsize=10)


def _suffix_modes(rows):
    ex = {r["exchange"] for r in rows}
    return [m for m in EXCHANGE_ORDER if m in ex] + sorted(ex - set(EXCHANGE_ORDER) - {""})


def plot_shadow_phases(rows: Sequence[dict], path: str | Path, title: str | None = None) -> Path:
    """Figure 5 analogue: per dataset, bars over (resolution, ranks); per
    exchange mode a stack of shadow.local / exchange / global, and a stack of
    render / composite beside them; ms, slowest rank, median over runs."""
    rows = _shadow_rows(rows)
    if not rows:
        raise ReportError("no shading = \"shadow\" runs: nothing for the shadow-phase figure")
    sets = _datasets(rows)
    fig = _figure(max(8.0, 0.9 * len({(r['resolution'], r['ranks']) for r in rows}) + 3), 3.6 * len(sets))
    axes = fig.subplots(len(sets), 1, squeeze=False)[:, 0]
    from matplotlib.patches import Patch
    for ax, (ds, dims) in zip(axes, sets):
        sub = [r for r in rows if (r["dataset"], r["dims"]) == (ds, dims)]
        configs = sorted({(r["resolution"], r["ranks"]) for r in sub},
                         key=lambda c: (parse_resolution(c[0]), c[1]))
        x, ticks, labels = 0.0, [], []
        for res, P in configs:
            cfg = [r for r in sub if (r["resolution"], r["ranks"]) == (res, P)]
            cfg.sort(key=lambda r: EXCHANGE_ORDER.index(r["exchange"]) if r["exchange"] in EXCHANGE_ORDER else -1)
            start = x
            for r in cfg:
                bottom = 0.0
                for p in SHADOW_PHASES:
                    v = r[f"{p}_s"]
                    v = 0.0 if math.isnan(v) else 1e3 * v
                    ax.bar(x, v, 0.8, bottom=bottom, color=PHASE_COLOURS[p],
                           hatch=EXCHANGE_STYLE.get(r["exchange"], ("", "", ""))[2], edgecolor="white",
                           linewidth=0.5)
                    bottom += v
                x += 1
            bottom = 0.0
            for p in ("render", "composite"):
                v = _median(r[f"{p}_s"] for r in cfg)
                v = 0.0 if math.isnan(v) else 1e3 * v
                ax.bar(x, v, 0.8, bottom=bottom, color=PHASE_COLOURS[p], edgecolor="black", linewidth=0.5)
                bottom += v
            ticks.append((start + x) / 2)
            labels.append(f"{_res_n(cfg[0])}³\n{P} rank{'s' if P > 1 else ''}")
            x += 1.6
        ax.set_xticks(ticks, labels, fontsize=8)
        ax.set_ylabel("time (ms)")
        ax.set_title(f"{ds} ({dims}): shadow volume sub-phases vs render + composite", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        modes = _suffix_modes(sub)
        handles = [Patch(color=PHASE_COLOURS[p], label=p) for p in (*SHADOW_PHASES, "render", "composite")]
        handles += [Patch(facecolor="white", edgecolor="black", hatch=EXCHANGE_STYLE[m][2] or None,
                          label=f"exchange: {m}") for m in modes if m in EXCHANGE_STYLE]
        ax.legend(handles=handles, fontsize=7, ncols=2, loc="upper left")
    _title(title, fig)
    return _save(fig, path)


def plot_scaling(rows: Sequence[dict], path: str | Path, resolution: str | None = None,
                 title: str | None = None) -> Path:
    """Figure 6 analogue: frame 0 total (set-up included) and the amortised
    per-frame render + composite against ranks at one shadow resolution, one
    line per exchange mode (the 1-rank run, which exchanges nothing, starts
    every line); elapsed of the slowest rank, ms, median over runs."""
    rows = _shadow_rows(rows)
    if not rows:
        raise ReportError("no shading = \"shadow\" runs: nothing for the scaling figure")
    res = resolution or default_resolution(rows)
    sel = [r for r in rows if r["resolution"] == res]
    if not sel:
        have = ", ".join(sorted({r["resolution"] for r in rows}, key=parse_resolution))
        raise ReportError(f"no runs at shadow resolution {res} (have {have})")
    sets = _datasets(sel)
    fig = _figure(6.5 * len(sets), 4.2)
    axes = fig.subplots(1, len(sets), squeeze=False)[0]
    for ax, (ds, dims) in zip(axes, sets):
        sub = [r for r in sel if (r["dataset"], r["dims"]) == (ds, dims)]
        base = [r for r in sub if r["ranks"] == 1]
        modes = _suffix_modes([r for r in sub if r["ranks"] > 1]) or [""]
        for m in modes:
            pts = sorted(base + [r for r in sub if r["exchange"] == m and r["ranks"] > 1],
                         key=lambda r: r["ranks"])
            col, mk, _ = EXCHANGE_STYLE.get(m, ("#000000", "x", ""))
            P = [r["ranks"] for r in pts]
            ax.plot(P, [1e3 * r["frame0_s"] for r in pts], marker=mk, color=col,
                    label=f"frame 0 total, {m or 'no exchange'}")
            ax.plot(P, [1e3 * r["render_composite_s"] for r in pts], marker=mk, color=col,
                    linestyle="--", alpha=0.8, label=f"render+composite, later frames, {m or '-'}")
        _ranks_axes(ax, sub, "time (ms, slowest rank, elapsed)",
                    f"{ds} ({dims}), shadow {res} per rank")
        ax.legend(fontsize=7)
    _title(title, fig)
    return _save(fig, path)


def _ranks_axes(ax, rows, ylabel: str, title: str) -> None:
    """Log-log axes against MPI ranks, ticked at the rank counts measured."""
    allp = sorted({r["ranks"] for r in rows})
    ax.set_xscale("log", base=2)
    ax.set_xticks(allp, [str(p) for p in allp])
    ax.set_yscale("log")
    ax.set_xlabel("MPI ranks")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")


def plot_bytes(rows: Sequence[dict], path: str | Path, title: str | None = None) -> Path:
    """Bytes of shadow.exchange per rank (median and max over ranks) against
    ranks, one panel per shadow resolution, one colour per exchange mode,
    with the paper's 4N (values) and 16N (values + 3N positions) per rank."""
    rows = [r for r in _shadow_rows(rows) if r["ranks"] > 1
            and not math.isnan(r["exchange_bytes_sent_max"])]
    if not rows:
        raise ReportError("no multi-rank shadow runs: nothing for the bytes figure")
    ds0 = _datasets(rows)[0]
    rows = [r for r in rows if (r["dataset"], r["dims"]) == ds0]
    resolutions = sorted({r["resolution"] for r in rows}, key=parse_resolution)
    fig = _figure(4.3 * len(resolutions), 4.6)
    axes = fig.subplots(1, len(resolutions), squeeze=False)[0]
    for ax, res in zip(axes, resolutions):
        sub = [r for r in rows if r["resolution"] == res]
        for m in _suffix_modes(sub):
            pts = sorted((r for r in sub if r["exchange"] == m), key=lambda r: r["ranks"])
            col, mk, _ = EXCHANGE_STYLE.get(m, ("#000000", "x", ""))
            P = [r["ranks"] for r in pts]
            ax.plot(P, [r["exchange_bytes_sent_median"] for r in pts], marker=mk, color=col,
                    label=f"{m} median")
            ax.plot(P, [r["exchange_bytes_sent_max"] for r in pts], marker=mk, color=col,
                    linestyle=":", mfc="none", label=f"{m} max")
        N = paper_face_values(res)
        ax.axhline(4 * N, color="black", linestyle="--", linewidth=1, label="paper: 4N (values)")
        ax.axhline(16 * N, color="grey", linestyle="-.", linewidth=1,
                   label="paper: 16N (values + 3N positions)")
        _ranks_axes(ax, sub, "bytes sent per rank", f"shadow {res} per rank (N = {N})")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=4, fontsize=7)
    _title(title or f"{ds0[0]} ({ds0[1]}): face exchange (shadow.exchange bytes_sent)", fig)
    return _save(fig, path)


def plot_imbalance(rows: Sequence[dict], path: str | Path, resolution: str | None = None,
                   title: str | None = None) -> Path:
    """Left: slowest rank / median rank per phase against ranks (median over
    exchange modes and runs).  Right: the largest wait_seconds of the exchange
    and of the compositing, per exchange mode.  At one shadow resolution."""
    rows = [r for r in _shadow_rows(rows) if r["ranks"] > 1]
    if not rows:
        raise ReportError("no multi-rank shadow runs: nothing for the imbalance figure")
    res = resolution or default_resolution(rows)
    sel = [r for r in rows if r["resolution"] == res]
    if not sel:
        raise ReportError(f"no multi-rank runs at shadow resolution {res}")
    ds0 = _datasets(sel)[0]
    sel = [r for r in sel if (r["dataset"], r["dims"]) == ds0]
    fig = _figure(11, 4.0)
    a1, a2 = fig.subplots(1, 2)
    allp = sorted({r["ranks"] for r in sel})
    w = 0.8 / len(IMBALANCE_PHASES)
    for i, p in enumerate(IMBALANCE_PHASES):
        vals = [_median(r[f"imbalance_{p}"] for r in sel if r["ranks"] == P) for P in allp]
        a1.bar([k + (i - (len(IMBALANCE_PHASES) - 1) / 2) * w for k in range(len(allp))], vals, w,
               color=PHASE_COLOURS[p], label=p, edgecolor="black", linewidth=0.4)
    a1.axhline(1.0, color="black", linewidth=0.8)
    a1.set_xticks(range(len(allp)), [str(p) for p in allp])
    a1.set_xlabel("MPI ranks")
    a1.set_ylabel("slowest rank / median rank")
    a1.set_title("imbalance (own work)", fontsize=10)
    a1.legend(fontsize=7)
    a1.grid(axis="y", alpha=0.3)
    for m in _suffix_modes(sel):
        pts = sorted((r for r in sel if r["exchange"] == m), key=lambda r: r["ranks"])
        col, mk, _ = EXCHANGE_STYLE.get(m, ("#000000", "x", ""))
        P = [r["ranks"] for r in pts]
        a2.plot(P, [1e3 * r["wait_shadow.exchange_s"] for r in pts], marker=mk, color=col,
                label=f"before shadow.exchange, {m}")
        a2.plot(P, [1e3 * r["wait_composite_s"] for r in pts], marker=mk, color=col, linestyle="--",
                label=f"in composite, {m}")
    a2.set_xscale("log", base=2)
    a2.set_xticks(allp, [str(p) for p in allp])
    a2.set_xlabel("MPI ranks")
    a2.set_ylabel("largest wait_seconds (ms)")
    a2.set_title("waiting for other ranks", fontsize=10)
    a2.grid(alpha=0.3)
    a2.legend(fontsize=7)
    _title(title or f"{ds0[0]} ({ds0[1]}), shadow {res} per rank", fig)
    return _save(fig, path)


def _method(r) -> str:
    return r["composite"] + (f" k={r['radix']}" if r["composite"] == "radix-k" else "")


COMPOSITE_STYLE = {"direct-send": ("#333333", "o"), "binary-swap": ("#c44e52", "s"),
                   "radix-k": ("#4c72b0", "^")}


def plot_composite(rows: Sequence[dict], path: str | Path, title: str | None = None) -> Path:
    """Compositing against ranks, one line per method (and k): left, the
    composite phase's time per rank (median over ranks, solid; the slowest,
    dotted; own work, waits excluded); right, bytes a rank moves (sent +
    received, median solid, max dotted).  The first dataset, image size and
    shading only."""
    rows = [r for r in rows if r["ranks"] > 1]
    if not rows:
        raise ReportError("no multi-rank runs: nothing for the composite figure")
    r0 = rows[0]
    rows = [r for r in rows if (r["dataset"], r["dims"], r["width"], r["height"], r["shading"])
            == (r0["dataset"], r0["dims"], r0["width"], r0["height"], r0["shading"])]
    fig = _figure(10, 4.2)
    a1, a2 = fig.subplots(1, 2)
    methods = []
    for r in rows:
        if _method(r) not in methods:
            methods.append(_method(r))
    for i, m in enumerate(methods):
        pts = {}
        for r in rows:                       # median over other parameters at one P
            if _method(r) == m:
                pts.setdefault(r["ranks"], []).append(r)
        P = sorted(pts)
        col, mk = COMPOSITE_STYLE.get(m.split()[0], ("#000000", "x"))
        if m.startswith("radix-k") and i % 2:
            col = "#55a868"
        for ax, med, mx, scale in ((a1, "composite_median_s", "composite_s", 1e3),
                                   (a2, "composite_bytes_median", "composite_bytes_max", 1.0)):
            ax.plot(P, [scale * _median(r[med] for r in pts[p]) for p in P], marker=mk,
                    color=col, label=f"{m} median")
            ax.plot(P, [scale * _median(r[mx] for r in pts[p]) for p in P], marker=mk, color=col,
                    linestyle=":", mfc="none", label=f"{m} max")
    _ranks_axes(a1, rows, "composite per rank (ms, own work)", "composite time")
    _ranks_axes(a2, rows, "bytes sent + received per rank", "composite bytes")
    a1.legend(fontsize=7)
    _title(title or f"{r0['dataset']} ({r0['dims']}), {r0['width']}x{r0['height']}, "
           f"{r0['shading']}: compositing", fig)
    return _save(fig, path)


REPORT_FILES = ("summary.csv", "summary.md", "composite.png", "shadow_phases.png", "scaling.png",
                "exchange_bytes.png", "imbalance.png")


def write_report(paths: Iterable[str | Path], outdir: str | Path, title: str | None = None,
                 resolution: str | None = None) -> list[Path]:
    """Reads the CSVs and writes REPORT_FILES (the figures that have data) to outdir."""
    runs = load_timings(paths)
    rows = summarize(runs)
    if resolution is not None:
        resolution = "x".join(map(str, parse_resolution(resolution)))
        have = {r["resolution"] for r in _shadow_rows(rows)}
        if resolution not in have:
            raise ReportError(f"no runs at shadow resolution {resolution} (have "
                              f"{', '.join(sorted(have, key=parse_resolution)) or 'none'})")
    out = Path(outdir)
    written = [write_summary_csv(rows, out / "summary.csv"),
               write_text(out / "summary.md", summary_markdown(rows, title))]
    if any(r["ranks"] > 1 for r in rows):
        written.append(plot_composite(rows, out / "composite.png"))
    if not _shadow_rows(rows):
        return written
    written.append(plot_shadow_phases(rows, out / "shadow_phases.png", title))
    written.append(plot_scaling(rows, out / "scaling.png", resolution, title))
    if any(r["ranks"] > 1 for r in _shadow_rows(rows)):
        written.append(plot_bytes(rows, out / "exchange_bytes.png"))
        written.append(plot_imbalance(rows, out / "imbalance.png", resolution))
    return written


# == Studies (issue 9): Figure 9, speed against error, spread over repeats, the
# machine stamp, a Thicket/Hatchet export and a README.md that shows them. ==========

def machine_stamp(devices: Sequence[str] = ()) -> dict:
    """The machine, the device(s) and the versions, for every report."""
    import os
    import platform
    import subprocess
    from importlib import metadata
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    vers = {}
    for pkg in ("miniapp-shadows", "numpy", "pyopencl", "pocl-binary-distribution", "mpi4py",
                "mpich", "h5py", "matplotlib", "scikit-image"):
        try:
            vers[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    try:
        from mpi4py import MPI
        mpi = MPI.Get_library_version().splitlines()[0].strip()
    except Exception:          # noqa: BLE001 - a stamp never fails a report
        mpi = "?"
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, cwd=Path(__file__).parent, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {"host": platform.node(), "os": platform.platform(), "cpu": cpu,
            "cores": os.cpu_count(), "python": platform.python_version(), "mpi": mpi,
            "versions": vers, "commit": commit, "devices": sorted(set(devices))}


def stamp_markdown(stamp: dict) -> str:
    v = ", ".join(f"{k} {x}" for k, x in stamp["versions"].items())
    return (f"Measured on device(s) (the timings' `device` column): "
            f"{'; '.join(f'`{d}`' for d in stamp['devices']) or '-'}. "
            f"Report made on: Machine: `{stamp['host']}`, {stamp['cpu']}, {stamp['cores']} cores, "
            f"{stamp['os']}. MPI: {stamp['mpi']}. Python {stamp['python']}; {v}."
            + (f" Commit `{stamp['commit']}`." if stamp["commit"] else ""))


def figure9_metrics(fig9_dir) -> list[dict]:
    """Per shadow resolution of a `miniapp-sweep --figure9` folder: PSNR, SSIM,
    RMSE against `exact`, and the run's seconds (shadow phases, a frame's
    render + composite, slowest rank) from its timings."""
    import json as _json
    import numpy as np
    from .accuracy import image_error
    d = Path(fig9_dir)
    try:
        meta = _json.loads((d / "figure9.json").read_text())
        ref = np.load(d / "exact.npy")
    except (OSError, ValueError) as e:
        raise ReportError(f"{d}: not a figure9 folder ({e})") from None

    def secs(name):
        runs = read_runs(d / f"{name}.timings.csv")
        m = run_metrics(runs[-1])
        return m
    out = []
    ex = secs("exact")
    for r in meta["resolutions"]:
        img = np.load(d / f"shadow-{r}.npy")
        e = image_error(img, ref)
        m = secs(f"shadow-{r}")
        out.append({"resolution": r, **e, "shadow_s": m["shadow_s"],
                    "frame_s": m["render_composite_s"], "frame0_s": m["frame0_s"]})
    out.append({"resolution": "exact", "rmse": 0.0, "psnr": math.inf, "ssim": 1.0,
                "max_alpha_diff": 0.0, "shadow_s": 0.0, "frame_s": ex["render_composite_s"],
                "frame0_s": ex["frame0_s"]})
    return out


def plot_figure9(fig9_dir, path, title: str | None = None) -> Path:
    """Figure 9's kind: one image per shadow resolution with PSNR and SSIM against
    `exact` (not a finer shadow volume, as the paper did), a close-up crop in the
    upper left of each, and `exact` last."""
    import json as _json
    import numpy as np
    d = Path(fig9_dir)
    meta = _json.loads((d / "figure9.json").read_text())
    mets = {m["resolution"]: m for m in figure9_metrics(d)}
    names = [f"shadow-{r}" for r in meta["resolutions"]] + ["exact"]
    fig = _figure(2.7 * len(names), 3.1)
    axes = fig.subplots(1, len(names), squeeze=False)[0]
    cx, cy, cs = meta.get("crop", [0.3, 0.3, 0.3])
    for ax, name in zip(axes, names):
        img = np.load(d / f"{name}.npy")
        rgb = np.clip(img[..., :3], 0, 1)
        h, w = rgb.shape[:2]
        ax.imshow(rgb, origin="upper")
        x0, y0, s = int(cx * w), int(cy * h), max(4, int(cs * min(w, h)))
        crop = rgb[y0:y0 + s, x0:x0 + s]
        ins = ax.inset_axes([0.0, 0.6, 0.4, 0.4])
        ins.imshow(crop, interpolation="nearest")
        ins.set_xticks([]); ins.set_yticks([])
        for sp in ins.spines.values():
            sp.set_color("yellow")
        ax.add_patch(__import__("matplotlib.patches", fromlist=["Rectangle"]).Rectangle(
            (x0, y0), s, s, fill=False, edgecolor="yellow", linewidth=0.8))
        ax.set_xticks([]); ax.set_yticks([])
        if name == "exact":
            ax.set_title("exact (reference)", fontsize=9)
        else:
            r = int(name.split("-")[1])
            m = mets[r]
            ax.set_title(f"{r}³: PSNR {m['psnr']:.1f} dB, SSIM {m['ssim']:.3f}", fontsize=9)
    _title(title or f"{meta['dataset']} ({meta['kind']}), {meta['ranks']} rank(s): shadow "
           "resolution against exact", fig)
    return _save(fig, path)


def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point beats on both axes (lower is better
    on both), in order of the first axis."""
    idx = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], math.inf
    for i in idx:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def plot_speed_error(fig9_dir, path, title: str | None = None) -> Path:
    """Speed against error: the shadow phases' seconds against RMSE to `exact`
    per shadow resolution, and `exact`'s frame beside; the Pareto front drawn."""
    mets = figure9_metrics(fig9_dir)
    pts = [m for m in mets if m["resolution"] != "exact"]
    ex = next(m for m in mets if m["resolution"] == "exact")
    fig = _figure(6.4, 4.4)
    ax = fig.subplots()
    xy = [(m["shadow_s"] + m["frame_s"], m["rmse"]) for m in pts] + [(ex["frame_s"], 1e-6)]
    labels = [f"{m['resolution']}³" for m in pts] + ["exact"]
    front = pareto_front(xy)
    for i, ((x, y), lab) in enumerate(zip(xy, labels)):
        ax.scatter([1e3 * x], [y], color="#c44e52" if i in front else "#4c72b0", zorder=3)
        ax.annotate(lab, (1e3 * x, y), fontsize=8, xytext=(4, 3), textcoords="offset points")
    fx = [1e3 * xy[i][0] for i in front]
    fy = [xy[i][1] for i in front]
    ax.step(fx, fy, where="post", color="#c44e52", linewidth=1, label="Pareto front")
    ax.set_xscale("log"); ax.set_yscale("log")
    ax.set_xlabel("shadow volume + one frame (ms, slowest rank); exact: its frame")
    ax.set_ylabel("RMSE against exact (exact drawn at 1e-6)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    _title(title or "speed against error", fig)
    return _save(fig, path)


def plot_spread(runs: Sequence[Run], path, title: str | None = None) -> Path:
    """Medians over repeats with the min-max spread: the shadow phases against
    the shadow resolution (one line per ranks) and frame 0 total against ranks
    (one line per resolution), per data set; shadow runs only."""
    groups = group_runs([r for r in runs if r.params["shading"] == "shadow"])
    if not groups:
        raise ReportError("no shadow runs: nothing for the spread figure")
    per: dict = {}
    for key, g in groups.items():
        p = g[0].params
        ms = [run_metrics(r) for r in g]
        per.setdefault(p["dataset"], []).append({
            "ranks": p["ranks"], "res": max(parse_resolution(p["shadow_resolution"])),
            "exchange": p["exchange"],
            **{k: (statistics.median(v), min(v), max(v)) for k, v in
               (("shadow", [m["shadow_s"] for m in ms]), ("frame0", [m["frame0_s"] for m in ms]),
                ("rc", [m["render_composite_s"] for m in ms]))}})
    sets = list(per)
    fig = _figure(11, 3.4 * len(sets))
    axes = fig.subplots(len(sets), 2, squeeze=False)
    for (a1, a2), ds in zip(axes, sets):
        pts = per[ds]
        for P in sorted({p["ranks"] for p in pts}):
            s = sorted((p for p in pts if p["ranks"] == P), key=lambda p: p["res"])
            for key, ls, lab in (("shadow", "-", "shadow phases"), ("rc", "--", "render+composite")):
                med = [1e3 * p[key][0] for p in s]
                err = [[1e3 * (p[key][0] - p[key][1]) for p in s], [1e3 * (p[key][2] - p[key][0]) for p in s]]
                a1.errorbar([p["res"] for p in s], med, yerr=err, linestyle=ls, marker="o",
                            markersize=3, capsize=2, label=f"{lab}, {P} rank{'s' if P > 1 else ''}")
        a1.set_xscale("log", base=2); a1.set_yscale("log")
        res = sorted({p["res"] for p in pts})
        a1.set_xticks(res, [f"{r}³" for r in res])
        a1.set_xlabel("shadow resolution per rank"); a1.set_ylabel("ms (median, min-max bars)")
        a1.set_title(f"{ds}: against the shadow resolution", fontsize=10)
        a1.grid(alpha=0.3, which="both"); a1.legend(fontsize=6)
        for R in res:
            s = sorted((p for p in pts if p["res"] == R), key=lambda p: p["ranks"])
            med = [1e3 * p["frame0"][0] for p in s]
            err = [[1e3 * (p["frame0"][0] - p["frame0"][1]) for p in s],
                   [1e3 * (p["frame0"][2] - p["frame0"][0]) for p in s]]
            a2.errorbar([p["ranks"] for p in s], med, yerr=err, marker="o", markersize=3, capsize=2,
                        label=f"frame 0 total, {R}³")
        Ps = sorted({p["ranks"] for p in pts})
        base = [p for p in pts if p["ranks"] == Ps[0] and p["res"] == res[0]]
        if base:
            t0 = 1e3 * base[0]["frame0"][0]
            a2.plot(Ps, [t0 * Ps[0] / P for P in Ps], color="black", linestyle=":", label="ideal")
        _ranks_axes(a2, [{"ranks": P} for P in Ps], "ms (median, min-max bars)",
                    f"{ds}: frame 0 total against ranks")
        a2.legend(fontsize=6)
    _title(title, fig)
    return _save(fig, path)


def export_thicket(runs: Sequence[Run], path) -> Path:
    """The timings in Hatchet's literal format, which hatchet.GraphFrame.from_literal
    and thicket.Thicket.from_literal read: a JSON object whose "profiles" hold
    one {"metadata": the run's parameters, "literal": [tree]} per run; the tree's
    root `frame` has the phases as children (shadow.* under `shadow`), metrics
    `time` (the slowest rank's own seconds: frame 0 for the set-up phases, the
    median of the later frames for the per-frame ones) and `time (inc)`.
    `read_thicket` makes them one Thicket ensemble."""
    import json as _json
    profiles = []
    for i, run in enumerate(runs):
        m = run_metrics(run)

        def node(name, secs, children=()):
            secs = 0.0 if secs is None or (isinstance(secs, float) and math.isnan(secs)) else float(secs)
            inc = secs + sum(c["metrics"]["time (inc)"] for c in children)
            return {"frame": {"name": name, "type": "phase"},
                    "metrics": {"time": secs, "time (inc)": inc}, "children": list(children)}
        shadow = node("shadow", 0.0, [node(p, m[f"{p}_s"]) for p in SHADOW_PHASES])
        kids = [node("build", m["build_s"]), node("load", m["load_s"]), shadow,
                node("render", m["render_s"]), node("composite", m["composite_s"]),
                node("write", m["write_s"])]
        profiles.append({"metadata": {"run": i, "source": run.source, "line": run.line,
                                      **run.params}, "literal": [node("frame", 0.0, kids)]})
    data = _json.dumps({"format": "hatchet-literal", "profiles": profiles}, indent=1).encode()
    return _atomic_write(Path(path), lambda f: f.write(data))


def read_thicket(path):
    """An export_thicket file as one thicket.Thicket (needs llnl-thicket: the
    `thicket` extra); each run a profile, its parameters in the metadata."""
    import json as _json
    import pandas as pd
    import thicket as th
    doc = _json.loads(Path(path).read_text())
    tks = []
    for p in doc["profiles"]:
        tk = th.Thicket.from_literal(p["literal"])
        tk.metadata = pd.DataFrame([p["metadata"]], index=pd.Index(tk.profile, name="profile"))
        tks.append(tk)
    return th.Thicket.concat_thickets(tks) if len(tks) > 1 else tks[0]


def write_study_readme(out_dir, rows: Sequence[dict], files: Sequence[str], title: str | None,
                       stamp: dict, fig9: list[dict] | None = None, extra_md: str = "") -> Path:
    """README.md of a report folder: the figures with their numbers, stamped."""
    L = [f"# {title or 'Scaling study'}", "", stamp_markdown(stamp), ""]
    caps = {"composite.png": "Compositing against ranks: the composite phase's time and the "
                             "bytes a rank moves, per method",
            "shadow_phases.png": "Figure 5's kind: shadow sub-phases against render + composite "
                                 "per resolution x ranks, per data set",
            "scaling.png": "Figure 6's kind: frame time against ranks",
            "spread.png": "Medians over repeats with the min-max spread, and the ideal strong-scaling line",
            "imbalance.png": "Per-rank imbalance per sub-phase, and the waits",
            "exchange_bytes.png": "Exchange bytes per rank against the paper's N",
            "figure9.png": "Figure 9's kind: images per shadow resolution against exact, with a close-up",
            "speed_error.png": "Speed against error, with the Pareto front"}
    for f in files:
        if f.endswith(".png"):
            L += [f"## {caps.get(f, f)}", "", f"![{f}]({f})", ""]
    if fig9:
        L += ["### Figure 9's numbers", "", "| shadow resolution | PSNR (dB) | SSIM | RMSE | shadow (ms) | frame (ms) |",
              "|---|---|---|---|---|---|"]
        for m in fig9:
            L.append(f"| {m['resolution']} | {m['psnr']:.2f} | {m['ssim']:.4f} | {m['rmse']:.4f} "
                     f"| {_ms(m['shadow_s'])} | {_ms(m['frame_s'])} |")
        L.append("")
    L += ["## Numbers", "", summary_markdown(rows, None).split("\n", 2)[2], extra_md]
    return write_text(Path(out_dir) / "README.md", "\n".join(L))


def write_study(paths, outdir, title: str | None = None, resolution: str | None = None,
                figure9_dir=None, thicket: bool = True, extra_md: str = "") -> list[Path]:
    """write_report's files, and spread.png, figure9.png and speed_error.png
    (with a figure9 folder), timings.hatchet.json and a stamped README.md."""
    written = write_report(paths, outdir, title, resolution)
    runs = load_timings(paths)
    rows = summarize(runs)
    out = Path(outdir)
    if any(r.params["shading"] == "shadow" for r in runs):
        written.append(plot_spread(runs, out / "spread.png", title))
    fig9 = None
    if figure9_dir is not None:
        written.append(plot_figure9(figure9_dir, out / "figure9.png"))
        written.append(plot_speed_error(figure9_dir, out / "speed_error.png"))
        fig9 = figure9_metrics(figure9_dir)
    if thicket:
        written.append(export_thicket(runs, out / "timings.hatchet.json"))
    stamp = machine_stamp([r["device"] for r in rows])
    written.append(write_study_readme(out, rows, [p.name for p in written], title, stamp, fig9,
                                      extra_md))
    return written
