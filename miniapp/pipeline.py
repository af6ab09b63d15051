"""One run, on one rank or P, as the paper's Figure 2 draws it:

    plan        volume source, decomposition, device    (known before any read)
    load        this rank's Block                       (volume/)
    build       DeviceBlock, ShadowVolume, renderer     (device_block.py, shadow/, render/)
    shadow      local -> face exchange -> global        (shadow/, once: paper 3.1)
    frames      render -> composite -> write            (render/, composite/, output.py)

The shadow volume is computed once and reused by every frame (only the camera
moves).  Any failure on any rank is turned into the same MiniappError on
every rank at the next agreement point (`agree`), so no rank is left waiting
in a collective.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .composite import COMPOSITORS
from .decomposition import Block, Decomposition, decompose
from .device import Device, describe, open_device, pick_device
from .device_block import DeviceBlock
from .errors import MiniappError
from .output import check_output_path, write_image
from .render import make_renderer, orbit_cameras
from .scene import Camera, Scene
from .shadow import ShadowVolume
from .timing import PhaseTimer
from .volume import VolumeInfo, load_block, open_source

__all__ = ["RunOptions", "RunResult", "Plan", "plan", "execute", "run", "agree",
           "orbit_cameras", "EXACT_WHOLE_LIMIT"]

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


@dataclass
class Plan:
    """What a run will do, known before any vertex is read (the banner)."""
    scene: Scene
    comm: object
    options: RunOptions
    source: object                     # a volume source (miniapp.volume)
    info: VolumeInfo                   # as stored; origin and spacing below win
    decomp: Decomposition
    cl_device: object                  # the pyopencl Device this rank will use
    t_start: float
    seconds: float                     # reading the metadata: booked to `load`

    @property
    def shading(self) -> str:
        return self.scene.render.shading

    @property
    def distributed_shadow(self) -> bool:
        return self.shading == "shadow" and self.comm.size > 1

    def describe(self) -> dict:
        """The run's parameters (the banner, and the CSV's run columns)."""
        s, d = self.scene, self.decomp
        return {"dataset": self.source.name, "dims": "x".join(map(str, d.dims)),
                "shadow_resolution": "x".join(map(str, s.shadow.resolution)),
                "ranks": self.comm.size, "blocks": "x".join(map(str, d.blocks_per_axis)),
                "device": describe(self.cl_device), "shading": self.shading,
                "exchange": s.shadow.exchange if self.distributed_shadow else "",
                "traversal": s.shadow.traversal if self.distributed_shadow else "",
                "width": s.camera.width, "height": s.camera.height}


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


def run(scene: Scene, comm=None, options: RunOptions | None = None) -> RunResult:
    return execute(plan(scene, comm, options))


def plan(scene: Scene, comm=None, options: RunOptions | None = None) -> Plan:
    """Check the outputs, read the volume's metadata, decompose, pick the device."""
    from mpi4py import MPI
    comm = comm or MPI.COMM_WORLD
    opt = options or RunOptions()
    t0 = time.perf_counter()
    agree(comm, lambda: [check_output_path(o) for o in opt.outputs] if comm.rank == 0 else None)
    source = agree(comm, open_source, scene.volume)
    info = source.info
    origin = scene.volume.origin or info.origin
    spacing = scene.volume.spacing or info.spacing
    decomp = agree(comm, decompose, info.dims, comm.size, origin, spacing, opt.blocks, ghost=1)
    agree(comm, _check_exact_fits, scene, comm.size, info.dims)
    cl_device = (opt.opened.device if opt.opened else
                 agree(comm, pick_device, opt.device or scene.device, _node_rank(comm)))
    return Plan(scene, comm, opt, source, info, decomp, cl_device, t0, time.perf_counter() - t0)


def execute(p: Plan) -> RunResult:
    """Load, build, shadow volume, frames: every phase timed on every rank."""
    comm, timer = p.comm, PhaseTimer(p.comm.rank)
    t0 = time.perf_counter()
    block, whole = agree(comm, _load, p)
    nonfinite, tf_range = field_stats(comm, block, p.scene)
    timer.add("load", p.seconds + time.perf_counter() - t0)
    allocated0 = p.options.opened.allocated_bytes if p.options.opened else 0
    with timer.phase("build"):
        dev, renderer, shadow = agree(comm, _build, p, block, whole, tf_range)
    if shadow is not None:
        shadow.compute(timer)
    grids = comm.gather(shadow.read(), root=0) if shadow and p.options.keep_shadow else None
    image, written = _frames(p, timer, renderer, time.perf_counter() - p.t_start)
    timer.memory(dev.allocated_bytes - allocated0)
    records = comm.gather(timer.rows(), root=0)
    flat = [r for rank_rows in records for r in rank_rows] if comm.rank == 0 else []
    return RunResult(image, flat, p.describe(), describe(dev.device), written, nonfinite,
                     grids, dev)


