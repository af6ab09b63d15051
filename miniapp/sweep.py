"""Scaling studies as sweep files (issue 9): configurations, a resumable local
runner, and batch scripts for Slurm, LSF, PBS and Flux.

A sweep file is TOML:

    [sweep]                 # what to run: the cross product of the lists
    name, ranks, resolutions, repeats, frames, datasets, exchange, traversal,
    shading, width, height, data_dir, pin_threads, generate_ranks
    [datasets.NAME]         # how to make each data set (miniapp.datasets)
    kind, dims, blocks, seed, ...
    [scene]                 # overrides applied to every run (nested tables)
    [batch]                 # job scripts, with benchpark/ramble names:
    n_nodes, n_ranks_per_node, n_gpus (per rank), gpus_per_node, cores_per_node,
    timeout, queue, account, pre_exec_cmds, srun_flags, mpiexec_flags (PBS), job_name
    [figure9]               # images per shadow resolution against `exact`
    dataset, ranks, resolutions, crop

Every run goes through the renderer's command line (``miniapp-render SCENE
--set ... --timings CSV``) under a launcher, and its rows are appended to the
sweep's CSV with the configuration's columns (CONFIG_COLUMNS) added to every
row: a configuration already in the CSV is not run again.

No printing here: the runner reports progress through a callback.
"""

from __future__ import annotations

import copy
import csv
import io
import itertools
import json
import math
import os
import re
import shlex
import subprocess
import sys
import time
import tomllib
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from . import datasets as ds
from .atomic import append_text, atomic_write, check_writable, locked
from .errors import MiniappError

SCHEDULERS = ("slurm", "lsf", "pbs", "flux")
CONFIG_COLUMNS = ("sweep", "config", "repeat", "resolution", "frames", "volume", "kind",
                  "stand_in", "pin_threads", "scene_overrides", "launcher", "host_peak_rss_bytes", "load_average")
_SWEEP_KEYS = {"name", "ranks", "resolutions", "repeats", "frames", "datasets", "exchange",
               "traversal", "shading", "width", "height", "data_dir", "pin_threads",
               "generate_ranks"}
_BATCH_KEYS = {"n_nodes", "n_ranks_per_node", "n_gpus", "gpus_per_node", "cores_per_node",
               "timeout", "queue", "account", "pre_exec_cmds", "srun_flags", "mpiexec_flags",
               "job_name", "generate_timeout"}
# PBS's launcher, `mpiexec -n P FLAGS`: Cray PALS's flags unless [batch]
# mpiexec_flags says otherwise ({ppn}: ranks per node, {depth}: cores per rank).
_PBS_FLAGS = "--ppn {ppn} --depth {depth} --cpu-bind depth"
_FIG9_KEYS = {"dataset", "ranks", "resolutions", "crop", "width", "height"}


class SweepError(MiniappError):
    """A sweep file, an override or a sweep run is wrong."""


# ----------------------------------------------------------------------------- reading

def parse_override(text: str) -> tuple[list[str], object]:
    """``sweep.ranks=[1,2]`` -> (["sweep", "ranks"], [1, 2]); bare words are strings."""
    key, eq, raw = text.partition("=")
    parts = _key_parts(key) if eq else None
    if not parts:
        raise SweepError(f"--set {text}: expected section.key=value")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return parts, value


def _key_parts(key: str) -> list[str] | None:
    """A TOML dotted key's parts, quoted ones included (datasets."perlin.v2".dims
    -> ["datasets", "perlin.v2", "dims"]); None if it is not one."""
    try:
        node = tomllib.loads(f"{key.strip()} = 0")
    except tomllib.TOMLDecodeError:
        return None
    parts = []
    while isinstance(node, dict) and len(node) == 1:
        k, node = next(iter(node.items()))
        parts.append(k)
    return parts if parts and all(p.strip() for p in parts) else None


def apply_overrides(table: dict, overrides) -> dict:
    t = copy.deepcopy(table)
    for text in overrides:
        parts, value = parse_override(text)
        node = t
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise SweepError(f"--set {text}: {p} is not a table")
        node[parts[-1]] = value
    return t


def _list(v, what) -> list:
    if v is None:
        return []
    return list(v) if isinstance(v, (list, tuple)) else [v]


def _ints(v, what, lo=1) -> list[int]:
    out = []
    for x in _list(v, what):
        if isinstance(x, bool) or not isinstance(x, int) or x < lo:
            raise SweepError(f"{what}: expected integers >= {lo}, got {x!r}")
        out.append(x)
    if not out:
        raise SweepError(f"{what}: must not be empty")
    return out


def _flatten(table: dict, prefix: str = "") -> list[tuple[str, object]]:
    """(dotted key, value) of every leaf; a key that needs it is quoted, so
    the dotted key reads back as the same parts."""
    out = []
    for k, v in table.items():
        if isinstance(v, dict):
            out += _flatten(v, f"{prefix}{ds.toml_key(k)}.")
        else:
            out.append((f"{prefix}{ds.toml_key(k)}", v))
    return out


def parse_walltime(v) -> int:
    """Minutes from 30, "30", "01:30:00" or "90m"."""
    if isinstance(v, int) and not isinstance(v, bool) and v > 0:
        return v
    s = str(v).strip()
    try:
        if s.endswith("m"):
            return max(1, int(s[:-1]))
        parts = [int(x) for x in s.split(":")]
        if len(parts) == 1:
            return max(1, parts[0])
        if len(parts) == 3:
            return max(1, parts[0] * 60 + parts[1] + (1 if parts[2] else 0))
        if len(parts) == 2:
            return max(1, parts[0] * 60 + parts[1])
    except ValueError:
        pass
    raise SweepError(f"timeout {v!r}: expected minutes, \"HH:MM:SS\" or \"90m\"")


