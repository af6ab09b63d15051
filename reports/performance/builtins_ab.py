"""The kernels with PoCL's built-in functions inlined (cl/common.h, the
default) against the library's own, alternating in one process on one
block: the render kernel of each mode and the local shadow march, medians
of 5 (issue 8).  The library's are built with the defines of --against:
LIBRARY_BUILTINS=1 (fmin, floor, mad, select, ... out of line on PoCL 3.0)
and LIBRARY_MATH=1 (PoCL's exp, expm1, log1p), both by default.

    python reports/performance/builtins_ab.py reports/performance/perlin-256.toml \\
        [--set transfer_function.table=1024 ...] [--against LIBRARY_MATH=1]

Outside the test suite; prints a table.  The images differ by float
rounding only (mad contracted to fma, LERP for sampled values, exp, expm1
and log1p within 2 ulp of float64): the largest difference is printed too.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace

import numpy as np
import pyopencl as cl


def main(argv=None) -> int:
    from mpi4py import MPI
    from miniapp.pipeline import RenderState, RunOptions, _load, plan
    from miniapp.scene import load_scene
    from miniapp.timing import PhaseTimer
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("--set", nargs="*", default=[], dest="overrides")
    ap.add_argument("--modes", nargs="+", default=["none", "shadow", "phong"])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--against", nargs="+", default=["LIBRARY_BUILTINS=1", "LIBRARY_MATH=1"],
                    metavar="NAME=VALUE", help="the defines of the library build")
    args = ap.parse_args(argv)
    against = dict(d.split("=", 1) for d in args.against)
    comm = MPI.COMM_WORLD
    print(f"scene: {args.scene} {' '.join(args.overrides)}; library: {' '.join(args.against)}; "
          f"medians of {args.runs}, seconds")
    print(f"{'kernel':<22}{'library':>10}{'inlined':>10}{'ratio':>8}{'max |diff|':>13}")
    for mode in args.modes:
        sc = load_scene(args.scene, args.overrides)
        sc = replace(sc, render=replace(sc.render, shading=mode))
        p = plan(sc, comm, RunOptions())
        block, whole = _load(p)
        st = RenderState(comm, sc, p.cl_device)
        st.load(p.decomp, block, whole)
        st.prepare(PhaseTimer(comm.rank))
        r = st.renderer
        variants = {"library": {**r.defines, **against}, "inlined": r.defines}
        kernels = {k: r.dev.kernel("render.cl", r.kernel_name, d) for k, d in variants.items()}
        images, times = {}, {k: [] for k in kernels}
        for i in range(args.runs + 1):
            for name, k in kernels.items():
                r.kernel = k
                t = time.perf_counter()
                images[name] = r.render()[1]
                if i:
                    times[name].append(time.perf_counter() - t)
        _row(f"{r.kernel_name} ({mode})", times, images)
        if mode == "shadow" and sc.shadow.method == "march":
            loc, sh = st.shadow.local, st.shadow
            ks = {k: r.dev.kernel("shadow_local.cl", "shadow_local", {**loc.defines, **extra})
                  for k, extra in (("library", against), ("inlined", {}))}
            grids, times = {}, {k: [] for k in ks}
            for i in range(args.runs + 1):
                for name, k in ks.items():
                    loc.kernel = k
                    loc.warm(sh.grid, sh.grid_t)
                    t = time.perf_counter()
                    loc.run(sh.grid, sh.grid_t)
                    r.dev.queue.finish()
                    if i:
                        times[name].append(time.perf_counter() - t)
                    grids[name] = sh.read()
            _row("shadow_local (march)", times, grids)
    return 0


def _row(name, times, outs) -> None:
    a, b = (statistics.median(times[k]) for k in ("library", "inlined"))
    d = float(np.nanmax(np.abs(np.asarray(outs["library"]) - np.asarray(outs["inlined"]))))
    print(f"{name:<22}{a:>10.4f}{b:>10.4f}{a / b:>8.2f}{d:>13.2e}")


if __name__ == "__main__":
    sys.exit(main())
