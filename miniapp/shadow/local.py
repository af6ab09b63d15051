"""Local shadow volume generation (paper 3.2.1): a rank's light
transmittance at its shadow-grid vertices, through its own domain only.

LOCAL_METHODS maps shadow.method to a class with `run(grid, grid_t)`; each
fills the grid buffer (x fastest, one grid per light) with the local T of
the owned cells.
"""

from __future__ import annotations

import numpy as np
import pyopencl as cl

from ..device import Device
from ..device_block import DeviceBlock, DeviceLights, fold_ranges, opaque_between


def empty_grid(grid_t):
    """grid_t with no vertices: every work item returns at its bounds check."""
    g = grid_t.copy()
    g["res"] = (0, 0, 0, 0)
    return g


def visible_vertices(db: DeviceBlock, res, exchanged: bool) -> np.ndarray:
    """shadow.skip_hidden: uint8 per shadow-grid vertex (x fastest), 1 where
    a visible sample may read it.  A sample reads the 8 vertices of the
    shadow cell it falls in (shadow_lookup), and is visible only if its
    opacity is > 0; its value interpolates the volume vertices around it.
    So a cell is needed if the transfer function may give opacity to some
    value of the volume vertices under it, one vertex wider on every side
    (float rounding at cell faces); a vertex is needed if a cell around it
    is.  With `exchanged` (P ranks) the grid's faces are needed too: the
    other ranks read them (paper 3.2.2)."""
    b = db.block
    L, W, H = (int(r) for r in res)
    lo, hi = b.bounds()
    vals = b.values
    with np.errstate(invalid="ignore"):
        # z first: its takes are whole planes, and each pass leaves about
        # res / dims of the array to the next (2x faster than x first).
        for axis_np, (n, a) in zip((0, 1, 2), ((H, 2), (W, 1), (L, 0))):
            # Cell c's world span along axis a, in the held vertices' indices.
            edges = lo[a] + (hi[a] - lo[a]) * np.arange(n) / (n - 1)   # n >= 2 (scene.py)
            idx = (edges - b.origin[a]) / b.spacing[a] - b.ghost_lo[a]
            nv = vals.shape[axis_np]
            first = np.clip(np.floor(idx[:-1]).astype(np.int64) - 1, 0, nv - 1)
            last = np.clip(np.ceil(idx[1:]).astype(np.int64) + 1, 0, nv - 1)
            if axis_np == 0:                 # one take of the values for both
                lo_v, hi_v = fold_ranges(vals, axis_np, first, last, np.fmin, np.fmax)
            else:
                lo_v, = fold_ranges(lo_v, axis_np, first, last, np.fmin)
                hi_v, = fold_ranges(hi_v, axis_np, first, last, np.fmax)
    cell = opaque_between(lo_v, hi_v, db.opacity, db.tf_range)       # (H-1, W-1, L-1)
    need = np.zeros((H, W, L), dtype=bool)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                need[dz:dz + cell.shape[0], dy:dy + cell.shape[1], dx:dx + cell.shape[2]] |= cell
    if exchanged:
        need[0] = need[-1] = True
        need[:, 0] = need[:, -1] = True
        need[:, :, 0] = need[:, :, -1] = True
    return np.ascontiguousarray(need, dtype=np.uint8).ravel()


