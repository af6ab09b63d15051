"""One run, on one rank or P, as the paper's Figure 2 draws it:

    plan        volume source, decomposition, device    (known before any read)
    load        this rank's Block                       (volume/)
    build       DeviceBlock, ShadowVolume, renderer     (device_block.py, shadow/, render/)
    shadow      local -> face exchange -> global        (shadow/, once: paper 3.1)
    frames      render -> composite -> write            (render/, composite/, output.py)

`RenderState` holds build, shadow and frames for one rank: the device, the
block on it, the shadow volume and the renderer, kept from frame to frame
and rebuilt only where a change invalidates them.  `execute` (miniapp-render)
and `miniapp.InSitu` (a simulation's blocks, in memory) both drive it.  The
shadow volume is computed once and reused by every frame (only the camera
moves).  Any failure on any rank is turned into the same MiniappError on
every rank at the next agreement point (`agree`), so no rank is left waiting
in a collective.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from .composite import compositor
from .collective import agree  # noqa: F401  (re-exported: the drivers' and InSitu's)
from .decomposition import Block, Decomposition, decompose
from .device import Device, describe, open_device, pick_device, probe_seconds
from .device_block import DeviceBlock, DeviceLights
from .errors import MiniappError, SceneError
from .output import check_output_path, write_image
from .render import make_renderer, orbit_cameras, render_kernel
from .scene import Camera, Scene
from .shadow import ShadowVolume
from .timing import PhaseTimer, waited, waiting
from .tuning import device_key, kernel_for_key
from .volume import VolumeInfo, load_block, open_source
from .volume.ghosts import gather_whole

__all__ = ["RunOptions", "RunResult", "Plan", "plan", "execute", "run", "agree", "RenderState",
           "run_columns", "field_stats",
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
    shadow_grids: list | None = None   # per rank (nlights, H, W, L), with keep_shadow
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
    wait_seconds: float = 0.0          # and its collectives' waits: `load`'s too
    probe_seconds: float = 0.0         # the device choice's probe builds: `build`'s

    @property
    def shading(self) -> str:
        return self.scene.render.shading

    def describe(self) -> dict:
        """The run's parameters (the banner, and the CSV's run columns)."""
        return run_columns(self.scene, self.comm.size, self.decomp, self.cl_device,
                           self.source.name)


def run_columns(s: Scene, ranks: int, d: Decomposition, cl_device, dataset: str) -> dict:
    """A run's parameters: the timings CSV's run columns (miniapp.timing)."""
    distributed = s.render.shading == "shadow" and ranks > 1
    sweep = s.render.shading == "shadow" and s.shadow.method == "sweep"
    return {"dataset": dataset, "dims": "x".join(map(str, d.dims)),
            "shadow_resolution": "x".join(map(str, s.shadow.resolution)),
            "ranks": ranks, "blocks": "x".join(map(str, d.blocks_per_axis)),
            "device": describe(cl_device), "shading": s.render.shading,
            "exchange": s.shadow.exchange if distributed else "",
            "traversal": s.shadow.traversal if distributed else "",
            "width": s.camera.width, "height": s.camera.height,
            "composite": s.composite.method,
            "radix": s.composite.radix if s.composite.method == "radix-k" else 0,
            # the options that change speed (docs/performance.md 1)
            "lights": len(s.lights),
            "shadow_method": s.shadow.method if s.render.shading == "shadow" else "",
            "sweep_span": s.shadow.sweep_span if sweep else 0,
            "sweep_step": s.shadow.sweep_step if sweep else 0.0,
            "tf_table": s.transfer_function.table,
            "skip_empty": int(s.render.skip_empty),
            "skip_hidden": int(s.shadow.skip_hidden and s.render.shading == "shadow"
                               and s.shadow.method == "march"),
            "termination": s.render.termination,
            "render_kernel": render_kernel(s, cl_device,
                                           max(int(np.prod(b.held)) for b in d.blocks),
                                           kernel_for_key(device_key(describe(cl_device),
                                                                     cl_device.driver_version),
                                                          s.render.shading))}


def run(scene: Scene, comm=None, options: RunOptions | None = None) -> RunResult:
    return execute(plan(scene, comm, options))


def plan(scene: Scene, comm=None, options: RunOptions | None = None) -> Plan:
    """Check the outputs, read the volume's metadata, decompose, pick the device."""
    from mpi4py import MPI
    comm = comm or MPI.COMM_WORLD
    opt = options or RunOptions()
    t0, w0, p0 = time.perf_counter(), waited(), probe_seconds()
    agree(comm, lambda: [check_output_path(o) for o in opt.outputs] if comm.rank == 0 else None)
    source = agree(comm, open_source, scene.volume)
    info = source.info
    origin = scene.volume.origin or info.origin
    spacing = scene.volume.spacing or info.spacing
    decomp = agree(comm, decompose, info.dims, comm.size, origin, spacing, opt.blocks, ghost=1)
    agree(comm, _check_exact_fits, scene, comm.size, info.dims)
    cl_device = opt.opened.device if opt.opened else rank_device(comm, opt.device or scene.device)
    waits, probed = waited() - w0, probe_seconds() - p0
    return Plan(scene, comm, opt, source, info, decomp, cl_device, t0,
                time.perf_counter() - t0 - waits - probed, waits, probed)


