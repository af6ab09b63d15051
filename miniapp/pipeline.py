"""One run, on one rank or P: scene -> blocks -> shadow volume -> frames.

    decomposition  blocks, ghosts, visibility order    (decomposition.py)
    io             this rank's block only              (io.py)
    device         context, programs built once        (device.py)
    shadow         local -> face exchange -> global    (render.py, shadow.py)
    render         one partial image per block         (render.py)
    composite      direct send, gather at the root     (composite.py)
    output         written atomically by the root      (output.py)

The shadow volume is computed once and reused by every frame (paper 3.1:
only the camera moves).  Any failure on any rank is turned into the same
MiniappError on every rank at the next agreement point, so no rank is left
waiting in a collective.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import io
from .composite import direct_send
from .decomposition import Decomposition, decompose
from .device import Device, describe, open_device
from .errors import MiniappError
from .output import check_output_path, write_image
from .render import BlockData, Renderer
from .scene import Camera, Scene
from .shadow import block_grid_tables, face_exchange
from .timing import PhaseTimer

# `exact` on P ranks needs the whole volume on every rank; above this it refuses.
EXACT_WHOLE_LIMIT = 1 << 30


@dataclass
class RunOptions:
    device: str | None = None
    blocks: tuple[int, int, int] | None = None
    repeat: int = 1                    # renders per camera position
    frames: int = 1                    # camera positions on an orbit about look_at
    outputs: tuple[str, ...] = ()      # written by the root; "{frame}" expands per frame
    keep_shadow: bool = False          # gather every rank's shadow grid at the root
    opened: Device | None = None       # reuse an open device (programs stay built)


@dataclass
class RunResult:
    image: np.ndarray | None           # the last frame, on the root
    records: list[dict]                # every rank's phase records (on the root)
    run: dict                          # the run's parameters, for the CSV
    device: str
    written: list[str] = field(default_factory=list)
    nonfinite: int = 0
    shadow_grids: list | None = None   # per rank (H, W, L), with keep_shadow
    opened: Device | None = None       # the device used, to pass to the next run


def agree(comm, fn, *args, **kwargs):
    """Run fn on every rank; if it fails on any rank, raise on every rank the
    first failing rank's message (so no rank waits forever in a collective)."""
    err, out = None, None
    try:
        out = fn(*args, **kwargs)
    except MiniappError as e:
        err = str(e)
    except (OSError, ValueError, MemoryError) as e:
        err = f"{type(e).__name__}: {e}"
    errs = comm.allgather(err)
    for e in errs:
        if e is not None:
            raise MiniappError(e)
    return out


def orbit_cameras(cam: Camera, frames: int) -> list[Camera]:
    """`frames` positions on a circle about look_at, around the up axis."""
    if frames <= 1:
        return [cam]
    c = np.asarray(cam.look_at, float)
    p = np.asarray(cam.position, float) - c
    u = np.asarray(cam.up, float) / np.linalg.norm(cam.up)
    out = []
    for f in range(frames):
        th = 2.0 * math.pi * f / frames
        # Rodrigues' rotation of p about u.
        q = p * math.cos(th) + np.cross(u, p) * math.sin(th) + u * np.dot(u, p) * (1 - math.cos(th))
        out.append(replace(cam, position=tuple(float(v) for v in c + q)))
    return out


def _node_rank(comm) -> int:
    from mpi4py import MPI
    try:
        node = comm.Split_type(MPI.COMM_TYPE_SHARED)
        r = node.rank
        node.Free()
        return r
    except Exception:  # pragma: no cover - MPI without shared-memory split
        return 0