class MarchLocal:
    """"march", the paper's: a light ray marched to every vertex, every light
    in one launch (cl/shadow_local.cl); with shadow.skip_hidden only to the
    vertices a visible sample may read (visible_vertices)."""
    method = "march"

    def __init__(self, dev: Device, db: DeviceBlock, lights: DeviceLights,
                 defines: dict | None = None, spec=None, exchanged: bool = False):
        """`defines`: build defines shared by the local methods (ERT_TAU,
        render.termination: the light rays stop there too); `spec` the
        scene's ShadowSpec (a method's own parameters); `exchanged`: other
        ranks read this grid's faces."""
        self.dev, self.db, self.lights = dev, db, lights
        self.skip_hidden = bool(spec is not None and spec.skip_hidden)
        self.exchanged = exchanged
        self.defines = {**(defines or {}), **({"SKIP_HIDDEN": 1} if self.skip_hidden else {})}
        self.kernel = dev.kernel("shadow_local.cl", "shadow_local", self.defines)
        self.local = dev.local_size(self.kernel, "shadow_local", 3)
        self._needed = None                  # (res, buffer, fraction needed)

    def needed(self, grid_t) -> list:
        """The kernel's `needed` argument (with skip_hidden), made once per grid."""
        if not self.skip_hidden:
            return []
        res = tuple(int(r) for r in grid_t["res"].item()[:3])
        if self._needed is None or self._needed[0] != res:
            mask = (visible_vertices(self.db, res, self.exchanged) if all(res)
                    else np.zeros(1, np.uint8))
            self._needed = (res, self.dev.buffer(mask), float(mask.mean()))
        return [self._needed[1]]

    @property
    def needed_fraction(self) -> float:
        """The share of vertices marched (1 without skip_hidden)."""
        return self._needed[2] if self.skip_hidden and self._needed else 1.0

    def warm(self, grid, grid_t) -> None:
        """Compile for the launch shape now (build): a grid of no vertices;
        and the visible vertices of the real grid (needed() makes them once)."""
        self.dev.warm(self.kernel, self.local, *self.db.args, *self.lights.args,
                      empty_grid(grid_t), *self.needed(grid_t), grid)

    def run(self, grid, grid_t) -> None:
        res = tuple(int(r) for r in grid_t["res"].item()[:3])
        self.dev.launch(self.kernel, res, self.local, *self.db.args, *self.lights.args, grid_t,
                        *self.needed(grid_t), grid)
        self.dev.queue.finish()

    def count_samples(self, grid_t) -> int:
        """The light samples run() takes, every light's rays (fetched after
        empty-space skipping, up to where each ray stops): the same kernel
        built with COUNT_LIGHT_SAMPLES, for miniapp-bench's rates."""
        if self.db.transparent:              # ShadowVolume.compute marches nothing
            return 0
        k = self.dev.kernel("shadow_local.cl", "shadow_local",
                            {**self.defines, "COUNT_LIGHT_SAMPLES": 1})
        res = tuple(int(r) for r in grid_t["res"].item()[:3])
        counts = np.empty(int(np.prod(res)) * self.lights.count, np.float32)
        out = self.dev.empty(counts.nbytes)
        self.dev.launch(k, res, self.local, *self.db.args, *self.lights.args, grid_t,
                        *self.needed(grid_t), out)
        cl.enqueue_copy(self.dev.queue, counts, out)
        self.dev.queue.finish()
        return int(counts.astype(np.int64).sum())


SWEEP_LANES = 16     # sweep_lanes' vertices per work item (8, 16, 32, 64: within 10 % at 128^3)


def sweep_levels(per) -> np.ndarray:
    """Each vertex's level (int32, x fastest) for cl/shadow_sweep.cl, from
    sweep_level_axes' per-axis terms `per`; the vertices a vertex reads are
    at lower levels.  For a point light the sum over axes of ceil(|v_a -
    l_a|), l its fractional grid index; for a directional light d the sum of
    the index distances from the grid's faces that it meets first (i where
    d_a > 0, n - 1 - i where d_a < 0, nothing where d_a = 0)."""
    lev = per[2][:, None, None] + per[1][None, :, None] + per[0][None, None, :]
    return np.ascontiguousarray(lev, dtype=np.int32).ravel()


def sweep_level_axes(res, lo, hi, light) -> list[np.ndarray]:
    """The levels' per-axis terms (int32, one array per axis; `light` a scene
    Light): the level of vertex (i, j, k) is per[0][i] + per[1][j] +
    per[2][k]; the kernel sums them itself (a few hundred ints that stay in
    cache, where a level per vertex was a scattered read per face vertex)."""
    res = np.asarray(res, dtype=np.int64)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if light.directional:
        d = light.direction
        per = [np.arange(n) if d[a] > 0 else (n - 1 - np.arange(n) if d[a] < 0
                                              else np.zeros(n, np.int64))
               for a, n in enumerate(res)]
        per = [p.astype(np.int32) for p in per]
    else:
        l = (np.asarray(light.position, np.float64) - lo) / (hi - lo) * (res - 1)
        per = [np.ceil(np.abs(np.arange(n) - l[a])).astype(np.int32) for a, n in enumerate(res)]
    return per


