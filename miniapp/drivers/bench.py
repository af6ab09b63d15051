"""miniapp-bench SCENE.toml: medians of repeated runs, per shading mode.

    miniapp-bench inputs/default.toml --modes none shadow exact phong --runs 5
    mpiexec -n 4 miniapp-bench inputs/default.toml --modes shadow --csv bench.csv
    miniapp-bench inputs/default.toml --devices 0:0 1:0      # two devices, alternating
    miniapp-bench inputs/default.toml --modes shadow --vs shadow.method=sweep   # two variants
    miniapp-bench inputs/default.toml --tune                 # pick and remember kernels, shapes
    miniapp-bench inputs/default.toml --warm-up 0.2          # each run after 0.2 s of arithmetic

Each mode is run --runs times in one process, side by side (kernels built
once per device, so `build` is the first run's and is reported apart, as is
the first frame's `total`, which pays for the set-up; the rest are medians of
the later runs).  With two --devices, or --vs (a second variant of the scene
on the same device), the runs alternate between the two and the last table
gives the ratio (first / second).  Then the ceilings (cl/bench.cl):
the streaming copy bandwidth and a fetch-only trilinear march along the same
rays in the three shapes of the render kernels: one ray per work item
(fetch), eight in float8 lanes (fetch8) and one whose samples are taken in
spans vectorised along the ray (fetchS); per mode the samples the render
kernel takes (after skipping) per second, timed alternating with the
ceilings, and the ratio of a ceiling's rate to it (fetch/render: 1.25 means
the kernel's samples cost 1.25x a bare one-ray fetch; best/render against
the fastest of the three), and against a ceiling of what the mode reads
(reads/render: the value and, for shadow, each light's grid lookup, for
phong the gradient, in the render kernel's shape: lanes, spans or one
sample at a time); shadow local and global
in vertices per second;
and, with the march, the local phase's light samples (after skipping) per
second against a fetch-only march along the same light rays, one sample at
a time (fetchL) and in spans (fetchLS).  Timings are wall seconds of the
slowest rank; on a machine shared with other work, compare only numbers
from one run.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from dataclasses import replace

from miniapp.registry import SHADING_MODES

PHASES = ["shadow.local", "shadow.exchange", "shadow.global", "render", "composite"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="miniapp-bench", description=__doc__.splitlines()[0])
    p.add_argument("scene")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--modes", nargs="+", default=["none", "shadow", "phong"],
                   choices=SHADING_MODES)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--device", help="one OpenCL device (as miniapp-render --device)")
    p.add_argument("--devices", nargs=2, metavar=("A", "B"),
                   help="two devices, runs alternating between them; reports A / B")
    p.add_argument("--vs", nargs="+", metavar="KEY=VALUE",
                   help="a second variant of the scene (these overrides on top), runs "
                        "alternating with the first on the same device; reports first / second")
    p.add_argument("--warm-up", type=float, default=0.0, metavar="SECONDS",
                   help="before every run, keep the device busy this long with arithmetic "
                        "alone (ceilings.warm_up), so that no run starts on a processor that "
                        "has just been idle; default 0: none")
    p.add_argument("--no-ceilings", action="store_true", help="skip the ceilings and rates")
    p.add_argument("--tune", action="store_true",
                   help="time the render kernels built for none, shadow and phong (auto's "
                        "choice), then the candidate work-group shapes of render, "
                        "shadow_local and the sweep, on this scene, and remember the "
                        "fastest for this device (tuning.py)")
    p.add_argument("--csv", help="append every run's timing rows (miniapp-render's columns)")
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    from mpi4py import MPI

    from miniapp.errors import MiniappError
    from miniapp.scene import load_scene

    from .render import _install_abort_hook, fail_run
    comm = MPI.COMM_WORLD
    root = comm.rank == 0
    _install_abort_hook(comm)
    if args.devices and args.vs:
        p.error("--devices and --vs: one comparison at a time")
    devices = args.devices or [args.device] * (2 if args.vs else 1)
    if not (args.warm_up >= 0.0 and math.isfinite(args.warm_up)):
        p.error("--warm-up: seconds >= 0")
    if args.runs < 1:
        p.error("--runs: at least 1")
    try:
        if args.csv:                             # before the runs, not after them
            from miniapp.pipeline import agree
            from miniapp.timing import check_csv
            agree(comm, lambda: check_csv(args.csv) if root else None)
        from miniapp.pipeline import agree
        scene = agree(comm, load_scene, args.scene, args.overrides)
        scenes = [scene] + ([agree(comm, load_scene, args.scene, args.overrides + args.vs)]
                            if args.vs else [])
        scenes += [scene] * (len(devices) - len(scenes))
        if args.tune:
            return _tune(comm, scene, devices[0] or scene.device)
        table, names, opened = _measure(args, comm, scenes, devices)
        rates = None
        if not args.no_ceilings:
            rates = [_rates(comm, scenes[d], args.modes, opened[d]) for d in range(len(devices))]
    except (MiniappError, OSError, ValueError) as e:
        return fail_run(comm, "miniapp-bench", e)
    if root:
        _report(args, scenes, table, names, rates, len(devices))
    return 0


def _measure(args, comm, scenes, devices):
    """Every mode, run after run, the devices (or variants) alternating:
    per (variant, mode) the slowest rank's seconds per column, run by run."""
    from miniapp.ceilings import warm_up
    from miniapp.pipeline import RunOptions, run
    from miniapp.timing import append_csv
    table: dict[tuple[int, str], dict[str, list[float]]] = {}
    names = [""] * len(devices)
    opened = [None] * len(devices)
    for mode in args.modes:
        for i in range(args.runs):
            for d, sel in enumerate(devices):
                sc = replace(scenes[d], render=replace(scenes[d].render, shading=mode))
                if args.warm_up > 0:
                    opened[d] = opened[d] or _open(comm, sel or sc.device)
                    warm_up(opened[d], args.warm_up)
                # Two frames: frame 0 pays for the set-up, frame 1 does not.
                res = run(sc, comm, RunOptions(device=sel, opened=opened[d], repeat=2))
                names[d], opened[d] = res.device, res.opened
                if comm.rank != 0:
                    continue
                if args.csv:
                    append_csv(args.csv, {**res.run}, res.records)
                per = table.setdefault((d, mode), {})
                for ph, v in _slowest(res.records, first_run=i == 0).items():
                    per.setdefault(ph, []).append(v)
    return table, names, opened


