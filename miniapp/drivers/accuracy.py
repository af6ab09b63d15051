"""miniapp-accuracy SCENE.toml: shadow-volume error and cost against `exact`.

    miniapp-accuracy inputs/default.toml --resolutions 8 16 32 64 --light-steps 0.5 1 2
    mpiexec -n 4 miniapp-accuracy inputs/neghip.toml --max-rmse 0.01

Renders `exact` once (cached by the scene's content, the rank count, the
volume file, the kernels and the device), then `shadow` for every (resolution, light step) pair, and
`none` / `phong` for context (and, with transfer_function.table = N, `exact`
through the table: the table's own error; the reference is always the exact
function); writes accuracy.csv and accuracy.png to
--out-dir (default reports/accuracy/<scene name>) and prints a table.
With --max-rmse X: prints the cheapest `shadow` configuration with
RMSE <= X and exits 0, or says none meets it and exits 2 (any other error,
a usage error included, exits 1).  Under mpiexec the
shadow resolution is per rank.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from .render import _install_abort_hook, fail_run

PROG = "miniapp-accuracy"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n".join(__doc__.splitlines()[2:]))
    p.add_argument("scene", help="scene file (TOML, see MODEL.md section 0)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene field, value in TOML syntax (repeatable)")
    p.add_argument("--resolutions", nargs="+", default=["8", "16", "32", "64"], metavar="N",
                   help="shadow resolutions, N (N^3) or LxWxH, per rank (default 8 16 32 64)")
    p.add_argument("--light-steps", nargs="+", type=float, default=[0.5, 1.0, 2.0],
                   metavar="S", help="light steps of the shadow volume (default 0.5 1 2)")
    p.add_argument("--repeat", type=int, default=3, metavar="N",
                   help="time each configuration N times, report the median (default 3)")
    p.add_argument("--max-rmse", type=float, metavar="X",
                   help="pick the cheapest shadow configuration with RMSE <= X (exit 2 if none)")
    p.add_argument("--out-dir", metavar="DIR",
                   help="where accuracy.csv and accuracy.png go (default reports/accuracy/NAME)")
    p.add_argument("--cache-dir", metavar="DIR",
                   help="exact-image cache (default $MINIAPP_CACHE/exact or ~/.cache/miniapp/exact)")
    p.add_argument("--no-cache", action="store_true", help="render exact, neither read nor write the cache")
    p.add_argument("--no-context", action="store_true", help="skip the none and phong images")
    p.add_argument("--device", metavar="SEL", help="OpenCL device: P:D, P, or a name substring")
    return p


def _num(v, fmt):
    if v == "" or v is None:
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    return format(v, fmt)


def table(rows) -> list[str]:
    head = (f"{'shading':<8}{'res':>10}{'lstep':>7}{'shadow_s':>10}{'render_s':>10}"
            f"{'total_s':>10}{'rmse':>10}{'psnr':>8}{'ssim':>8}{'max_da':>8}{'table':>7}")
    out = [head]
    for r in rows:
        out.append(f"{r['shading']:<8}{r['shadow_resolution'] or '-':>10}"
                   f"{_num(r['light_step'], 'g'):>7}{_num(r['shadow_seconds'], '.4f'):>10}"
                   f"{_num(r['render_seconds'], '.4f'):>10}{_num(r['total_seconds'], '.4f'):>10}"
                   f"{_num(r['rmse'], '.5f'):>10}{_num(r['psnr'], '.2f'):>8}"
                   f"{_num(r['ssim'], '.4f'):>8}{_num(r['max_alpha_diff'], '.4f'):>8}"
                   f"{_num(r.get('tf_table', 0), 'd'):>7}")
    return out


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:            # usage errors: 1, so that 2 means only
        return 1 if e.code == 2 else (e.code or 0)   # "no configuration meets it"
    from mpi4py import MPI

    comm = MPI.COMM_WORLD
    root = comm.rank == 0
    _install_abort_hook(comm)

    def say(*a, **kw):
        if root:
            print(*a, **kw, flush=True)

    from miniapp import accuracy as acc
    from miniapp.errors import MiniappError
    from miniapp.pipeline import agree
    from miniapp.scene import load_scene
    try:
        scene = agree(comm, load_scene, args.scene, args.overrides)
        agree(comm, acc.check_sweep_args, args.resolutions, args.light_steps, args.repeat)
        if args.max_rmse is not None:
            agree(comm, acc.cheapest, [], args.max_rmse)   # checks the number
        out_dir = Path(args.out_dir) if args.out_dir else Path("reports/accuracy") / Path(args.scene).stem
        cache = False if args.no_cache else args.cache_dir

        if root:
            out_dir.mkdir(parents=True, exist_ok=True)
        say(f"{PROG}: {scene.path}: {scene.camera.width}x{scene.camera.height}, "
            f"{comm.size} rank(s), resolutions {' '.join(args.resolutions)}, light steps "
            f"{' '.join(f'{s:g}' for s in args.light_steps)}, repeat {args.repeat}")
        say(table([])[0])

        def progress(row):
            say(table([row])[1])

        rows = acc.sweep(scene, args.resolutions, args.light_steps, comm, args.repeat,
                         cache, args.device, context=not args.no_context, progress=progress)
        if root:
            csv_path = acc.write_csv(rows, out_dir / "accuracy.csv")
            png_path = acc.plot(rows, out_dir / "accuracy.png")
        comm.Barrier()
    except (MiniappError, OSError, ValueError) as e:
        return fail_run(comm, PROG, e)

    if root:
        ex = rows[0]
        print(f"device: {ex['device']}")
        print(f"exact: {ex['total_seconds']:.3f} s ({'from the cache' if ex.get('cached') else 'rendered now'}, "
              f"{ex.get('cache_file') or 'not cached'})")
        print(f"csv: {csv_path}")
        print(f"plot: {png_path}")
    if args.max_rmse is None:
        return 0
    best = acc.cheapest(rows, args.max_rmse)
    if best is None:
        say(f"no shadow configuration has RMSE <= {args.max_rmse:g} "
            f"(best: {min(float(r['rmse']) for r in rows if r['shading'] == 'shadow'):.5g})")
        return 2
    say(f"cheapest with RMSE <= {args.max_rmse:g}: resolution {best['shadow_resolution']}, "
        f"light step {best['light_step']:g}, {best['total_seconds']:.4f} s "
        f"(shadow {best['shadow_seconds']:.4f} s + render {best['render_seconds']:.4f} s), "
        f"RMSE {best['rmse']:.5g}, PSNR {best['psnr']:.2f} dB, SSIM {best['ssim']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