@dataclass(frozen=True)
class Config:
    """One run: a data set on P ranks at one shadow resolution, one exchange, one repeat."""
    dataset: str
    ranks: int
    resolution: int
    exchange: str
    traversal: str
    shading: str
    width: int
    height: int
    frames: int
    repeat: int

    @property
    def key(self) -> str:
        """The configuration's name in the CSV (`config` column) and in file names."""
        return (f"{self.dataset}.P{self.ranks}.R{self.resolution}.{self.exchange}."
                f"{self.traversal}.{self.shading}.{self.width}x{self.height}.f{self.frames}"
                f".rep{self.repeat}")


@dataclass
class Sweep:
    name: str
    path: str
    table: dict
    ranks: list[int]
    resolutions: list[int]
    repeats: int
    frames: int
    datasets: dict                 # name -> DatasetSpec (in the sweep's order)
    exchanges: list[str]
    traversals: list[str]
    shading: str
    width: int
    height: int
    data_dir: Path
    pin_threads: int | None
    generate_ranks: int
    scene: list[tuple[str, object]]          # flattened [scene] overrides
    batch: dict = field(default_factory=dict)
    figure9: dict | None = None

    def configs(self) -> list[Config]:
        out = []
        for d, P, R, x, t, rep in itertools.product(self.datasets, self.ranks, self.resolutions,
                                                    self.exchanges, self.traversals,
                                                    range(1, self.repeats + 1)):
            if P == 1 and (x, t) != (self.exchanges[0], self.traversals[0]):
                continue            # one rank exchanges and traverses nothing: run it once
            out.append(Config(d, P, R, x, t, self.shading, self.width, self.height,
                              self.frames, rep))
        return out

    def scene_sets(self) -> list[str]:
        return [f"{k}={ds._toml_value(v)}" for k, v in self.scene]