def execute(p: Plan) -> RunResult:
    """Load, build, shadow volume, frames: every phase timed on every rank."""
    comm, timer = p.comm, PhaseTimer(p.comm.rank)
    t0, w0 = time.perf_counter(), waited()
    block, whole = agree(comm, _load, p)
    state = RenderState(comm, p.scene, p.cl_device, p.options.opened)
    nonfinite = state.load(p.decomp, block, whole)
    waits = waited() - w0
    timer.add("load", p.seconds + time.perf_counter() - t0 - waits,
              wait_seconds=p.wait_seconds + waits)
    state.prepare(timer)
    timer.book("build", p.probe_seconds)    # a compilation, as the build's own
    shadow = state.shadow
    grids = comm.gather(shadow.read(), root=0) if shadow and p.options.keep_shadow else None
    cams = [c for c in orbit_cameras(p.scene.camera, p.options.frames)
            for _ in range(max(1, p.options.repeat))]
    image, written = state.frames(timer, cams, p.options.outputs, time.perf_counter() - p.t_start)
    timer.memory(state.dev.allocated_bytes - state.allocated0)
    records = comm.gather(timer.rows(), root=0)
    flat = [r for rank_rows in records for r in rank_rows] if comm.rank == 0 else []
    return RunResult(image, flat, p.describe(), describe(state.dev.device), written, nonfinite,
                     grids, state.dev)


def _load(p: Plan) -> tuple[Block, Block | None]:
    """This rank's block; for `exact` on P ranks also the whole volume, read
    once, the block a slice of it."""
    b = p.decomp.blocks[p.comm.rank]
    if p.shading == "exact" and p.comm.size > 1:
        whole = load_block(p.source, Block.whole(b.dims, b.origin, b.spacing))
        return whole.cut(b), whole
    return load_block(p.source, b), None