def _open(comm, select):
    """The device a run would open on this rank (pipeline.plan's choice)."""
    from miniapp.device import open_device
    from miniapp.pipeline import rank_device
    return open_device(device=rank_device(comm, select))


def _slowest(records, first_run: bool) -> dict[str, float]:
    """The slowest rank's seconds per column: the set-up's from frame 0, the
    frame's phases from frame 1, the first run's build and first frame apart."""
    slowest: dict[str, float] = {}
    for r in records:
        key = r["phase"]
        if r["frame"] == 1 and key not in ("render", "composite", "total"):
            continue
        if r["frame"] == 0 and key in ("render", "composite"):
            key = f"{key} (frame 0)"
        if key == "total":
            key = ("later frame" if r["frame"] == 1 else
                   "first frame (JIT)" if first_run else "first frame")
        if key == "build" and first_run:
            key = "build (JIT)"
        # A frame's total is its wall time: with its waits (a rank waiting
        # for another is not done sooner; the record keeps them apart, and
        # on P ranks the slowest rank's own seconds were up to a third
        # short of the frame's elapsed time).
        wall = r["seconds"] + ((r.get("wait_seconds") or 0.0) if r["phase"] == "total" else 0.0)
        slowest[key] = max(slowest.get(key, 0.0), wall)
    return slowest


