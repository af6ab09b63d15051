"""The device's ceilings and the kernels' work, for miniapp-bench (issue 8):
small kernels of the project's own (cl/bench.cl) that say what the real
kernels' work costs at the least on this device, and counts of the work the
real kernels do (samples taken after skipping, vertices).  Nothing here is
part of a run; the library never prints.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import pyopencl as cl

from .device import Device
from .device_block import DeviceBlock
from .kernels import LANES_W, camera_struct, lanes_defines, lanes_items
from .render.camera import camera_frame, screen_rect


def stream_bandwidth(dev: Device, nbytes: int = 64 << 20, runs: int = 5) -> float:
    """Streaming copy bandwidth in bytes/s (read + write), median of `runs`."""
    n = max(1, nbytes // 16)
    src = dev.buffer(np.ones(4 * n, np.float32))
    dst = dev.empty(16 * n)
    k = dev.kernel("bench.cl", "stream_copy")
    loc = dev.local_size(k, "stream_copy", 1)
    dev.warm(k, loc, src, dst, np.int32(0))
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        dev.launch(k, (n,), loc, src, dst, np.int32(n))
        dev.queue.finish()
        times.append(time.perf_counter() - t)
    return 2.0 * 16 * n / statistics.median(times)


SPIN_STEPS = 4096      # multiply-adds per work item and launch of cl/bench.cl spin


def warm_up(dev: Device, seconds: float) -> int:
    """Keep every compute unit of `dev` busy for at least `seconds` with
    arithmetic alone (cl/bench.cl spin: no memory traffic, nothing read or
    kept), launch after launch; returns the launches made (at least one).
    miniapp-bench --warm-up: a CPU that has just been idle runs the next
    phase slower (its clock, not its caches: reports/performance/README.md,
    ninth session), which weighs most on the shortest phases."""
    k = dev.kernel("bench.cl", "spin")
    loc = dev.local_size(k, "spin", 1)
    items = 4 * int(dev.device.max_compute_units) * int(loc[0])
    out = dev.empty(8)
    launches, t0 = 0, time.perf_counter()
    while launches == 0 or time.perf_counter() - t0 < seconds:
        dev.launch(k, (items,), loc, out, np.int32(SPIN_STEPS))
        dev.queue.finish()
        launches += 1
    return launches


# fetch_march's kinds: the kernel and the rays per work item (cl/bench.cl)
FETCH_KERNELS = {"ray": ("fetch_march", 1), "lanes": ("fetch_lanes", LANES_W),
                 "spans": ("fetch_spans", 1)}


def fetch_march(dev: Device, db: DeviceBlock, scene, runs: int = 3,
                kind: str = "ray") -> tuple[int, float]:
    """(samples, seconds): the render kernel's rays over this block, every
    sample a trilinear fetch and nothing else; seconds the median of `runs`.
    kind: one ray per work item (`ray`), LANES_W in lanes (`lanes`,
    fetch_lanes), or one with its samples in spans vectorised along the ray
    (`spans`, fetch_spans), as the render kernels of those names."""
    name, lanes = FETCH_KERNELS[kind]
    k = dev.kernel("bench.cl", name, lanes_defines(lanes) if kind == "lanes" else None)
    return _view_ceiling(dev, db, scene, k, name, lanes, [], runs)


def _view_ceiling(dev: Device, db: DeviceBlock, scene, k, name: str, lanes: int,
                  mode_args: list, runs: int) -> tuple[int, float]:
    """(samples, seconds) of a ceiling kernel over the render's rays
    (cl/bench.cl: vol, volume, camera, mode_args, out), `lanes` rays per
    work item, warmed for its launch shape first."""
    loc = dev.local_size(k, name, 2)
    frame = camera_frame(scene.camera)
    lo, hi = db.block.bounds()
    x, y, w, h = rect = screen_rect(frame, lo, hi)
    if w == 0 or h == 0:
        return 0, 0.0
    step, ratio, amb = scene.render.step, db.ratio(scene.render.step), scene.render.ambient
    cam = camera_struct(frame, rect, step, ratio, amb)
    out = dev.empty(8 * w * h)
    dev.warm(k, loc, db.vol, db.volume, camera_struct(frame, (0, 0, 0, 0), step, ratio, amb),
             *mode_args, out)
    return _timed(dev, k, lanes_items(w, h, lanes), loc, [db.vol, db.volume, cam, *mode_args, out],
                  out, w * h, runs)


def _timed(dev: Device, k, size, loc, args, out, items: int, runs: int) -> tuple[int, float]:
    """(samples, seconds) of a ceiling kernel writing (sum, count) per item
    to `out`: its count summed, the median of `runs` launches."""
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        dev.launch(k, size, loc, *args)
        dev.queue.finish()
        times.append(time.perf_counter() - t)
    res = np.empty((items, 2), np.float32)
    cl.enqueue_copy(dev.queue, res, out)
    dev.queue.finish()
    return int(res[:, 1].astype(np.int64).sum()), statistics.median(times)


READS_CODES = {"shadow": 1, "phong": 2}   # cl/bench.cl fetch_lanes' READS


def fetch_reads(dev: Device, db: DeviceBlock, scene, mode: str, mode_args: list,
                shape: str = "ray", runs: int = 3) -> tuple[int, float]:
    """(samples, seconds): fetch_march's rays and samples, each sample's
    value and what `mode`'s render must read besides (cl/bench.cl
    fetch_reads_shadow: each light's grid lookup, mode_args = [grid,
    grid_t, nlights]; fetch_reads_phong: the gradient, mode_args =
    [spacing]), in the shape of the render kernel `shape`: one sample at a
    time (`ray`), render_spans' spans (`spans`) or render_lanes' LANES_W
    rays in lanes (`lanes`: fetch_lanes built with READS)."""
    if shape == "lanes":
        k = dev.kernel("bench.cl", "fetch_lanes",
                       {**lanes_defines(LANES_W), "READS": READS_CODES[mode]})
        return _view_ceiling(dev, db, scene, k, "fetch_lanes", LANES_W, mode_args, runs)
    name = f"fetch_reads_{mode}"
    k = dev.kernel("bench.cl", name, {"READ_SPANS": int(shape == "spans")})
    return _view_ceiling(dev, db, scene, k, name, 1, mode_args, runs)


# fetch_light's kinds (cl/bench.cl): one sample at a time, or in spans
LIGHT_KERNELS = {"ray": "fetch_light", "spans": "fetch_light_spans"}


def fetch_light(dev: Device, db: DeviceBlock, lights, grid_t, runs: int = 3,
                kind: str = "ray") -> tuple[int, float]:
    """(samples, seconds): the local phase's light rays (the march, every
    light to every vertex of grid_t over this block), every sample a
    trilinear fetch and nothing else (no transfer function, skipping or
    stopping); seconds the median of `runs`.  kind: one sample at a time
    (`ray`) or in spans of the march's SPAN_DEPTH vectorised along the ray
    (`spans`), as the march's two builds (kernels.span_defines)."""
    from .kernels import SPAN_DEPTH
    from .shadow.local import empty_grid
    name = LIGHT_KERNELS[kind]
    k = dev.kernel("bench.cl", name, {"LIGHT_SPAN": SPAN_DEPTH})
    loc = dev.local_size(k, name, 3)
    res = tuple(int(r) for r in grid_t["res"].item()[:3])
    n = int(np.prod(res))
    out = dev.empty(8 * n)
    dev.warm(k, loc, db.vol, db.volume, *lights.args, empty_grid(grid_t), out)
    return _timed(dev, k, res, loc, [db.vol, db.volume, *lights.args, grid_t, out], out, n, runs)
