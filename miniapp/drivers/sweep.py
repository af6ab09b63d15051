"""miniapp-sweep SWEEP.toml: scaling studies from a sweep file.

    miniapp-sweep scaling/laptop.toml --local -o laptop.csv      # run here, resumable
    miniapp-sweep scaling/paper.toml --emit slurm -o jobs/        # batch scripts
    miniapp-sweep scaling/laptop.toml --list                      # the configurations
    mpiexec -n 4 miniapp-sweep scaling/paper.toml --generate perlin   # one data set, in parallel

--set section.key=VALUE overrides any field (TOML value, bare words are strings):
--set sweep.ranks=[1,2] --set datasets.perlin.dims=[64,64,64] --set batch.queue=debug;
a key part with a dot is quoted as in TOML: --set 'datasets."perlin.v2".dims=[64,64,64]'.

Thin: the work is in miniapp.sweep, miniapp.datasets and miniapp.model.
"""

from __future__ import annotations

import argparse
import csv
import sys

PROG = "miniapp-sweep"
# --is-done's exit status: 0 done, 1 not done, this on an error (a job must
# stop on it, not render a configuration it cannot record).
IS_DONE_ERROR = 2


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n".join(__doc__.splitlines()[2:]))
    p.add_argument("sweep", help="sweep file (TOML; scaling/paper.toml, scaling/laptop.toml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("-o", "--output", metavar="OUT", help="the CSV (--local) or folder (--emit)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--local", action="store_true", help="run the sweep here with mpiexec")
    g.add_argument("--emit", choices=("slurm", "lsf", "pbs", "flux"), help="write batch scripts")
    g.add_argument("--list", action="store_true", help="list the configurations (and which are done)")
    g.add_argument("--generate", metavar="DATASET", help="generate one data set (under mpiexec)")
    g.add_argument("--figure9", metavar="DIR", help="render the [figure9] images into DIR")
    g.add_argument("--bench-mpi", metavar="CSV", help="time the MPI collectives (run under mpiexec)")
    g.add_argument("--model", metavar="DIR", help="fit the performance model from --csv and "
                   "predict --paper's matrix into DIR (runs the MPI benchmark first if needed)")
    g.add_argument("--is-done", metavar="CONFIG", help=argparse.SUPPRESS)
    g.add_argument("--collect", metavar="CONFIG", help=argparse.SUPPRESS)
    p.add_argument("--raw", help=argparse.SUPPRESS)
    p.add_argument("--data-dir", help="where the data sets are (default: sweep.data_dir)")
    p.add_argument("--launcher", help="MPI launcher for --local (default: this venv's mpiexec); "
                                      "'-n P' is appended")
    p.add_argument("--csv", action="append", help="with --emit: the CSV the jobs append to "
                   "(default DIR/NAME.csv); with --model: the sweep CSV(s) to fit")
    p.add_argument("--paper", default=None, help="with --model: the sweep file to predict "
                   "(default scaling/paper.toml beside SWEEP)")
    p.add_argument("--fit-max-ranks", type=int, default=2, help="with --model: fit on the "
                   "configurations with at most this many ranks, validate on the rest")
    return p


def _fmt_s(s) -> str:
    if s is None:
        return "?"
    s = int(round(s))
    return f"{s // 60}:{s % 60:02d}"


def _generate(args, S) -> int:
    from mpi4py import MPI
    from miniapp import datasets as D
    sw = S.load_sweep(args.sweep, args.overrides, args.data_dir)
    if args.generate not in sw.datasets:
        raise S.SweepError(f"{args.generate}: not a data set of {args.sweep} "
                           f"(have: {', '.join(sw.datasets)})")
    spec = sw.datasets[args.generate]
    comm = MPI.COMM_WORLD
    r = D.generate(sw.data_dir, spec, comm, sw.width, sw.height)
    n = comm.reduce(r["written"], root=0)
    if comm.rank == 0:
        print(f"{PROG}: {D.describe(spec)}: "
              + ("complete already" if r["skipped"] else
                 f"{n} block files written by {comm.size} rank(s)")
              + f" in {D.folder(sw.data_dir, spec)}")
    return 0


def _bench_mpi(args, S) -> int:
    from mpi4py import MPI
    from miniapp import model as M
    rows = M.bench_collectives(MPI.COMM_WORLD)
    if MPI.COMM_WORLD.rank == 0:
        M.write_bench(rows, args.bench_mpi)
        print(f"{PROG}: {len(rows)} timings on {MPI.COMM_WORLD.size} ranks into {args.bench_mpi}")
    return 0


def _model(args, S, sw) -> int:
    import subprocess
    from pathlib import Path
    from miniapp import model as M
    if not args.csv:
        raise S.SweepError("--model needs --csv SWEEP.csv (the local runs to fit)")
    bench = Path(args.model) / "mpi_bench.csv"
    Path(args.model).mkdir(parents=True, exist_ok=True)
    if not bench.exists():
        for P in (2, 4):
            r = subprocess.run(S.launcher_cmd(args.launcher or S.venv_bin("mpiexec"), P)
                               + [sys.executable, "-m", "miniapp.drivers.sweep", args.sweep,
                                  "--bench-mpi", str(bench)], env=S.run_env(sw))
            if r.returncode:
                raise S.SweepError(f"the MPI benchmark on {P} ranks failed (exit {r.returncode})")
    paper = S.load_sweep(args.paper or Path(args.sweep).with_name("paper.toml"))
    for w in M.write_model_report(args.csv, bench, paper, args.model, args.fit_max_ranks):
        print(f"{PROG}: wrote {w}")
    return 0


def _collect(args, S, sw) -> int:
    if not (args.raw and args.output):
        raise S.SweepError("--collect needs --raw and -o")
    n = S.collect(sw, args.collect, args.raw, args.output, args.launcher or "")
    print(f"{PROG}: {args.collect}: {n} rows into {args.output}")
    return 0


def _list(args, S, sw) -> int:
    done = S.done_configs(args.output, sw) if args.output else set()
    cs = sw.configs()
    for c in cs:
        print(f"{'done ' if c.key in done else 'todo '}{c.key}")
    print(f"{len(cs)} configurations, {sum(c.key in done for c in cs)} done")
    return 0


def _emit(args, S, sw) -> int:
    if not args.output:
        raise S.SweepError("--emit needs -o DIR")
    for w in S.emit(sw, args.emit, args.output, args.csv[0] if args.csv else None):
        print(f"{PROG}: wrote {w}")
    return 0


def _figure9(args, S, sw) -> int:
    def prog9(p):
        print(f"{PROG}: figure9 {p.note} ({p.index}/{p.total})" if p.what == "figure9"
              else f"{PROG}: generating {p.note}", file=sys.stderr, flush=True)
    out = S.run_figure9(sw, args.figure9, args.launcher, prog9)
    print(f"{PROG}: figure9 images in {out}")
    return 0


def _progress(p) -> None:
    """The local runner's progress line (stderr)."""
    if p.what == "generate":
        print(f"{PROG}: generating {p.note}", file=sys.stderr, flush=True)
    elif p.what == "done":
        print(f"{PROG}: {p.total} configuration(s) run in {_fmt_s(p.elapsed)}"
              + (f", {p.skipped} already in the CSV" if p.skipped else ""),
              file=sys.stderr, flush=True)
    else:
        width = 24
        fill = int(width * (p.index - 1) / max(p.total, 1))
        print(f"[{'#' * fill}{'.' * (width - fill)}] {p.index}/{p.total} {p.config.key}  "
              f"elapsed {_fmt_s(p.elapsed)}, left ~{_fmt_s(p.remaining)}",
              file=sys.stderr, flush=True)


def _local(args, S, sw) -> int:
    if not args.output:
        raise S.SweepError("--local needs -o OUT.csv")
    r = S.run_local(sw, args.output, args.launcher, _progress)
    if r["ran"] == 0:
        print(f"{PROG}: nothing to run: all {r['skipped']} configurations are in {args.output}")
    else:
        print(f"{PROG}: {r['ran']} configuration(s) run, {r['rows']} rows appended to "
              f"{args.output}" + (f" ({r['skipped']} were there)" if r["skipped"] else ""))
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from miniapp import sweep as S
    from miniapp.errors import MiniappError
    try:
        if args.generate:
            return _generate(args, S)
        if args.bench_mpi:
            return _bench_mpi(args, S)
        sw = S.load_sweep(args.sweep, args.overrides, args.data_dir)
        if args.is_done:
            if not args.output:
                raise S.SweepError("--is-done needs -o OUT.csv")
            return 0 if args.is_done in S.done_configs(args.output, sw) else 1
        for flag, action in (("model", _model), ("collect", _collect), ("list", _list),
                             ("emit", _emit), ("figure9", _figure9)):
            if getattr(args, flag):
                return action(args, S, sw)
        return _local(args, S, sw)
    except MiniappError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return IS_DONE_ERROR if args.is_done else 1
    except OSError as e:
        print(f"{PROG}: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return IS_DONE_ERROR if args.is_done else 1
    except (ValueError, csv.Error) as e:
        # A CSV that is not text, or a field past the csv module's limit:
        # for --is-done an error (the job stops), not "not done" (it used to
        # render, and then fail to collect, with a traceback).
        if not args.is_done:
            raise
        print(f"{PROG}: error: {args.output}: {type(e).__name__}: {e}", file=sys.stderr)
        return IS_DONE_ERROR


if __name__ == "__main__":
    sys.exit(main())