def _report(args, scenes, table, names, rates, ndevices) -> None:
    """The tables; each variant's rates against its own scene (its grid and
    lights: variant 1's global/copy took variant 0's)."""
    from mpi4py import MPI
    import numpy as np
    import pyopencl
    scene = scenes[0]
    print(f"ranks: {MPI.COMM_WORLD.size}; pyopencl {pyopencl.VERSION_TEXT}; numpy {np.__version__}; "
          f"MPI: {MPI.Get_library_version().splitlines()[0].strip()}")
    print(f"scene: {scene.path} ({scene.camera.width}x{scene.camera.height}, step "
          f"{scene.render.step}, shadow {scene.shadow.resolution} {scene.shadow.method}, "
          f"skip_empty {scene.render.skip_empty}, termination {scene.render.termination}); "
          f"median of {args.runs} runs, slowest rank, seconds; (JIT): the first run, whose "
          f"build compiles the kernels; build, first frame: the later runs' (programs kept); "
          f"first frame: from the file read (load) to frame 0's composite; "
          f"render, composite, later frame: frame 1 of each run (frame 0 pays the set-up)"
          + (f"; each run after {args.warm_up:g} s of --warm-up" if args.warm_up > 0 else ""))
    cols = ["build (JIT)", "build", "load", "first frame (JIT)", "first frame", *PHASES,
            "later frame"]
    med = {}
    for d, name in enumerate(names):
        print(f"\nvariant {d}: device {name}" +
              (f"; --set {' '.join(args.vs)}" if args.vs and d == 1 else ""))
        print(f"{'mode':<8}" + "".join(f"{c:>19}" for c in cols))
        for mode in args.modes:
            per = table[(d, mode)]
            row = []
            for c in cols:
                v = per.get(c)
                if not v and c in ("build", "first frame"):     # --runs 1: none
                    med[(d, mode, c)] = 0.0
                    row.append(f"{'-':>19}")
                    continue
                med[(d, mode, c)] = statistics.median(v or [0.0])
                row.append(f"{med[(d, mode, c)]:>19.4f}")
            print(f"{mode:<8}" + "".join(row))
        if rates:
            _print_rates(rates[d], args.modes, med, d, scenes[d])
    if ndevices == 2:
        print("\nratio variant 0 / variant 1 (seconds; below 1: variant 0 is faster)")
        print(f"{'mode':<8}" + "".join(f"{c:>19}" for c in cols))
        for mode in args.modes:
            cells = []
            for c in cols:
                a, b = med[(0, mode, c)], med[(1, mode, c)]
                cells.append(f"{a / b:>19.3f}" if b > 0 else f"{'-':>19}")
            print(f"{mode:<8}" + "".join(cells))


def _blocks(comm, scene, dev):
    """This rank's block on `dev`, as the pipeline's build step makes it."""
    from miniapp.decomposition import decompose
    from miniapp.device_block import DeviceBlock
    from miniapp.pipeline import field_stats
    from miniapp.volume import load_block, open_source
    src = open_source(scene.volume)
    info = src.info
    d = decompose(info.dims, comm.size, scene.volume.origin or info.origin,
                  scene.volume.spacing or info.spacing, None, ghost=1)
    block = load_block(src, d.blocks[comm.rank])
    _, data_range = field_stats(comm, block)
    rng = scene.transfer_function.range or data_range
    return d, DeviceBlock.upload(dev, block, scene.transfer_function, rng, scene.render.skip_empty)