def _load(p: Plan) -> tuple[Block, Block | None]:
    """This rank's block; for `exact` on P ranks also the whole volume, read
    once, the block a slice of it."""
    b = p.decomp.blocks[p.comm.rank]
    if p.shading == "exact" and p.comm.size > 1:
        whole = load_block(p.source, Block.whole(b.dims, b.origin, b.spacing))
        return whole.cut(b), whole
    return load_block(p.source, b), None


def field_stats(comm, block: Block, scene: Scene) -> tuple[int, tuple[float, float]]:
    """NaN/Inf count over all ranks, and the transfer function's range
    ("auto": the finite min and max over all ranks)."""
    from mpi4py import MPI
    own = block.owned_values()
    finite = np.isfinite(own)
    nonfinite = comm.allreduce(int(own.size - np.count_nonzero(finite)))
    if scene.transfer_function.range is not None:
        return nonfinite, scene.transfer_function.range
    lo = float(own[finite].min()) if finite.any() else math.inf
    hi = float(own[finite].max()) if finite.any() else -math.inf
    lo, hi = comm.allreduce(lo, op=MPI.MIN), comm.allreduce(hi, op=MPI.MAX)
    if not hi > lo:
        what = f"all finite values are {lo}" if math.isfinite(lo) else "it has no finite value"
        agree(comm, _raise, f"{scene.path}: transfer_function.range: \"auto\" needs a "
              f"field that is not constant ({what}); give a range")
    return nonfinite, (lo, hi)


def _build(p: Plan, block: Block, whole: Block | None, tf_range):
    """The device, the block on it, the shadow volume's and the renderer's kernels."""
    s = p.scene
    dev = p.options.opened or open_device(device=p.cl_device)
    _check_image_fits(dev, s.camera)
    skip = s.render.skip_empty
    db = DeviceBlock.upload(dev, block, s.transfer_function, tf_range, skip)
    wdb = (DeviceBlock.upload(dev, whole, s.transfer_function, tf_range, skip,
                              tf_points=db.tf_points)
           if whole is not None else None)
    shadow = ShadowVolume(dev, db, s, p.decomp, p.comm) if p.shading == "shadow" else None
    return dev, make_renderer(dev, db, s, shadow=shadow, whole=wdb), shadow


def _frames(p: Plan, timer: PhaseTimer, renderer, setup_seconds: float):
    """Render, composite and write every frame (paper 3.3); returns the root's
    last image and the files written."""
    comm, opt = p.comm, p.options
    composite = COMPOSITORS["direct-send"]
    cams = [c for c in orbit_cameras(p.scene.camera, opt.frames) for _ in range(max(1, opt.repeat))]
    image, written = None, []
    for f, cam in enumerate(cams):
        tf0 = time.perf_counter()
        with timer.phase("render", f):
            rect, partial = renderer.render(cam)
        with timer.phase("composite", f) as rec:
            order = p.decomp.visibility_order(cam.position)
            res = composite(comm, rect, partial, order, cam.width, cam.height)
            rec.wait_seconds = res.wait_seconds
            rec.bytes_sent, rec.bytes_recv = res.bytes_sent, res.bytes_recv
        with timer.phase("write", f):
            if comm.rank == 0:
                image = res.image
            written += _write_frame(comm, opt.outputs, image, f, f == len(cams) - 1)
        waits = sum(r.wait_seconds for r in timer.records if r.frame == f and r.phase != "total")
        total = time.perf_counter() - tf0 + (setup_seconds if f == 0 else 0.0)
        timer.add("total", total - waits, f, wait_seconds=waits)
    return image, written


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


def _node_rank(comm) -> int:
    from mpi4py import MPI
    try:
        node = comm.Split_type(MPI.COMM_TYPE_SHARED)
        r = node.rank
        node.Free()
        return r
    except Exception:  # pragma: no cover - MPI without shared-memory split
        return 0


def _check_exact_fits(scene: Scene, ranks: int, dims) -> None:
    nbytes = 4 * int(np.prod(dims))
    if scene.render.shading == "exact" and ranks > 1 and nbytes > EXACT_WHOLE_LIMIT:
        raise MiniappError(f"exact shading on {ranks} ranks needs the whole volume "
                           f"({nbytes / 2**20:.0f} MiB) on every rank, more than "
                           f"{EXACT_WHOLE_LIMIT / 2**20:.0f} MiB; use shading = \"shadow\" or one rank")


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
