"""miniapp-render SCENE.toml: shadowed volume rendering, on one rank or P.

    mpiexec -n 8 miniapp-render inputs/default.toml --output out.png --timings t.csv

Thin: parse, validate, call miniapp.pipeline.run, write the CSV, print a
summary.  Errors are one line from the root and a non-zero exit on every rank.
"""

from __future__ import annotations

import argparse
import signal
import statistics
import sys
import traceback


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="miniapp-render", description=__doc__.splitlines()[0])
    p.add_argument("scene", nargs="?", help="scene file (TOML, see docs/model.md)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene field, value in TOML syntax (repeatable)")
    p.add_argument("--output", "-o", action="append", default=[], metavar="FILE",
                   help=".exr (float RGBA), .png (8-bit) or .npy; repeatable; "
                        "'{frame}' in the name writes every frame")
    p.add_argument("--timings", metavar="CSV", help="append one row per rank, frame and phase")
    p.add_argument("--device", metavar="SEL", help="OpenCL device: P:D, P, or a name substring")
    p.add_argument("--list-devices", action="store_true", help="list OpenCL devices and exit")
    p.add_argument("--blocks", nargs=3, type=int, metavar=("BX", "BY", "BZ"),
                   help="force the block grid (BX*BY*BZ = ranks)")
    p.add_argument("--repeat", type=int, default=1, metavar="N",
                   help="render each camera N times (the shadow volume is reused)")
    p.add_argument("--frames", type=int, default=1, metavar="N",
                   help="N cameras on an orbit about look_at (the shadow volume is reused)")
    return p


def _install_abort_hook(comm) -> None:
    """An unexpected exception on one rank aborts the job instead of leaving
    the other ranks waiting in a collective."""
    if comm.size == 1:
        return
    def hook(kind, value, tb):
        traceback.print_exception(kind, value, tb)
        sys.stderr.flush()
        comm.Abort(1)
    sys.excepthook = hook


def fail_run(comm, prog: str, e: Exception) -> int:
    """A failed run as one line and exit status 1.  Where every rank has the
    error (an AgreedError, or one rank alone) the root says it; an error
    that only some ranks raised is said by each of them, which then abort
    the job: the other ranks wait in a collective they will never leave (a
    scene file only the root could read hung every rank, silently)."""
    from miniapp.errors import AgreedError
    if comm.size == 1 or isinstance(e, AgreedError):
        if comm.rank == 0:
            print(f"{prog}: error: {e}", file=sys.stderr)
        return 1
    print(f"{prog}: error on rank {comm.rank}: {e}", file=sys.stderr)
    sys.stderr.flush()
    # A moment for the launcher to forward the line before the abort kills
    # the job (under load the line was lost: seen once in a full suite).
    import time
    time.sleep(0.5)
    comm.Abort(1)
    return 1


def banner(planned) -> list[str]:
    """The run's inputs, printed before it starts (XSBench's habit)."""
    d, s = planned.describe(), planned.scene
    shadow = (f"{d['shadow_resolution']} vertices per rank, {d['shadow_method']}"
              if d["shading"] == "shadow" else "-")
    if d["exchange"]:
        shadow += f", exchange {d['exchange']}, traversal {d['traversal']}"
    rule = "=" * 72
    rows = [("scene", str(s.path)),
            ("volume", f"{d['dataset']} ({s.volume.dataset}), {d['dims']} vertices"),
            ("ranks", f"{d['ranks']}, blocks {d['blocks']}"),
            ("device", d["device"]),
            ("shading", f"{d['shading']}, step {s.render.step}, ambient {s.render.ambient}"),
            ("image", f"{d['width']}x{d['height']}"),
            ("composite", d["composite"] + (f", k = {d['radix']}" if d["radix"] else "")),
            ("shadow grid", shadow),
            ("options", f"lights {d['lights']}, transfer_function.table {d['tf_table']}, "
                        f"skip_empty {bool(d['skip_empty'])}, skip_hidden "
                        f"{bool(d['skip_hidden'])}, termination {d['termination']:g}, "
                        f"render kernel {d['render_kernel']}")]
    return [rule, "miniapp-render: distributed-memory volume rendering with shadows", rule,
            *(f"{k:<12} {v}" for k, v in rows), rule]