def _rates(comm, scene, modes, dev) -> dict:
    """Ceilings on `dev` and, per mode, the samples its render kernel takes."""
    from miniapp.ceilings import FETCH_KERNELS, fetch_march, stream_bandwidth
    from miniapp.device_block import DeviceLights
    from miniapp.render import make_renderer
    from miniapp.shadow import ShadowVolume
    from miniapp.timing import PhaseTimer
    import numpy as np
    d, db = _blocks(comm, scene, dev)
    out = {"bandwidth": stream_bandwidth(dev)}
    for mode in modes:
        sc = replace(scene, render=replace(scene.render, shading=mode))
        whole = db if mode == "exact" and comm.size == 1 else None
        if mode == "exact" and comm.size > 1:
            continue                         # exact's whole volume per rank: not counted here
        lights = DeviceLights.upload(dev, sc.lights, db)
        sh = ShadowVolume(dev, db, sc, d, comm, lights) if mode == "shadow" else None
        if sh is not None:       # the grid the kernel reads: computed, not left as allocated
            sh.compute(PhaseTimer(comm.rank))
        r = make_renderer(dev, db, sc, shadow=sh, whole=whole, lights=lights)
        # The render kernel and the ceilings alternating, 3 each, medians.
        ceilings = {kind: (lambda kind=kind: fetch_march(dev, db, scene, runs=1, kind=kind))
                    for kind in FETCH_KERNELS}
        reads = _reads_ceiling(mode, dev, db, sc, sh, r)
        if reads is not None:
            ceilings["reads"] = reads
        secs, per = _alternating(comm, r.render, ceilings)
        out[mode] = (comm.allreduce(r.count_samples()), secs, per, r.kind)
        if sh is not None and hasattr(sh.local, "count_samples"):
            out["light"] = _light_rates(comm, dev, db, sh)
    out["vertices"] = comm.allreduce(int(np.prod(scene.shadow.resolution)))
    return out


def _reads_ceiling(mode, dev, db, scene, sh, r):
    """The ceiling of what `mode`'s render reads beyond the value (shadow:
    each light's grid; phong: the gradient), in the render kernel's shape,
    as a call giving (samples, seconds); None for the modes without one
    (none reads the value alone: its fetch ceiling of that shape)."""
    import numpy as np
    from miniapp.ceilings import fetch_reads
    from miniapp.kernels import f4
    if mode == "shadow":
        args = [sh.grid, sh.grid_t, np.int32(sh.lights.count)]
    elif mode == "phong":
        args = [f4(db.block.spacing)]
    else:
        return None
    return lambda: fetch_reads(dev, db, scene, mode, args, r.kind, runs=1)


def _light_rates(comm, dev, db, sh) -> tuple:
    """The march's light samples taken (after skipping) and its local
    phase's seconds, timed alternating with the light ceilings (3 each,
    medians): (samples, seconds, {kind: (samples, seconds)})."""
    from miniapp.ceilings import LIGHT_KERNELS, fetch_light
    ceilings = {kind: (lambda kind=kind: fetch_light(dev, db, sh.lights, sh.grid_t, runs=1,
                                                     kind=kind))
                for kind in LIGHT_KERNELS}
    secs, per = _alternating(comm, lambda: sh.local.run(sh.grid, sh.grid_t), ceilings)
    return comm.allreduce(sh.local.count_samples(sh.grid_t)), secs, per


def _alternating(comm, work, ceilings, rounds: int = 3) -> tuple:
    """`work` and each ceiling call (giving (samples, seconds)) in turn,
    `rounds` times: work's median seconds and {kind: (samples, median
    seconds)}, each summed over the ranks."""
    import time
    wt, ft, n = [], {kind: [] for kind in ceilings}, {}
    for _ in range(rounds):
        t = time.perf_counter()
        work()
        wt.append(time.perf_counter() - t)
        for kind, ceiling in ceilings.items():
            n[kind], secs = ceiling()
            ft[kind].append(secs)
    return (comm.allreduce(statistics.median(wt)),
            {kind: (comm.allreduce(n[kind]), comm.allreduce(statistics.median(ft[kind])))
             for kind in ceilings})