class SweepLocal:
    """"sweep": transmittance propagated level by level away from the light,
    each vertex from four vertices of an earlier level and a short segment
    (cl/shadow_sweep.cl), sweep_span levels per launch, light after light
    (grid l at l L W H).  The levels and the order are each light's and the
    grid's, made once."""
    method = "sweep"

    def __init__(self, dev: Device, db: DeviceBlock, lights: DeviceLights,
                 defines: dict | None = None, spec=None, exchanged: bool = False):
        """As MarchLocal; shadow.skip_hidden does not apply (each vertex
        feeds the next levels' vertices, so all are computed)."""
        self.dev, self.db, self.lights = dev, db, lights
        span = self.span = int(spec.sweep_span)
        # A segment's samples at most sweep_step light steps apart (SWEEP_STEP,
        # a float literal; 1: the light's own step).
        defines = {**(defines or {}), "SWEEP_SPAN": int(span),
                   "SWEEP_STEP": f"{float(spec.sweep_step)!r}f"}
        # With the light marches in spans (a CPU device, kernels.span_defines),
        # SWEEP_LANES vertices per work item, their segments side by side
        # (cl/shadow_sweep.cl sweep_lanes; the same grid to the bit).
        name = "sweep_lanes" if "SPAN_DEPTH" in defines else "sweep_level"
        if name == "sweep_lanes":
            defines.setdefault("SWEEP_LANES", SWEEP_LANES)   # the launch and the kernel agree
        self.lanes = int(defines.get("SWEEP_LANES", 1))
        self.kernel = dev.kernel("shadow_sweep.cl", name, defines)
        self.local = dev.local_size(self.kernel, name, 1)
        self._tables = None

    def _order(self, grid_t):
        """Per light: (order, level axes, runs), for this grid (made once)."""
        res = tuple(int(r) for r in grid_t["res"].item()[:3])
        lo = [float(x) for x in grid_t["lo"].item()[:3]]
        hi = [float(x) for x in grid_t["hi"].item()[:3]]
        key = (res, tuple(lo), tuple(hi))
        if self._tables is None or self._tables[0] != key:
            per_light = []
            for light in self.lights.lights:
                per = sweep_level_axes(res, lo, hi, light)
                lev = sweep_levels(per)
                # Levels are small non-negative ints: as uint16 the stable
                # sort is numpy's radix sort (the same order; at 64^3 3.3
                # against 9-12 ms, the larger part of the tables' time).
                keys = lev.astype(np.uint16) if lev.max(initial=0) < 1 << 16 else lev
                order = np.argsort(keys, kind="stable").astype(np.int32)
                # SWEEP_SPAN consecutive levels per launch (cl/shadow_sweep.cl).
                counts = np.bincount(lev // self.span)
                starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
                runs = [(int(s), int(c), b * self.span)
                        for b, (s, c) in enumerate(zip(starts, counts)) if c > 0]
                axes = np.concatenate(per).astype(np.int32)
                per_light.append((self.dev.buffer(order), self.dev.buffer(axes),
                                  self._runs(runs)))
            self._tables = (key, per_light)
        return self._tables[1]

    def _runs(self, runs):
        """A light's launches: their runs on the device, one int4 (start,
        count, first, 0) each, read at the index in the launch's global
        offset (cl/shadow_sweep.cl SWEEP_RUN), and each one's vertex count."""
        table = np.zeros((max(1, len(runs)), 4), np.int32)
        if runs:
            table[:, :3] = runs
        return self.dev.buffer(table), [c for _, c, _ in runs]

    def _launch(self, grid, grid_t, light: int, order, level, runs) -> None:
        k, q, loc = self.kernel, self.dev.queue, self.local[0]
        n = int(np.prod(grid_t["res"].item()[:3]))
        table, counts = runs
        items = [-(-c // self.lanes) for c in counts]          # work items per launch
        sizes = [max(1, -(-i // loc)) * loc for i in items]     # whole work groups
        shift = max(sizes, default=1).bit_length()   # launch b at (b + 1) << shift
        k.set_args(*self.db.args, np.array(self.lights.array[light]), grid_t, order, level,
                   table, np.int32(shift), np.int32(light * n), grid)
        for b, size in enumerate(sizes):      # launch b's run: table[b]
            cl.enqueue_nd_range_kernel(q, k, (size,), (loc,), global_work_offset=((b + 1) << shift,))

    def warm(self, grid, grid_t) -> None:
        """Compile for the launch shape now (build): one launch of no vertex,
        on stand-in tables.  The tables themselves are the sweep's work, made
        in run (shadow.local): made here, they were booked as build, 25-45 %
        of the sweep's local phase left out of its time (a review's measure,
        32^3-96^3 grids), which the march has no part like."""
        none = self.dev.buffer(np.zeros(1, np.int32))
        self._launch(grid, grid_t, 0, none, none, self._runs([(0, 0, 0)]))
        self.dev.queue.finish()

    def run(self, grid, grid_t) -> None:
        for light, (order, level, runs) in enumerate(self._order(grid_t)):
            self._launch(grid, grid_t, light, order, level, runs)
        self.dev.queue.finish()


LOCAL_METHODS = {cls.method: cls for cls in (MarchLocal, SweepLocal)}