class RenderState:
    """One rank's part of the render, kept from frame to frame: the device,
    the block on it (DeviceBlock: values, macrocell occupancy, transfer
    function), the shadow volume and the renderer.  `load` hands it a block
    and `update` a changed scene; each drops what the change invalidates,
    and `prepare` builds again only what was dropped (the paper's
    amortisation: the shadow volume outlives camera moves):

        new values           everything but the device
        transfer function    occupancy, shadow volume, renderer
          (render.skip_empty too)
        light, [shadow]      shadow volume, renderer
          (render.termination too)
        [render], [phong]    renderer
        camera               nothing

    miniapp-render (execute) and miniapp.InSitu share it.  `built` names
    what the last `prepare` built: "block", "occupancy", "shadow", "renderer"."""

    def __init__(self, comm, scene: Scene, cl_device, opened: Device | None = None):
        self.comm, self.scene, self.cl_device = comm, scene, cl_device
        self.dev: Device | None = opened
        self.allocated0 = opened.allocated_bytes if opened else 0
        self.decomp: Decomposition | None = None
        # The device's world is the volume's frame: every position less the
        # volume's origin, in float64 (docs/numerics.md 5: float32 world
        # coordinates 1e7 from 0 lost whole cells).  `block`, `whole` and
        # `vdecomp` are in it; `decomp` and `scene` are the caller's.
        self.frame = (0.0, 0.0, 0.0)
        self.vdecomp: Decomposition | None = None
        self.block = self.whole = None
        self.data_range: tuple[float, float] | None = None   # finite min, max over all ranks
        self.vol = None                      # the values on the device (DeviceBlock.vol)
        self.ranges = None                   # and their macrocell ranges (DeviceBlock.ranges)
        self.db = self.wdb = self.shadow = self.renderer = None
        self.shadow_stale = True
        self.shadow_computes = 0             # computes begun (InSitu's rollback reads it)
        self.unphased_waits = 0.0            # prepare's waits outside its phases
        self.built: tuple[str, ...] = ()
        # InSitu: each rank's own device work (render, the shadow volume's
        # local and global phases) in agree, so that an error there is every
        # rank's (a library cannot abort its simulation as miniapp-render's
        # hook does); an allgather more per frame.
        self.guard = False

    def load(self, decomp: Decomposition, block: Block, whole: Block | None = None) -> int:
        """New values (and, for `exact` on P ranks, the whole volume, else
        gathered when first needed); returns the NaN/Inf count over all ranks."""
        nonfinite, self.data_range = field_stats(self.comm, block)
        self.decomp, self.frame = decomp, tuple(float(o) for o in decomp.origin)
        self.vdecomp = _decomp_in_frame(decomp)
        self.block, self.whole = _block_in_frame(block), _block_in_frame(whole)
        self.vol = self.ranges = self.db = self.wdb = self.shadow = self.renderer = None
        self.shadow_stale = True
        return nonfinite

    def update(self, scene: Scene) -> None:
        """A new scene for the same data; drops what its changes invalidate."""
        old, self.scene = self.scene, scene
        # render.skip_empty is the occupancy's; render.termination also stops
        # the light rays of the shadow volume (cl/common.h ERT_TAU).
        tf = (old.transfer_function != scene.transfer_function
              or old.render.skip_empty != scene.render.skip_empty)
        shadow = tf or (old.lights, old.shadow, old.render.termination) != (
            scene.lights, scene.shadow, scene.render.termination)
        if tf:
            self.db = self.wdb = None            # occupancy and tf; `vol` keeps the values
        if shadow:
            self.shadow, self.shadow_stale = None, True
        if shadow or (old.render, old.phong) != (scene.render, scene.phong):
            self.renderer = None

    @property
    def shading(self) -> str:
        return self.scene.render.shading

    def tf_range(self) -> tuple[float, float]:
        """The transfer function's range: the scene's, or ("auto") the data's."""
        tf = self.scene.transfer_function
        if tf.range is not None:
            return tf.range
        lo, hi = self.data_range
        if not hi > lo:
            what = f"all finite values are {lo}" if math.isfinite(lo) else "it has no finite value"
            raise MiniappError(f"{self.scene.path}: transfer_function.range: \"auto\" needs a "
                               f"field that is not constant ({what}); give a range")
        return lo, hi

    def prepare(self, timer: PhaseTimer) -> None:
        """Build what is missing (one `build` record if anything is), then
        compute the shadow volume if it is stale (the `shadow.*` records)."""
        comm, built = self.comm, []
        if self.shading == "exact" and comm.size > 1 and self.whole is None:
            agree(comm, _check_exact_fits, self.scene, comm.size, self.decomp.dims)
            with timer.phase("load"):            # exact's light marches: the whole volume
                self.whole, self.wdb = gather_whole(comm, self.vdecomp, self.block), None
        if self._missing():
            with timer.phase("build"):
                agree(comm, self._build, built)
        else:
            w = waited()
            agree(comm, _check_frame, self.dev, self.scene, self.decomp)
            self.unphased_waits += waited() - w      # in no phase: the caller books it
        if self.shading == "shadow" and self.shadow_stale:
            self.shadow_computes += 1                # a failed compute may leave it half written
            self.shadow.compute(timer, self.guard)
            self.shadow_stale = False
        self.built = tuple(built)

    def _missing(self) -> bool:
        return (self.dev is None or self.db is None or self.renderer is None
                or (self.shading == "shadow" and self.shadow is None)
                or (self.shading == "exact" and self.whole is not None and self.wdb is None))

    def _build(self, built: list) -> None:
        """The device, the block on it, the shadow volume's and the renderer's kernels."""
        s = _scene_in_frame(self.scene, self.frame)
        if self.dev is None:
            self.dev = open_device(device=self.cl_device)
        _check_frame(self.dev, s, self.vdecomp)
        tf_range = self.tf_range()
        if self.db is None:
            built.append("block" if self.vol is None else "occupancy")
            self.db = DeviceBlock.upload(self.dev, self.block, s.transfer_function, tf_range,
                                         s.render.skip_empty, vol=self.vol, ranges=self.ranges)
            self.vol = self.db.vol
            self.ranges = self.db.ranges
        if self.whole is not None and self.wdb is None and self.shading == "exact":
            self.wdb = DeviceBlock.upload(self.dev, self.whole, s.transfer_function, tf_range,
                                          s.render.skip_empty, tf_points=self.db.tf_points)
        # The lights change with the scene's [[light]] tables: a new set for
        # whatever is rebuilt (the shadow volume and the renderer read them).
        lights = DeviceLights.upload(self.dev, s.lights, self.db)
        if self.shading == "shadow" and self.shadow is None:
            self.shadow = ShadowVolume(self.dev, self.db, s, self.vdecomp, self.comm, lights)
            self.shadow_stale = True
            built.append("shadow")
        if self.renderer is None:
            self.renderer = make_renderer(self.dev, self.db, s, shadow=self.shadow,
                                          whole=self.wdb, lights=lights)
            built.append("renderer")

    def frames(self, timer: PhaseTimer, cams, outputs=(), setup_seconds: float = 0.0,
               setup_waits: float = 0.0):
        """Render, composite and write one frame per camera (paper 3.3);
        returns the root's last image and the files written.  Frame 0's
        total holds `setup_seconds`, of which `setup_waits` were waits in
        no phase's record."""
        comm = self.comm
        composite = compositor(self.scene.composite)
        image, written = None, []
        for f, cam in enumerate(cams):
            tf0 = time.perf_counter()
            with timer.phase("render", f):
                vcam = _camera_in_frame(cam, self.frame)
                rect, partial = (agree(comm, self.renderer.render, vcam) if self.guard
                                 else self.renderer.render(vcam))
            with timer.phase("composite", f) as rec:
                order = self.decomp.visibility_order(cam.position)
                res = composite(comm, rect, partial, order, cam.width, cam.height)
                rec.wait_seconds = res.wait_seconds
                rec.bytes_sent, rec.bytes_recv = res.bytes_sent, res.bytes_recv
                rec.messages = res.messages
            with timer.phase("write", f):
                if comm.rank == 0:
                    image = res.image
                written += _write_frame(comm, outputs, image, f, f == len(cams) - 1)
            waits = sum(r.wait_seconds for r in timer.records if r.frame == f and r.phase != "total")
            waits += setup_waits if f == 0 else 0.0
            total = time.perf_counter() - tf0 + (setup_seconds if f == 0 else 0.0)
            timer.add("total", total - waits, f, wait_seconds=waits)
        return image, written