def _print_rates(rates, modes, med, d, scene) -> None:
    from miniapp.kernels import LANES_W
    print(f"ceilings: streaming copy {rates['bandwidth'] / 1e9:.2f} GB/s; fetch-only trilinear "
          f"march along the same rays (every sample, no skipping), one ray per work item "
          f"(fetch), {LANES_W} in float{LANES_W} lanes (fetch{LANES_W}) and in spans along the ray "
          f"(fetchS), "
          f"timed alternating with each mode's render kernel (medians of 3)")
    print(f"{'mode':<8}{'kernel':>7}{'samples':>12}{'render s':>10}{'M samples/s':>13}"
          f"{'fetch M/s':>11}{f'fetch{LANES_W} M/s':>12}{'fetchS M/s':>12}{'fetch/render':>14}"
          f"{'best/render':>13}{'reads M/s':>11}{'reads/render':>14}"
          f"{'local Mvert/s':>15}{'global Mvert/s':>16}{'global/copy':>13}")
    nan = float("nan")
    for mode in modes:
        if mode not in rates:
            continue
        s, t, ceilings, kind = rates[mode]
        rate = s / t if t > 0 else nan
        fetch = {k: (m / secs if secs > 0 else nan) for k, (m, secs) in ceilings.items()}
        best = max(fetch[k] for k in ("ray", "lanes", "spans"))
        # The reads ceiling: the mode's own kernel, or none's fetch of its shape.
        reads = fetch.get("reads", fetch[kind] if mode == "none" else nan)
        line = (f"{mode:<8}{kind:>7}{s:>12}{t:>10.3f}{rate / 1e6:>13.2f}"
                f"{fetch['ray'] / 1e6:>11.2f}{fetch['lanes'] / 1e6:>12.2f}"
                f"{fetch['spans'] / 1e6:>12.2f}{fetch['ray'] / rate if rate else nan:>14.2f}"
                f"{best / rate if rate else nan:>13.2f}{reads / 1e6:>11.2f}"
                f"{reads / rate if rate else nan:>14.2f}")
        if mode == "shadow":
            v = rates["vertices"]
            tl, tg = med[(d, mode, "shadow.local")], med[(d, mode, "shadow.global")]
            line += f"{v / tl / 1e6:>15.3f}" if tl else f"{'-':>15}"
            line += f"{v / tg / 1e6:>16.3f}" if tg else f"{'-':>16} (one rank: no global phase)"
            if tg:
                # The global phase reads and writes each of its grid values
                # at least once: that at the streaming copy's bandwidth.
                copy = 8 * math.prod(scene.shadow.resolution) * len(scene.lights) / rates["bandwidth"]
                line += f"{tg / copy:>13.1f}"
        print(line)
    if "light" in rates:
        _print_light_rates(rates["light"])


def _print_light_rates(light) -> None:
    """The local phase's light rays (the march) against their ceilings."""
    nan = float("nan")
    s, t, ceilings = light
    rate = s / t if t > 0 else nan
    fetch = {k: (m / secs if secs > 0 else nan) for k, (m, secs) in ceilings.items()}
    print("light rays of shadow.local (march): samples taken after skipping, against a "
          "fetch-only march along the same light rays (every sample, no skipping or "
          "stopping), one sample at a time (fetchL) and in spans (fetchLS), timed "
          "alternating (medians of 3)")
    print(f"{'kernel':<8}{'samples':>12}{'local s':>10}{'M samples/s':>13}{'fetchL M/s':>12}"
          f"{'fetchLS M/s':>13}{'fetchL/local':>14}{'best/local':>12}")
    print(f"{'march':<8}{s:>12}{t:>10.3f}{rate / 1e6:>13.2f}{fetch['ray'] / 1e6:>12.2f}"
          f"{fetch['spans'] / 1e6:>13.2f}{fetch['ray'] / rate if rate else nan:>14.2f}"
          f"{max(fetch.values()) / rate if rate else nan:>12.2f}")