def run(scene: Scene, comm=None, options: RunOptions | None = None) -> RunResult:
    from mpi4py import MPI

    comm = comm or MPI.COMM_WORLD
    opt = options or RunOptions()
    P, me = comm.size, comm.rank
    timer = PhaseTimer(me)
    t_start = time.perf_counter()
    shading = scene.render.shading

    # Outputs are checked before any work (the root writes them).
    agree(comm, lambda: [check_output_path(o) for o in opt.outputs] if me == 0 else None)

    # -- load: metadata, decomposition, this rank's block --------------------
    with timer.phase("load"):
        info = agree(comm, io.volume_info, scene.volume.file, scene.volume.dataset)
        origin = scene.volume.origin or info.origin
        spacing = scene.volume.spacing or info.spacing
        decomp: Decomposition = agree(comm, decompose, info.dims, P, origin, spacing,
                                      opt.blocks, ghost=1)
        b = decomp.blocks[me]
        if shading == "exact" and P > 1:
            nbytes = 4 * int(np.prod(info.dims))
            if nbytes > EXACT_WHOLE_LIMIT:
                agree(comm, _raise, f"exact shading on {P} ranks needs the whole volume "
                      f"({nbytes / 2**20:.0f} MiB) on every rank, more than "
                      f"{EXACT_WHOLE_LIMIT / 2**20:.0f} MiB; use shading = \"shadow\" or one rank")
        whole = None
        if shading == "exact" and P > 1:
            # Every rank holds the whole volume for its light marches; its
            # block is a view of it, not a second read.
            last = tuple(d - 1 for d in info.dims)
            allv = agree(comm, io.read_extent, scene.volume.file, scene.volume.dataset,
                         (0, 0, 0), last)
            whole = BlockData(allv, (0, 0, 0), (0, 0, 0), last, info.dims,
                              tuple(origin), tuple(spacing))
            values = np.ascontiguousarray(allv[b.ghost_lo[2]:b.ghost_hi[2] + 1,
                                               b.ghost_lo[1]:b.ghost_hi[1] + 1,
                                               b.ghost_lo[0]:b.ghost_hi[0] + 1])
        else:
            values = agree(comm, io.read_extent, scene.volume.file, scene.volume.dataset,
                           b.ghost_lo, b.ghost_hi)
        block = BlockData(values, b.ghost_lo, b.lo, b.hi, info.dims, tuple(origin), tuple(spacing))
        own = values[b.lo[2] - b.ghost_lo[2]:b.hi[2] - b.ghost_lo[2] + 1,
                     b.lo[1] - b.ghost_lo[1]:b.hi[1] - b.ghost_lo[1] + 1,
                     b.lo[0] - b.ghost_lo[0]:b.hi[0] - b.ghost_lo[0] + 1]
        finite = np.isfinite(own)
        nonfinite = comm.allreduce(int(own.size - np.count_nonzero(finite)))
        tf_range = scene.transfer_function.range
        if tf_range is None:
            lo = float(own[finite].min()) if finite.any() else math.inf
            hi = float(own[finite].max()) if finite.any() else -math.inf
            lo, hi = comm.allreduce(lo, op=MPI.MIN), comm.allreduce(hi, op=MPI.MAX)
            if not hi > lo:
                what = (f"all finite values are {lo}" if math.isfinite(lo)
                        else "it has no finite value")
                agree(comm, _raise, f"{scene.path}: transfer_function.range: \"auto\" needs a "
                      f"field that is not constant ({what}); give a range")
            tf_range = (lo, hi)

    # -- build: device, programs, buffers ------------------------------------
    t0 = time.perf_counter()
    dev: Device = opt.opened or agree(comm, open_device, opt.device or scene.device,
                                      _node_rank(comm))
    agree(comm, _check_image_fits, dev, scene.camera)
    renderer: Renderer = agree(comm, Renderer, dev, scene, block, tf_range, whole)
    if shading == "shadow" and P > 1:
        agree(comm, renderer.global_kernel)
    timer.add("build", time.perf_counter() - t0)

    # -- shadow volume (paper 3.2), once ---------------------------------------
    shadow_grids = None
    if shading == "shadow":
        with timer.phase("shadow.local"):
            renderer.shadow_local()
        if P > 1:
            grid = renderer.read_shadow()
            ex = face_exchange(comm, decomp, grid, scene.shadow.resolution,
                               scene.light.position, scene.shadow.exchange)
            timer.add("shadow.exchange", ex.seconds, wait_seconds=ex.wait_seconds,
                      bytes_sent=ex.bytes_sent, bytes_recv=ex.bytes_recv)
            with timer.phase("shadow.global"):
                rank_of, planes = block_grid_tables(decomp)
                renderer.shadow_global(ex, me, decomp.blocks_per_axis, b.index, rank_of, planes)
        else:
            timer.add("shadow.exchange", 0.0)
            timer.add("shadow.global", 0.0)
        if opt.keep_shadow:
            shadow_grids = comm.gather(renderer.read_shadow(), root=0)
    setup_seconds = time.perf_counter() - t_start

    # -- frames (paper 3.3) ----------------------------------------------------
    cams = [c for c in orbit_cameras(scene.camera, opt.frames) for _ in range(max(1, opt.repeat))]
    image, written = None, []
    for f, cam in enumerate(cams):
        tf0 = time.perf_counter()
        with timer.phase("render", f):
            rect, partial = renderer.render(cam)
        with timer.phase("composite", f) as rec:
            order = decomp.visibility_order(cam.position)
            res = direct_send(comm, rect, partial, order, cam.width, cam.height)
            rec.wait_seconds = res.wait_seconds
            rec.bytes_sent, rec.bytes_recv = res.bytes_sent, res.bytes_recv
        with timer.phase("write", f):
            if me == 0:
                image = res.image
            written += _write_frame(comm, opt.outputs, image, f, f == len(cams) - 1)
        waits = sum(r.wait_seconds for r in timer.records if r.frame == f and r.phase != "total")
        total = time.perf_counter() - tf0 + (setup_seconds if f == 0 else 0.0)
        timer.add("total", total - waits, f, wait_seconds=waits)
    records = comm.gather(timer.rows(), root=0)
    run_info = {
        "dataset": Path(scene.volume.file).name,
        "dims": "x".join(str(d) for d in info.dims),
        "shadow_resolution": "x".join(str(r) for r in scene.shadow.resolution),
        "ranks": P,
        "blocks": "x".join(str(v) for v in decomp.blocks_per_axis),
        "device": describe(dev.device),
        "shading": shading,
        "exchange": scene.shadow.exchange if (shading == "shadow" and P > 1) else "",
        "traversal": scene.shadow.traversal if (shading == "shadow" and P > 1) else "",
        "width": scene.camera.width,
        "height": scene.camera.height,
    }
    flat = [r for rank_rows in records for r in rank_rows] if me == 0 else []
    return RunResult(image if me == 0 else None, flat, run_info, describe(dev.device),
                     written, nonfinite, shadow_grids, dev)


def _write_frame(comm, outputs, image, frame: int, last: bool) -> list[str]:
    """The root writes frame `frame`'s files; a failure there is raised on
    every rank (agree), so no rank waits for a root that has given up."""
    def write():
        if comm.rank != 0:
            return []
        out = []
        for o in outputs:
            if "{frame" in o:
                out.append(str(write_image(o.format(frame=frame), image)))
            elif last:
                out.append(str(write_image(o, image)))
        return out
    return agree(comm, write)


def _check_image_fits(dev: Device, cam: Camera) -> None:
    """A float RGBA image of width x height must fit one device allocation
    (the partial image of a block can be the whole screen)."""
    nbytes = 16 * cam.width * cam.height
    limit = int(dev.device.max_mem_alloc_size)
    if nbytes > limit:
        raise MiniappError(
            f"camera.width x camera.height = {cam.width} x {cam.height} needs "
            f"{nbytes / 2**20:.0f} MiB of float RGBA, more than {dev.name} can allocate "
            f"at once ({limit / 2**20:.0f} MiB)")


def _raise(msg: str):
    raise MiniappError(msg)