def _in_frame(p, frame) -> tuple[float, float, float]:
    return tuple(float(a) - float(f) for a, f in zip(p, frame))


def _block_in_frame(block: Block | None) -> Block | None:
    """The block in its volume's frame (origin 0; the same vertices)."""
    return None if block is None else dataclasses.replace(block, origin=(0.0, 0.0, 0.0))


def _decomp_in_frame(decomp: Decomposition) -> Decomposition:
    return dataclasses.replace(decomp, origin=(0.0, 0.0, 0.0),
                               blocks=tuple(_block_in_frame(b) for b in decomp.blocks))


def _camera_in_frame(cam: Camera, frame) -> Camera:
    return dataclasses.replace(cam, position=_in_frame(cam.position, frame),
                               look_at=_in_frame(cam.look_at, frame))


def _scene_in_frame(scene: Scene, frame) -> Scene:
    """The scene's camera and point lights in the volume's frame (less its
    origin, in float64); directions are the same in it."""
    lights = tuple(light if light.position is None else
                   dataclasses.replace(light, position=_in_frame(light.position, frame))
                   for light in scene.lights)
    return dataclasses.replace(scene, camera=_camera_in_frame(scene.camera, frame),
                               lights=lights)


def field_stats(comm, block: Block) -> tuple[int, tuple[float, float]]:
    """NaN/Inf count over the grid's vertices (each once), and the finite
    min and max over all ranks (the transfer function's "auto" range;
    +-inf where none is finite)."""
    from mpi4py import MPI
    own = block.owned_values()
    # min and max propagate NaN and reach +-Inf: both finite, every value
    # is, and two passes over the values do (a 256^3 block: 60 -> 12 ms,
    # no mask and no copies of the finite values).
    lo, hi = (float(own.min()), float(own.max())) if own.size else (math.nan, math.nan)
    if math.isfinite(lo) and math.isfinite(hi):
        nonfinite = 0
    else:
        finite = np.isfinite(own)
        # Each vertex counted once over the ranks: the plane a block shares
        # with its upper neighbour is counted there (it was counted on both).
        alone = finite[tuple(slice(0, finite.shape[i] - int(block.hi[2 - i] < block.dims[2 - i] - 1))
                             for i in range(3))]
        nonfinite = int(alone.size - np.count_nonzero(alone))
        lo = float(own[finite].min()) if finite.any() else math.inf
        hi = float(own[finite].max()) if finite.any() else -math.inf
    with waiting():                              # for the other ranks' reads
        nonfinite = comm.allreduce(nonfinite)
        lo, hi = comm.allreduce(lo, op=MPI.MIN), comm.allreduce(hi, op=MPI.MAX)
    return nonfinite, (lo, hi)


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