def _tune(comm, scene, select) -> int:
    """Time each render kernel built for none, shadow and phong (ray, lanes,
    spans: render.kernel = auto's choice per mode), then each candidate
    group shape of the render kernel auto now takes for shadow, of
    shadow_local and of the sweep's kernel, on this scene (alternating,
    medians of 3), and remember the fastest of each."""
    import time
    from miniapp import tuning
    from miniapp.render import make_renderer
    from miniapp.shadow import ShadowVolume
    from miniapp.timing import PhaseTimer
    dev = _open(comm, select)                # the device a run would take
    d, db = _blocks(comm, scene, dev)
    sc = replace(scene, render=replace(scene.render, shading="shadow"),
                 shadow=replace(scene.shadow, method="march"))
    sh = ShadowVolume(dev, db, sc, d, comm)
    sh.compute(PhaseTimer(comm.rank))        # render reads the real grid, not the allocation
    kernels = _tune_kernels(comm, dev, db, sc, sh)
    if comm.rank == 0:
        tuning.remember(dev, {}, kernels)
    comm.Barrier()                           # every rank reads the choice back below
    r = make_renderer(dev, db, sc, shadow=sh, lights=sh.lights)
    sw = ShadowVolume(dev, db, replace(sc, shadow=replace(sc.shadow, method="sweep")), d, comm)
    sweep = sw.local                         # sweep_lanes on a CPU, else sweep_level
    best = {}
    for name, obj, ndim, warm, run in (
            (r.kernel_name, r, 2, r.warm, r.render),     # the render.kernel in use
            ("shadow_local", sh.local, 3, lambda: sh.local.warm(sh.grid, sh.grid_t),
             lambda: sh.local.run(sh.grid, sh.grid_t)),
            (sweep.kernel.function_name, sweep, 1, lambda: sweep.warm(sw.grid, sw.grid_t),
             lambda: sweep.run(sw.grid, sw.grid_t))):
        times: dict[tuple, list[float]] = {c: [] for c in tuning.CANDIDATES[name]}
        for _ in range(3):
            for c in times:
                obj.local = c if ndim == 1 else c[:ndim]   # the sweep launches use local[0]
                warm()
                t = time.perf_counter()
                run()
                times[c].append(time.perf_counter() - t)
        med = {c: statistics.median(v) for c, v in times.items()}
        best[name] = min(med, key=med.get)
        if comm.rank == 0:
            print(f"{name}: " + ", ".join(f"{'x'.join(map(str, c[:ndim]))} {m:.4f} s"
                                          for c, m in med.items()) +
                  f"  -> {'x'.join(map(str, best[name][:ndim]))}")
    if comm.rank == 0:
        path = tuning.remember(dev, best)
        print(f"remembered in {path}")
    return 0


def _tune_kernels(comm, dev, db, sc, sh) -> dict[str, str]:
    """{shading: the fastest render kernel built for it} for none, shadow
    and phong on this block: each built kind rendered in turn, 3 rounds,
    medians of the slowest rank's seconds."""
    import time
    import numpy as np
    from mpi4py import MPI
    from miniapp.render import built_kernels, make_renderer
    kernels = {}
    for mode in ("none", "shadow", "phong"):
        sm = replace(sc, render=replace(sc.render, shading=mode))
        kinds = [k for k, ok in built_kernels(sm, int(np.prod(db.block.held))).items() if ok]
        rs = {k: make_renderer(dev, db, replace(sm, render=replace(sm.render, kernel=k)),
                               shadow=sh, lights=sh.lights) for k in kinds}
        times: dict[str, list[float]] = {k: [] for k in kinds}
        for _ in range(3):
            for k, r in rs.items():
                t = time.perf_counter()
                r.render()
                times[k].append(comm.allreduce(time.perf_counter() - t, op=MPI.MAX))
        med = {k: statistics.median(v) for k, v in times.items()}
        kernels[mode] = min(med, key=med.get)
        if comm.rank == 0:
            print(f"render.kernel = auto, {mode}: "
                  + ", ".join(f"{k} {m:.4f} s" for k, m in med.items())
                  + f"  -> {kernels[mode]}")
    return kernels


if __name__ == "__main__":
    sys.exit(main())