def load_sweep(path, overrides=(), data_dir=None) -> Sweep:
    """Read a sweep file, apply ``--set`` overrides, validate."""
    path = Path(path)
    try:
        table = tomllib.loads(path.read_text())
    except OSError as e:
        raise SweepError(f"{path}: cannot read: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"{path}: not valid TOML: {e}") from None
    table = apply_overrides(table, overrides)
    return sweep_from_table(table, str(path), data_dir)


def sweep_from_table(table: dict, where: str = "<sweep>", data_dir=None) -> Sweep:
    for sec in table:
        if sec not in ("sweep", "datasets", "scene", "batch", "figure9"):
            raise SweepError(f"{where}: unknown section [{sec}] (known: sweep, datasets, "
                             "scene, batch, figure9)")
    s = table.get("sweep")
    if not isinstance(s, dict):
        raise SweepError(f"{where}: no [sweep] table")
    if "timeout" in s:          # the emitted jobs read [batch]'s; one here would be ignored
        raise SweepError(f"{where}: [sweep] timeout is not a sweep field: the jobs' time limit "
                         "is [batch] timeout (and [batch] generate_timeout)")
    for k, known in (("sweep", _SWEEP_KEYS), ("batch", _BATCH_KEYS), ("figure9", _FIG9_KEYS)):
        bad = set(table.get(k, {})) - known
        if bad:
            raise SweepError(f"{where}: [{k}] unknown field(s) {', '.join(sorted(bad))} "
                             f"(known: {', '.join(sorted(known))})")
    flags = table.get("batch", {}).get("mpiexec_flags")
    if flags is not None:
        try:
            str(flags).format(ppn=1, depth=1)
        except (KeyError, IndexError, ValueError) as e:
            raise SweepError(f"{where}: batch.mpiexec_flags {flags!r}: only {{ppn}} and {{depth}} "
                             f"may be filled in ({type(e).__name__} {e})") from None
    name = str(s.get("name", Path(where).stem))
    dsets = table.get("datasets", {})
    names = [str(x) for x in _list(s.get("datasets"), "sweep.datasets")] or list(dsets)
    if not names:
        raise SweepError(f"{where}: sweep.datasets is empty")
    specs = {}
    for n in names:
        if n not in dsets:
            raise SweepError(f"{where}: sweep.datasets names {n!r}, but there is no "
                             f"[datasets.{n}] (have: {', '.join(dsets) or 'none'})")
        specs[n] = ds.DatasetSpec.from_table(n, dsets[n])
    exchanges = [str(x) for x in _list(s.get("exchange", "allreduce"), "sweep.exchange")]
    traversals = [str(x) for x in _list(s.get("traversal", "block-walk"), "sweep.traversal")]
    pin = s.get("pin_threads")
    if pin is not None:
        pin = _ints(pin, "sweep.pin_threads")[0]
    dd = data_dir or s.get("data_dir") or f"sweep-data/{name}"
    fig9 = table.get("figure9")
    if fig9 is not None:
        if fig9.get("dataset", names[0]) not in specs:
            raise SweepError(f"{where}: figure9.dataset {fig9.get('dataset')!r} is not in sweep.datasets")
        fig9 = {"dataset": fig9.get("dataset", names[0]), "ranks": _ints(fig9.get("ranks", 1), "figure9.ranks")[0],
                "resolutions": _ints(fig9.get("resolutions", [8, 16, 32, 64]), "figure9.resolutions", 2),
                "crop": [float(x) for x in fig9.get("crop", [0.3, 0.3, 0.3])],
                "width": int(fig9.get("width", s.get("width", 256))),
                "height": int(fig9.get("height", s.get("height", 256)))}
    sw = Sweep(name=name, path=where, table=table,
               ranks=_ints(s.get("ranks", [1]), "sweep.ranks"),
               resolutions=_ints(s.get("resolutions", [32]), "sweep.resolutions", 2),
               repeats=_ints(s.get("repeats", 1), "sweep.repeats")[0],
               frames=_ints(s.get("frames", 2), "sweep.frames")[0],
               datasets=specs, exchanges=exchanges, traversals=traversals,
               shading=str(s.get("shading", "shadow")),
               width=_ints(s.get("width", 256), "sweep.width")[0],
               height=_ints(s.get("height", 256), "sweep.height")[0],
               data_dir=Path(dd).absolute(), pin_threads=pin,
               generate_ranks=_ints(s.get("generate_ranks", 2), "sweep.generate_ranks")[0],
               scene=_flatten(table.get("scene", {})), batch=dict(table.get("batch", {})),
               figure9=fig9)
    check_configs(sw)
    return sw


# ----------------------------------------------------------------------------- commands

def venv_bin(name: str) -> str:
    """A program of this Python's environment (mpiexec, miniapp-render), else PATH's."""
    p = Path(sys.executable).parent / name
    return str(p) if p.exists() else name


def scene_path(sw: Sweep, dataset: str) -> Path:
    return ds.folder(sw.data_dir, sw.datasets[dataset]) / "scene.toml"


def config_sets(sw: Sweep, c: Config) -> list[str]:
    """The --set overrides of one configuration's run: the sweep's [scene]
    ones, then the configuration's own."""
    r = c.resolution
    return sw.scene_sets() + [f"shadow.resolution=[{r},{r},{r}]", f'shadow.exchange="{c.exchange}"',
                              f'shadow.traversal="{c.traversal}"', f'render.shading="{c.shading}"',
                              f"camera.width={c.width}", f"camera.height={c.height}"]


def render_args(sw: Sweep, c: Config, timings: str, render: str | None = None) -> list[str]:
    """miniapp-render's command line for one configuration (no launcher)."""
    args = [render or venv_bin("miniapp-render"), str(scene_path(sw, c.dataset))]
    for s in config_sets(sw, c):
        args += ["--set", s]
    return args + ["--frames", str(c.frames), "--timings", timings]


def check_configs(sw: Sweep) -> None:
    """Every configuration's scene, as its run will read it (the data set's
    scene.toml, datasets.scene_table, with the run's overrides), validated
    now: a bad exchange, shading or [scene] field is one error before any
    data is made or any job is queued, not a failure in every run job."""
    from .scene import apply_overrides, scene_from_table
    seen = set()
    for c in sw.configs():
        key = (c.dataset, c.resolution, c.exchange, c.traversal, c.shading)
        if key in seen:
            continue
        seen.add(key)
        spec = sw.datasets[c.dataset]
        table = ds.scene_table(spec, "volume.h5", c.width, c.height)
        try:
            scene_from_table(apply_overrides(table, config_sets(sw, c)), scene_path(sw, c.dataset))
        except MiniappError as e:
            raise SweepError(f"{sw.path}: configuration {c.key}: {e}") from None


def run_env(sw: Sweep) -> dict:
    env = dict(os.environ)
    if sw.pin_threads:
        # One single-threaded (or N-threaded) PoCL device per rank: honest strong scaling.
        env["POCL_MAX_PTHREAD_COUNT"] = str(sw.pin_threads)
    return env


def config_columns(sw: Sweep, c: Config, launcher: str, peak_rss=None) -> dict:
    spec = sw.datasets[c.dataset]
    return {"sweep": sw.name, "config": c.key, "repeat": c.repeat, "resolution": c.resolution,
            "frames": c.frames, "volume": ds.pattern(sw.data_dir, spec), "kind": spec.kind,
            "stand_in": int(spec.kind != "perlin"), "pin_threads": sw.pin_threads or "",
            "scene_overrides": " ".join(sw.scene_sets()), "launcher": launcher,
            "host_peak_rss_bytes": "" if peak_rss is None else int(peak_rss),
            "load_average": f"{os.getloadavg()[0]:.2f}"}     # the machine's 1-min load after the run


# ----------------------------------------------------------------------------- the CSV

@contextmanager
def _locked(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    with locked(path):
        yield


def done_configs(out, sw: Sweep | None = None) -> set[str]:
    """The `config` values already in a sweep CSV. With `sw`, a configuration
    held for other volume dims than the sweep's, or one of the sweep's held
    with other [scene] overrides or pin_threads, is an error: the key names
    the data set and the run's shape, not the data set's size or the scene,
    so such a row would count as done for a study it does not belong to."""
    p = Path(out)
    if not p.exists() or p.stat().st_size == 0:
        return set()
    # A plain reader and the columns by index: a study's CSV has millions
    # of rows, and a dict a row cost this check 1.5 s at 100 k (every job's
    # --is-done makes it).
    with open(p, newline="") as f:
        r = csv.reader(f)
        header = next(r, [])
        if "config" not in header:
            raise SweepError(f"{out}: not a sweep CSV (no config column); write to a new file")
        at = {name: i for i, name in enumerate(header)}
        ci = at["config"]
        first = {}
        for row in r:
            if len(row) > ci and row[ci] not in first:
                first[row[ci]] = row
    seen = {k: {c: (row[i] if i < len(row) else None) for c, i in at.items()}
            for k, row in first.items()}
    if sw is not None:
        mine = {c.key for c in sw.configs()}
        study = {"scene_overrides": ("[scene] overrides", " ".join(sw.scene_sets())),
                 "pin_threads": ("pin_threads", str(sw.pin_threads or ""))}
        for key, row in seen.items():
            name, dims = key.split(".P", 1)[0], row.get("dims") or ""
            spec = sw.datasets.get(name)
            if spec is not None and dims and dims != "x".join(map(str, spec.dims)):
                raise SweepError(f"{out}: holds {key} for a {dims} volume, but this sweep's "
                                 f"{name} is {'x'.join(map(str, spec.dims))}; write to a new file")
            if key not in mine:
                continue
            for col, (what, want) in study.items():
                have = row.get(col)
                if have is not None and have != want:      # None: a CSV without the column
                    raise SweepError(f"{out}: holds {key} run with {what} {have!r}; this "
                                     f"sweep has {want!r}; write to a new file")
    return set(seen)


def _mentions(path: Path, text: str) -> bool:
    """Whether the file's bytes hold `text` anywhere (a memory map's find:
    no parse and no copy of a study's CSV for a configuration it lacks)."""
    import mmap
    forms = {text.encode(), text.replace('"', '""').encode()}   # as the csv writer quotes it
    with open(path, "rb") as f:
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
            return any(m.find(b) >= 0 for b in forms)


def append_rows(out, rows: list[dict], columns_first=(), unless_config: str | None = None) -> int:
    """Append rows to the sweep CSV under its lock, atomically: after its old
    bytes where its header has every column (atomic.append_text), else
    rewritten with the header widened (old rows get the new columns empty), so a renderer that
    adds columns later is taken as it is.
    With `unless_config`, nothing is appended when the CSV holds that
    configuration already, checked under the lock (a second copy of a job
    that ran at the same time adds nothing). Returns the rows appended."""
    out = Path(out)
    with _locked(out):
        if out.exists() and out.stat().st_size:
            with open(out, newline="") as f:
                r = csv.reader(f)
                header = next(r, [])
                if unless_config is not None and "config" in header \
                        and _mentions(out, unless_config):   # then parse to be sure
                    ci = header.index("config")
                    if any(len(row) > ci and row[ci] == unless_config for row in r):
                        return 0
            if all(k in header for row in rows for k in row):
                # Every column there: the old bytes copied and the rows
                # after them (atomic.append_text), not the CSV parsed and
                # written again (4 s and 533 MB a run at 100 k rows).
                buf = io.StringIO(newline="")
                csv.DictWriter(buf, fieldnames=header, restval="",
                               lineterminator="\n").writerows(rows)
                append_text(out, buf.getvalue())
                return len(rows)
        old_rows, cols = [], list(columns_first)
        if out.exists() and out.stat().st_size:
            with open(out, newline="") as f:
                r = csv.DictReader(f)
                cols = list(r.fieldnames or [])
                old_rows = list(r)
        for row in rows:
            for k in row:
                if k not in cols:
                    cols.append(k)
        buf = io.StringIO(newline="")
        w = csv.DictWriter(buf, fieldnames=cols, restval="", lineterminator="\n")
        w.writeheader()
        w.writerows(old_rows)
        w.writerows(rows)
        data = buf.getvalue().encode()
        atomic_write(out, lambda f: f.write(data))     # as append_text: a link's target, its mode
    return len(rows)


def merge_raw(sw: Sweep, c: Config, raw: Path, out, launcher: str, peak_rss=None) -> int:
    """Rows of one run's --timings CSV, with the configuration added, into `out`,
    unless `out` holds the configuration already (then 0). The `dataset`
    column becomes the sweep's data set name (the file pattern is in
    `volume`). Returns the number of rows appended."""
    with open(raw, newline="") as f:
        r = csv.DictReader(f)
        head = list(r.fieldnames or [])
        rows = list(r)
    if not rows:
        raise SweepError(f"{raw}: the run wrote no timing rows")
    # One run records each (rank, frame, phase) once: more is two runs'
    # rows in one file, which would count as one repeat.
    seen = set()
    for row in rows:
        k = (row.get("rank"), row.get("frame"), row.get("phase"))
        if k in seen:
            raise SweepError(f"{raw}: holds more than one run's rows (rank {k[0]}, frame {k[1]}, "
                             f"phase {k[2]} twice); not merging it into {out}")
        seen.add(k)
    extra = config_columns(sw, c, launcher, peak_rss)
    for row in rows:
        row["dataset"] = c.dataset
        row.update(extra)
    return append_rows(out, rows, columns_first=head + list(CONFIG_COLUMNS), unless_config=c.key)


# ----------------------------------------------------------------------------- local runs

@dataclass
class Progress:
    index: int            # 1-based among the configurations still to run
    total: int
    config: Config | None
    elapsed: float
    remaining: float | None      # estimate, seconds
    skipped: int = 0
    what: str = "run"     # "generate" | "run" | "done" | "figure9"
    note: str = ""


def _wait_rss(cmd, env, log_path) -> tuple[int, int | None]:
    """Run cmd; return (exit status, the largest peak RSS of it and its waited-for
    descendants in bytes, from wait4: under mpiexec, the largest rank's)."""
    with open(log_path, "w") as log:
        p = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
        _, status, ru = os.wait4(p.pid, 0)
        p.returncode = os.waitstatus_to_exitcode(status)
    return p.returncode, ru.ru_maxrss * 1024


def launcher_cmd(launcher: str, ranks: int) -> list[str]:
    return shlex.split(launcher) + ["-n", str(ranks)]


def generate_missing(sw: Sweep, launcher: str | None = None, names=None,
                     progress: Callable[[Progress], None] | None = None, log_dir=None) -> list[str]:
    """Generate every data set that is not complete, under mpiexec on
    sw.generate_ranks ranks (each rank writes its own block files)."""
    launcher = launcher or venv_bin("mpiexec")
    made = []
    for n in names or list(sw.datasets):
        spec = sw.datasets[n]
        if ds.is_complete(sw.data_dir, spec):
            continue
        if progress:
            progress(Progress(0, 0, None, 0.0, None, what="generate", note=ds.describe(spec)))
        log = Path(log_dir or sw.data_dir) / f"generate-{n}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        cmd = launcher_cmd(launcher, min(sw.generate_ranks, spec.nblocks)) + [
            sys.executable, "-m", "miniapp.drivers.sweep", sw.path, "--generate", n,
            "--data-dir", str(sw.data_dir), *sum((["--set", o] for o in _overrides_of(sw)), [])]
        rc, _ = _wait_rss(cmd, run_env(sw), log)
        if rc != 0 or not ds.is_complete(sw.data_dir, spec):
            raise SweepError(f"generating {n} failed (exit {rc}); see {log}:\n"
                             + _tail(log))
        made.append(n)
    return made


def _overrides_of(sw: Sweep) -> list[str]:
    """The sweep's data sets as overrides, so that a child sees what --set changed."""
    return ([f"sweep.datasets={ds._toml_value(list(sw.datasets))}"]
            + [f"{k}={ds._toml_value(v)}" for k, v in _flatten({"datasets": sw.table.get("datasets", {})})])


def _tail(path, n=15) -> str:
    try:
        return "\n".join(Path(path).read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def run_local(sw: Sweep, out, launcher: str | None = None,
              progress: Callable[[Progress], None] | None = None, dry_run: bool = False,
              work_dir=None) -> dict:
    """Run the sweep's configurations that `out` does not hold yet; returns
    {"ran": n, "skipped": n, "rows": n, "seconds": s}."""
    launcher = launcher or venv_bin("mpiexec")
    configs = sw.configs()
    have = done_configs(out, sw)
    todo = [c for c in configs if c.key not in have]
    skipped = len(configs) - len(todo)
    if dry_run or not todo:
        return {"ran": 0, "skipped": skipped, "rows": 0, "seconds": 0.0, "todo": todo}
    generate_missing(sw, launcher, names=sorted({c.dataset for c in todo}), progress=progress)
    work = Path(work_dir or (str(out) + ".runs"))
    work.mkdir(parents=True, exist_ok=True)
    t0, rows, done_work, total_work = time.perf_counter(), 0, 0.0, sum(_weight(c) for c in todo)
    env = run_env(sw)
    for i, c in enumerate(todo, 1):
        el = time.perf_counter() - t0
        rem = el / done_work * (total_work - done_work) if done_work else None
        if progress:
            progress(Progress(i, len(todo), c, el, rem, skipped))
        raw = work / f"{c.key}.{os.getpid()}.csv"      # this run's own: another runner's is another file
        raw.unlink(missing_ok=True)
        cmd = launcher_cmd(launcher, c.ranks) + render_args(sw, c, str(raw))
        rc, rss = _wait_rss(cmd, env, work / f"{c.key}.log")
        if rc != 0 or not raw.exists():
            raise SweepError(f"{c.key}: miniapp-render failed (exit {rc}); see "
                             f"{work / (c.key + '.log')}:\n{_tail(work / (c.key + '.log'))}")
        rows += merge_raw(sw, c, raw, out, shlex.join(launcher_cmd(launcher, c.ranks)), rss)
        raw.unlink()
        Path(str(raw) + ".lock").unlink(missing_ok=True)      # the renderer's, for this file alone
        done_work += _weight(c)
    el = time.perf_counter() - t0
    if progress:
        progress(Progress(len(todo), len(todo), None, el, 0.0, skipped, what="done"))
    return {"ran": len(todo), "skipped": skipped, "rows": rows, "seconds": el, "todo": todo}


def _weight(c: Config) -> float:
    """A rough relative cost for the estimate: start-up plus work that grows with
    the shadow grid and the frames."""
    return 2.0 + c.frames * 0.5 + (c.resolution / 64.0) ** 3


def run_figure9(sw: Sweep, out_dir, launcher: str | None = None,
                progress: Callable[[Progress], None] | None = None) -> Path:
    """Images of [figure9]'s data set at each shadow resolution and with `exact`
    (float32 .npy), and their timings, into out_dir; skips an image that is
    there with the same settings (its NAME.settings.json: the data set and
    the renderer's arguments), re-renders one made with others."""
    if not sw.figure9:
        raise SweepError(f"{sw.path}: no [figure9] table")
    f9 = sw.figure9
    launcher = launcher or venv_bin("mpiexec")
    generate_missing(sw, launcher, names=[f9["dataset"]], progress=progress)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = [("exact", None)] + [("shadow", r) for r in f9["resolutions"]]
    t0 = time.perf_counter()
    for i, (shading, r) in enumerate(runs, 1):
        name = "exact" if r is None else f"shadow-{r}"
        img, stamp = out / f"{name}.npy", out / f"{name}.settings.json"
        c = Config(f9["dataset"], f9["ranks"], r or 2, "allreduce", "block-walk", shading,
                   f9["width"], f9["height"], 2, 1)
        # What the image depends on; an image of other settings (size, [scene],
        # data set) beside the others would be compared as if it were theirs.
        settings = json.dumps({"dataset": sw.datasets[c.dataset].digest(), "ranks": c.ranks,
                               "pin_threads": sw.pin_threads,
                               "args": render_args(sw, c, "")[1:-2]}, indent=1)
        if img.exists() and stamp.exists() and stamp.read_text() == settings:
            continue
        if progress:
            progress(Progress(i, len(runs), None, time.perf_counter() - t0, None,
                              what="figure9", note=name))
        stamp.unlink(missing_ok=True)
        raw = out / f"{name}.timings.csv"
        raw.unlink(missing_ok=True)
        cmd = launcher_cmd(launcher, c.ranks) + render_args(sw, c, str(raw)) + ["--output", str(img)]
        rc, _ = _wait_rss(cmd, run_env(sw), out / f"{name}.log")
        if rc != 0 or not img.exists():
            raise SweepError(f"figure9 {name} failed (exit {rc}):\n{_tail(out / (name + '.log'))}")
        stamp.write_text(settings)
    meta = {"dataset": f9["dataset"], "resolutions": f9["resolutions"], "crop": f9["crop"],
            "ranks": f9["ranks"], "kind": sw.datasets[f9["dataset"]].kind}
    (out / "figure9.json").write_text(json.dumps(meta, indent=1))
    return out


# ----------------------------------------------------------------------------- batch scripts

def nodes_for(sw: Sweep, ranks: int) -> tuple[int, int]:
    """(nodes, ranks per node) for P ranks: [batch] n_nodes if given, else
    ranks per node = n_ranks_per_node, or gpus_per_node // n_gpus when the
    ranks use GPUs, or cores_per_node; nodes = ceil(P / ranks per node)."""
    b = sw.batch
    per = b.get("n_ranks_per_node")
    g, gpn = int(b.get("n_gpus", 0)), int(b.get("gpus_per_node", 0))
    if per is None:
        if g > 0 and gpn > 0:
            per = gpn // g
        else:
            per = int(b.get("cores_per_node", 1))
    per = max(1, int(per))
    if b.get("n_nodes"):
        n = int(b["n_nodes"])
        return n, math.ceil(ranks / n)
    n = math.ceil(ranks / per)
    return n, min(per, ranks)


def _cpus_per_rank(sw: Sweep, per_node: int) -> int:
    cores = int(sw.batch.get("cores_per_node", 0))
    return max(1, cores // per_node) if cores else 1


def _hms(minutes: int) -> str:
    return f"{minutes // 60:02d}:{minutes % 60:02d}:00"


def _quoted(text: str) -> str:
    """A directive's path argument: in double quotes where it has a space (sbatch,
    bsub, qsub and flux read quoted directive arguments), else as it is."""
    return f'"{text}"' if any(ch.isspace() for ch in text) else text


def _header(sched: str, sw: Sweep, job: str, nodes: int, ranks: int, per_node: int,
            minutes: int, logdir: str) -> list[str]:
    b = sw.batch
    # A job name as every scheduler takes it: no blank (an unquoted name with
    # a space was cut at it, or broke the directive) nor shell character.
    job = re.sub(r"[^A-Za-z0-9._+-]", "_", job)
    g = int(b.get("n_gpus", 0))
    cpr = _cpus_per_rank(sw, per_node)
    q, acct = b.get("queue"), b.get("account")
    if sched == "slurm":
        h = [f"#SBATCH --job-name={job}", f"#SBATCH --nodes={nodes}", f"#SBATCH --ntasks={ranks}",
             f"#SBATCH --ntasks-per-node={per_node}", f"#SBATCH --cpus-per-task={cpr}",
             f"#SBATCH --time={_hms(minutes)}", f"#SBATCH --output={_quoted(f'{logdir}/{job}.%j.out')}"]
        if g:
            h.append(f"#SBATCH --gpus-per-task={g}")
        if q:
            h.append(f"#SBATCH --partition={q}")
        if acct:
            h.append(f"#SBATCH --account={acct}")
        return h
    if sched == "lsf":
        h = [f"#BSUB -J {job}", f"#BSUB -nnodes {nodes}", f"#BSUB -W {minutes}",
             f"#BSUB -o {_quoted(f'{logdir}/{job}.%J.out')}"]
        if q:
            h.append(f"#BSUB -q {q}")
        if acct:
            h.append(f"#BSUB -P {acct}")
        return h
    if sched == "pbs":
        sel = f"select={nodes}:ncpus={cpr * per_node}:mpiprocs={per_node}"
        if g:
            sel += f":ngpus={g * per_node}"
        h = [f"#PBS -N {job}", f"#PBS -l {sel}", f"#PBS -l walltime={_hms(minutes)}",
             # A folder: PBS names the log JOBNAME.oSEQ in it, a file per job id
             # (PBS fills no job id into a file name, so a resubmission would overwrite it).
             "#PBS -j oe", f"#PBS -o {_quoted(f'{logdir}/')}"]
        if q:
            h.append(f"#PBS -q {q}")
        if acct:
            h.append(f"#PBS -A {acct}")
        return h
    if sched == "flux":
        h = [f"# flux: --job-name={job}", f"# flux: -N {nodes}", f"# flux: -n {ranks}",
             f"# flux: -t {minutes}m", f"# flux: --output={_quoted(f'{logdir}/{job}.{{{{id}}}}.out')}"]
        if g:
            h.append(f"# flux: -g {g}")
        if q:
            h.append(f"# flux: -q {q}")
        if acct:
            h.append(f"# flux: -B {acct}")
        return h
    raise SweepError(f"unknown scheduler {sched!r} (known: {', '.join(SCHEDULERS)})")


def launch_line(sched: str, sw: Sweep, nodes: int, ranks: int, per_node: int) -> str:
    """The scheduler's launcher for P ranks (what MINIAPP_LAUNCH replaces)."""
    g = int(sw.batch.get("n_gpus", 0))
    cpr = _cpus_per_rank(sw, per_node)
    if sched == "slurm":
        flags = sw.batch.get("srun_flags", "--mpi=pmi2")
        return f"srun -N {nodes} -n {ranks} --ntasks-per-node={per_node} {flags}".strip()
    if sched == "lsf":          # one resource set per rank: 1 task, c cores, g GPUs
        return f"jsrun -n {ranks} -a 1 -c {cpr} -g {g} -r {per_node}"
    if sched == "pbs":
        flags = str(sw.batch.get("mpiexec_flags", _PBS_FLAGS)).format(ppn=per_node, depth=cpr)
        return f"mpiexec -n {ranks} {flags}".strip()
    if sched == "flux":
        return f"flux run -N {nodes} -n {ranks}" + (f" -g {g}" if g else "") + f" -c {cpr}"
    raise SweepError(f"unknown scheduler {sched!r}")


_PRELUDE = """set -euo pipefail
# MINIAPP_LAUNCH, when set (e.g. to a local mpiexec), replaces the scheduler's
# launcher: `$MINIAPP_LAUNCH -n RANKS CMD ...`. That is how these scripts run
# on a workstation and in the project's tests.
launch() {{  # launch RANKS NATIVE_LAUNCHER -- CMD ...
  local n=$1 native=$2; shift 3
  if [ -n "${{MINIAPP_LAUNCH:-}}" ]; then $MINIAPP_LAUNCH -n "$n" "$@"
  else $native "$@"; fi
}}
cd {workdir}
"""


def emit(sw: Sweep, scheduler: str, out_dir, csv_out=None, python: str | None = None) -> list[Path]:
    """Write batch scripts to out_dir: one generation job per data set and one job
    per (data set, ranks) running its configurations in turn (each skipped when
    its rows are in the CSV: a resubmitted job resumes), a manifest of the
    configurations, and submit_all.sh (generation first, runs after it)."""
    if scheduler not in SCHEDULERS:
        raise SweepError(f"--emit {scheduler}: known schedulers are {', '.join(SCHEDULERS)}")
    out = Path(out_dir).absolute()
    out.mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    csv_out = Path(csv_out).absolute() if csv_out else out / f"{sw.name}.csv"
    _check_emit_csv(csv_out, sw)
    py = python or sys.executable
    spec_copy = out / "sweep.toml"
    table = copy.deepcopy(sw.table)
    table["sweep"]["data_dir"] = str(sw.data_dir)
    spec_copy.write_text(_as_toml(table))              # the sweep as emitted (overrides applied)
    b = sw.batch
    minutes = parse_walltime(b.get("timeout", 30))
    gen_minutes = parse_walltime(b.get("generate_timeout", b.get("timeout", 30)))
    pre = [str(x) for x in _list(b.get("pre_exec_cmds"), "batch.pre_exec_cmds")]
    job0 = b.get("job_name", f"miniapp-{sw.name}")
    written, gens, runs = [], {}, []
    common = [f"SWEEP={shlex.quote(str(spec_copy))}", f"OUT={shlex.quote(str(csv_out))}",
              f"PY=${{PY:-{shlex.quote(py)}}}",
              f"DATA={shlex.quote(str(sw.data_dir))}"]
    if sw.pin_threads:
        common.append(f"export POCL_MAX_PTHREAD_COUNT={sw.pin_threads}")

    def script(name, nodes, ranks, per, mins, body):
        lines = ["#!/usr/bin/env bash"] + _header(scheduler, sw, name, nodes, ranks, per, mins,
                                                   str(out / "logs"))
        lines += [f"# {sw.name}: written by miniapp-sweep --emit {scheduler}"]
        lines += [_PRELUDE.format(workdir=shlex.quote(str(out)))] + pre + common + body
        p = out / f"{name}.sh"
        p.write_text("\n".join(lines) + "\n")
        p.chmod(0o755)
        written.append(p)
        return p

    for dname, spec in sw.datasets.items():
        G = min(sw.generate_ranks, spec.nblocks)
        nodes, per = nodes_for(sw, G)
        native = launch_line(scheduler, sw, nodes, G, per)
        gens[dname] = script(f"{job0}-gen-{dname}", nodes, G, per, gen_minutes, [
            f"# {ds.describe(spec)}",
            f"launch {G} {shlex.quote(native)} -- \"$PY\" -m miniapp.drivers.sweep \"$SWEEP\" "
            f"--generate {shlex.quote(dname)} --data-dir \"$DATA\""])
    by_job: dict[tuple, list[Config]] = {}
    for c in sw.configs():
        by_job.setdefault((c.dataset, c.ranks), []).append(c)
    manifest = {}
    for (dname, P), cs in by_job.items():
        nodes, per = nodes_for(sw, P)
        native = launch_line(scheduler, sw, nodes, P, per)
        body = [f"# {len(cs)} configuration(s) of {dname} on {P} ranks ({nodes} node(s), "
                f"{per} per node); each is skipped when its rows are in $OUT"]
        for c in cs:
            manifest[c.key] = c.__dict__
            body += _run_lines(sw, c, P, native)
        runs.append((dname, script(f"{job0}-{dname}-P{P}", nodes, P, per, minutes,
                                   [f"RENDER=${{RENDER:-{shlex.quote(_abs_bin('miniapp-render'))}}}",
                                    f"RAW={shlex.quote(str(out / 'raw'))}", "mkdir -p \"$RAW\"",
                                    # Each attempt renders into its own raw files (the
                                    # scheduler's job id and this shell's PID): a second
                                    # copy of this job running at the same time, or a
                                    # resubmission, never appends to the first's.
                                    _RUN_ID, _IS_DONE]
                                   + body)))
    (out / "configs.json").write_text(json.dumps(manifest, indent=1))
    written.append(_submit_all(scheduler, out, gens, runs))
    return written


def _check_emit_csv(csv_out: Path, sw: Sweep) -> None:
    """The CSV every emitted job appends to, checked at --emit rather than in
    every job: a folder that takes files, and a sweep CSV of this study if
    it exists."""
    if not csv_out.parent.is_dir():
        raise SweepError(f"--csv {csv_out}: folder {csv_out.parent} does not exist")
    if csv_out.is_dir():
        raise SweepError(f"--csv {csv_out}: is a folder")
    try:
        check_writable(csv_out)
    except MiniappError as e:
        raise SweepError(f"--csv {e}") from None
    done_configs(csv_out, sw)


def _run_lines(sw: Sweep, c: Config, P: int, native: str) -> list[str]:
    """A run job's lines for configuration c: skipped when its rows are in
    $OUT, else rendered into this attempt's own raw file and collected."""
    args = render_args(sw, c, _RAW_ARG, render="$RENDER")
    argstr = " ".join('"$raw"' if a == _RAW_ARG else shlex.quote(a) for a in args[1:])
    return [f"raw=\"$RAW/{c.key}.$RUN_ID.csv\"",
            f"if ! is_done {c.key}; then",
            "  rm -f \"$raw\"",
            f"  launch {P} {shlex.quote(native)} -- \"$RENDER\" {argstr}",
            f"  \"$PY\" -m miniapp.drivers.sweep \"$SWEEP\" --collect {c.key} "
            f"--raw \"$raw\" --launcher {shlex.quote(native)} -o \"$OUT\"",
            "  rm -f \"$raw\" \"$raw.lock\"",        # this attempt's own: no one else locks it
            "fi"]


# --is-done: 0 done, 1 not done, 2 an error (a CSV of another study, say),
# on which the job stops rather than render what it could not record.
_IS_DONE = """is_done() {
  local rc=0
  "$PY" -m miniapp.drivers.sweep "$SWEEP" --is-done "$1" -o "$OUT" || rc=$?
  if [ "$rc" -gt 1 ]; then echo "$1: miniapp-sweep --is-done failed (exit $rc); stopping" >&2; exit "$rc"; fi
  return "$rc"
}"""
_RAW_ARG = "\0raw"          # render_args' --timings placeholder, written as "$raw"
_RUN_ID = ('RUN_ID="${SLURM_JOB_ID:-${LSB_JOBID:-${PBS_JOBID:-${FLUX_JOB_ID:-local}}}}.$$"')


def _abs_bin(name: str) -> str:
    p = venv_bin(name)
    return str(Path(p).absolute()) if os.sep in p else p


# Per scheduler: submit a generation job (keeping its id in $v), and a run job
# that waits for it to succeed.
_SUBMIT = {"slurm": ("{v}=$(sbatch --parsable {job})", "sbatch --dependency=afterok:${v} {job}"),
           "lsf": ("{v}={stem}; bsub < {job}", 'bsub -w "done(${v})" < {job}'),
           "pbs": ("{v}=$(qsub {job})", "qsub -W depend=afterok:${v} {job}"),
           "flux": ("{v}=$(flux batch {job})", "flux batch --dependency=afterok:${v} {job}")}


def _submit_all(sched: str, out: Path, gens: dict, runs: list) -> Path:
    lines = ["#!/usr/bin/env bash",
             f"# Submit the generation jobs, then each run job after its data set's ({sched}).",
             "set -euo pipefail", f"cd {shlex.quote(str(out))}"]
    first, then = _SUBMIT[sched]

    def var(d):
        return "gen_" + "".join(ch if ch.isalnum() else "_" for ch in d)
    q = shlex.quote
    lines += [first.format(v=var(d), job=q(p.name), stem=q(p.stem)) for d, p in gens.items()]
    lines += [then.format(v=var(d), job=q(p.name), stem=q(p.stem)) for d, p in runs]
    p = out / "submit_all.sh"
    p.write_text("\n".join(lines) + "\n")
    p.chmod(0o755)
    return p


def _as_toml(table: dict) -> str:
    """The sweep table back as TOML (sections, sub-tables one level down)."""
    lines = []

    def section(name, t):
        scal = {k: v for k, v in t.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in t.items() if isinstance(v, dict)}
        if scal or not subs:
            lines.append(f"[{name}]")
            lines.extend(f"{ds.toml_key(k)} = {ds._toml_value(v)}" for k, v in scal.items())
            lines.append("")
        for k, v in subs.items():
            section(f"{name}.{ds.toml_key(k)}", v)      # [datasets."perlin.v2"], not [datasets.perlin.v2]
    for k, v in table.items():
        section(ds.toml_key(k), v)
    return "\n".join(lines)


def collect(sw: Sweep, key: str, raw, out, launcher: str = "") -> int:
    """Merge one emitted job's raw --timings CSV for configuration `key` into out;
    0 rows when out holds `key` already (checked under out's lock)."""
    cs = {c.key: c for c in sw.configs()}
    if key not in cs:
        raise SweepError(f"{key}: not a configuration of {sw.path}")
    done_configs(out, sw)          # refuses a CSV of another study (dims, [scene], pin_threads)
    return merge_raw(sw, cs[key], Path(raw), out, launcher)