def rank_device(comm, select: str | None):
    """This rank's OpenCL device (a pyopencl Device) for `select`
    (pick_device, by the rank's place on its node), chosen on every rank
    together (agree): plan's, InSitu's and miniapp-bench --warm-up's."""
    return agree(comm, pick_device, select, _node_rank(comm))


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


# A ray's sample index k is a float32 (exact below 2^24) and its count an int
# (cl/render.cl, cl/common.h): a step that many times shorter than the ray
# took no sample at all (an empty image, or no shadow), silently.
MAX_RAY_SAMPLES = 1 << 24


def _check_frame(dev: Device, scene: Scene, decomp: Decomposition) -> None:
    _check_image_fits(dev, scene.camera)
    _check_sample_counts(scene, decomp)


def _check_sample_counts(scene: Scene, decomp: Decomposition) -> None:
    """The longest view ray (the eye to the volume's farthest corner) and
    light ray (a point light's to that corner, a directional light's the
    volume's diagonal) take fewer than MAX_RAY_SAMPLES samples."""
    import itertools
    lo = np.asarray(decomp.origin, dtype=np.float64)
    hi = lo + (np.asarray(decomp.dims, dtype=np.float64) - 1) * np.asarray(decomp.spacing)
    corners = np.array(list(itertools.product(*zip(lo, hi))))

    def farthest(p) -> float:
        return float(np.max(np.linalg.norm(corners - np.asarray(p, dtype=np.float64), axis=1)))

    rays = [("render.step", scene.render.step, farthest(scene.camera.position))]
    for i, light in enumerate(scene.lights):
        name = "light.step" if len(scene.lights) == 1 else f"light[{i}].step"
        length = (farthest(light.position) if light.position is not None
                  else float(np.linalg.norm(hi - lo)))
        rays.append((name, light.step, length))
    for name, step, length in rays:
        if length / step >= MAX_RAY_SAMPLES:
            raise SceneError(f"{scene.path}: {name} = {step:g} takes {length / step:.3g} samples "
                             f"along the longest ray ({length:g} long), at most "
                             f"{MAX_RAY_SAMPLES} (2^24): make it larger")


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
