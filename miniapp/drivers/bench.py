"""miniapp-bench SCENE.toml: medians of repeated runs, per shading mode.

    miniapp-bench inputs/default.toml --modes none shadow exact phong --runs 5
    mpiexec -n 4 miniapp-bench inputs/default.toml --modes shadow --csv bench.csv

Each mode is run --runs times in one process, side by side (kernels built
once, so `build` is the first run's); the table gives the median over runs of
the slowest rank's seconds per phase, with the device and package versions.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from dataclasses import replace

from miniapp.registry import SHADING_MODES


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="miniapp-bench", description=__doc__.splitlines()[0])
    p.add_argument("scene")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--modes", nargs="+", default=["none", "shadow", "phong"],
                   choices=SHADING_MODES)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--device")
    p.add_argument("--csv", help="append every run's timing rows (miniapp-render's columns)")
    args = p.parse_args(argv)
    from mpi4py import MPI

    import numpy as np
    import pyopencl

    from miniapp.errors import MiniappError
    from miniapp.pipeline import RunOptions, run
    from miniapp.scene import load_scene
    from miniapp.timing import append_csv

    comm = MPI.COMM_WORLD
    root = comm.rank == 0
    try:
        scene = load_scene(args.scene, args.overrides)
        table = {}
        device, opened = "", None
        for mode in args.modes:
            sc = replace(scene, render=replace(scene.render, shading=mode))
            per_phase: dict[str, list[float]] = {}
            for i in range(args.runs):
                res = run(sc, comm, RunOptions(device=args.device, opened=opened))
                device, opened = res.device, res.opened
                if root:
                    if args.csv:
                        append_csv(args.csv, {**res.run}, res.records)
                    slowest: dict[str, float] = {}
                    for r in res.records:
                        slowest[r["phase"]] = max(slowest.get(r["phase"], 0.0), r["seconds"])
                    for ph, v in slowest.items():
                        per_phase.setdefault(ph, []).append(v)
            table[mode] = per_phase
    except (MiniappError, OSError, ValueError) as e:
        if root:
            print(f"miniapp-bench: error: {e}", file=sys.stderr)
        return 1
    if root:
        print(f"device: {device}; ranks: {comm.size}; pyopencl {pyopencl.VERSION_TEXT}; "
              f"numpy {np.__version__}; MPI: {MPI.Get_library_version().splitlines()[0].strip()}")
        print(f"scene: {scene.path} ({scene.camera.width}x{scene.camera.height}, "
              f"step {scene.render.step}, shadow {scene.shadow.resolution}); "
              f"median of {args.runs} runs, slowest rank, seconds")
        phases = ["shadow.local", "shadow.exchange", "shadow.global", "render", "composite", "total"]
        print(f"{'mode':<8}" + "".join(f"{ph:>17}" for ph in phases))
        for mode, per in table.items():
            # The first run pays the JIT build inside its total; later runs do not.
            cells = []
            for ph in phases:
                v = per.get(ph, [0.0])
                v = v[1:] if ph == "total" and len(v) > 1 else v
                cells.append(f"{statistics.median(v):>17.4f}")
            print(f"{mode:<8}" + "".join(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