def summarize(result, records) -> list[str]:
    phases: dict[str, list[tuple[float, float]]] = {}
    for r in records:
        phases.setdefault(r["phase"], []).append((r["seconds"], r["wait_seconds"]))
    lines = [f"{'phase':<16}{'median_s':>11}{'max_s':>11}{'max_wait_s':>12}"]
    for ph, vals in phases.items():
        secs = [v[0] for v in vals]
        lines.append(f"{ph:<16}{statistics.median(secs):>11.4f}{max(secs):>11.4f}"
                     f"{max(v[1] for v in vals):>12.4f}")
    return lines


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    # `miniapp-render ... | head` should end quietly, as other tools do.
    if hasattr(signal, "SIGPIPE") and argv is None:
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    from mpi4py import MPI

    comm = MPI.COMM_WORLD
    root = comm.rank == 0
    _install_abort_hook(comm)

    def fail(msg: str) -> int:
        if root:
            print(f"miniapp-render: error: {msg}", file=sys.stderr)
        return 1

    from miniapp.errors import MiniappError
    if args.list_devices:
        from miniapp.device import compile_error, describe, list_devices
        if root:
            for key, dev in list_devices():
                compiles = "" if compile_error(dev) is None else "  (compiles nothing here)"
                print(f"{key}  {describe(dev)}; {dev.platform.version.strip()}{compiles}")
        return 0
    if args.scene is None:
        return fail("a scene file is required")
    if args.repeat < 1 or args.frames < 1:
        return fail("--repeat and --frames must be >= 1")

    from miniapp.pipeline import RunOptions, agree, execute, plan
    from miniapp.scene import load_scene
    from miniapp.timing import append_csv, check_csv
    try:
        if args.timings:                         # before the run, not after it
            agree(comm, lambda: check_csv(args.timings) if root else None)
        scene = agree(comm, load_scene, args.scene, args.overrides)
        opts = RunOptions(device=args.device, blocks=tuple(args.blocks) if args.blocks else None,
                          repeat=args.repeat, frames=args.frames, outputs=tuple(args.output))
        planned = plan(scene, comm, opts)
        if root:
            print("\n".join(banner(planned)), flush=True)
        result = execute(planned)
        if args.timings:
            # The root writes; a failure there is every rank's failure.
            agree(comm, lambda: append_csv(args.timings, result.run, result.records)
                  if root else None)
    except (MiniappError, OSError, ValueError) as e:
        return fail_run(comm, "miniapp-render", e)

    if root:
        img = result.image
        print(f"miniapp-render: {scene.path} rendered ({result.run['shading']}, "
              f"{img.shape[1]}x{img.shape[0]}) on {comm.size} rank(s), device {result.device}")
        for w in result.written:
            print(f"image: {w}")
        if args.timings:
            print(f"timings: {args.timings}")
        if result.nonfinite:
            print(f"note: {result.nonfinite} NaN/Inf values in the volume "
                  "(NaN is transparent, +-Inf clamp to the range's ends)")
        for line in summarize(result, result.records):
            print(line)
        tot = {r["phase"]: 0.0 for r in result.records}
        for r in result.records:
            if r["rank"] == 0:
                tot[r["phase"]] += r["seconds"]
        print("RESULT " + " ".join([f"dataset={result.run['dataset']}", f"dims={result.run['dims']}",
                                    f"ranks={comm.size}", f"shading={result.run['shading']}"]
                                   + [f"{k}={v:.4f}" for k, v in tot.items()]))
        from miniapp.verify import verify_line
        as_shipped = not args.overrides and not args.blocks and args.frames == 1
        print(verify_line(img, scene.path, comm.size, as_shipped))
    return 0


if __name__ == "__main__":
    sys.exit(main())
