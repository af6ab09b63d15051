"""Per-rank OpenCL work: local shadow volume and ray casting of one block.

Python orchestrates: it uploads a block once, keeps the buffers and kernels,
and launches cl/shadow_local.cl and cl/render.cl; every per-sample operation
runs in the kernels.  Nothing here talks MPI (see pipeline.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pyopencl as cl

from .device import Device
from .errors import DeviceError
from .scene import Camera, Scene

SHADING_CODES = {"none": 0, "shadow": 1, "exact": 2, "phong": 3}


@dataclass
class BlockData:
    """The vertices one rank holds, and the part of them it owns."""
    values: np.ndarray            # float32 (nz, ny, nx) of the held vertices
    off: tuple[int, int, int]     # global index of values[0, 0, 0] (x, y, z)
    own_lo: tuple[int, int, int]  # owned vertices, global, inclusive
    own_hi: tuple[int, int, int]
    dims: tuple[int, int, int]    # global vertex counts (x, y, z)
    origin: tuple[float, float, float]
    spacing: tuple[float, float, float]

    @property
    def held(self) -> tuple[int, int, int]:
        return tuple(self.values.shape[::-1])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        o, s = np.asarray(self.origin), np.asarray(self.spacing)
        return o + np.asarray(self.own_lo) * s, o + np.asarray(self.own_hi) * s

    def closed(self) -> tuple[int, int, int]:
        return tuple(int(self.own_hi[a] == self.dims[a] - 1) for a in range(3))


@dataclass(frozen=True)
class CameraFrame:
    eye: np.ndarray
    forward: np.ndarray
    right: np.ndarray
    up: np.ndarray
    tan_x: float
    tan_y: float
    width: int
    height: int


def camera_frame(cam: Camera) -> CameraFrame:
    """MODEL.md 3: forward, right = forward x up, true up = right x forward."""
    eye = np.asarray(cam.position, dtype=np.float64)
    f = np.asarray(cam.look_at, dtype=np.float64) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(cam.up, dtype=np.float64))
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    ty = math.tan(math.radians(cam.fov) / 2.0)
    return CameraFrame(eye, f, r, u, ty * cam.width / cam.height, ty, cam.width, cam.height)


def screen_rect(frame: CameraFrame, lo, hi) -> tuple[int, int, int, int]:
    """Pixels (x, y, w, h) whose rays can meet the box [lo, hi]: the bounding
    rectangle of its projected corners, one pixel of margin; the whole screen
    when a corner is at or behind the eye (the camera is in or beside it)."""
    W, H = frame.width, frame.height
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])], dtype=np.float64)
    rel = corners - frame.eye
    depth = rel @ frame.forward
    if np.any(depth <= 1e-9 * max(1.0, float(np.abs(rel).max()))):
        return 0, 0, W, H
    xn = (rel @ frame.right) / depth / frame.tan_x
    yn = (rel @ frame.up) / depth / frame.tan_y
    # Inverse of x_ndc = 2 (i + 0.5) / W - 1 and y_ndc = 1 - 2 (j + 0.5) / H.
    i = (xn + 1.0) * W / 2.0 - 0.5
    j = (1.0 - yn) * H / 2.0 - 0.5
    x0 = max(0, int(math.floor(i.min())) - 1)
    x1 = min(W, int(math.ceil(i.max())) + 2)
    y0 = max(0, int(math.floor(j.min())) - 1)
    y1 = min(H, int(math.ceil(j.max())) + 2)
    if x1 <= x0 or y1 <= y0:
        return 0, 0, 0, 0
    return x0, y0, x1 - x0, y1 - y0


MACRO = 8   # macrocell size in cells (cl/common.h MACRO)


def _macro_reduce(values: np.ndarray, fn) -> np.ndarray:
    """fn (np.fmin or np.fmax, NaN-ignoring) over each macrocell's vertices:
    macrocell m spans vertices m*MACRO .. min((m+1)*MACRO, n-1) on each axis,
    so neighbours share a vertex plane, as cells do."""
    out = values
    for axis in range(3):
        n = out.shape[axis]
        starts = np.arange(0, max(n - 1, 1), MACRO)
        red = fn.reduceat(out, starts, axis=axis)
        # Add the shared plane at the far end of each macrocell.
        far = np.minimum(starts + MACRO, n - 1)
        out = fn(red, np.take(out, far, axis=axis))
    return out


def occupancy(values: np.ndarray, points, tf_range) -> np.ndarray:
    """uint8 (mz, my, mx): 0 where the transfer function is transparent for
    every value in the macrocell (conservative: a piecewise-linear opacity is
    zero on a segment only if it is zero at both of its points).  NaN is
    transparent; +-Inf clamp to the range's ends (docs/model.md)."""
    v = values.astype(np.float32, copy=False)
    with np.errstate(invalid="ignore"):
        vmin, vmax = _macro_reduce(v, np.fmin), _macro_reduce(v, np.fmax)
    smin, smax = tf_range
    inv = 1.0 / (smax - smin) if smax > smin else 0.0
    with np.errstate(invalid="ignore"):
        umin = np.clip((vmin.astype(np.float64) - smin) * inv, 0.0, 1.0)
        umax = np.clip((vmax.astype(np.float64) - smin) * inv, 0.0, 1.0)
    pts = np.asarray(points, dtype=np.float64)
    u, a = pts[:, 0], pts[:, 4]
    occ = np.zeros(umin.shape, dtype=bool)
    occ |= (umin <= u[0]) & (a[0] > 0)                  # held below the first point
    occ |= (umax >= u[-1]) & (a[-1] > 0)                # held above the last point
    for i in range(len(u) - 1):
        if max(a[i], a[i + 1]) > 0:
            occ |= (umin <= u[i + 1]) & (umax >= u[i])
    occ &= ~np.isnan(vmin)                               # all-NaN: transparent
    return occ.astype(np.uint8)


def _or(buf, dummy):
    return dummy if buf is None else buf


def _i4(v) -> np.ndarray:
    a = np.zeros(4, dtype=np.int32)
    a[:3] = v
    return a.view(cl.cltypes.int4)[0]


def _f4(v) -> np.ndarray:
    a = np.zeros(4, dtype=np.float32)
    a[:3] = v
    return a.view(cl.cltypes.float4)[0]


class Renderer:
    """One rank's block on one device: buffers uploaded once, kernels kept."""

    def __init__(self, dev: Device, scene: Scene, block: BlockData,
                 tf_range: tuple[float, float], whole: BlockData | None = None,
                 skip_empty: bool = True):
        self.dev, self.scene, self.block = dev, scene, block
        self.shading = scene.render.shading
        tf = scene.transfer_function
        smin, smax = tf_range
        self.tf_smin = np.float32(smin)
        self.tf_inv = np.float32(1.0 / (smax - smin)) if smax > smin else np.float32(0.0)
        self.tf_pts = dev.buffer(np.asarray(tf.points, dtype=np.float32).ravel())
        self.tf_n = np.int32(len(tf.points))
        unit = tf.unit_distance if tf.unit_distance is not None else min(block.spacing)
        self.r_view = np.float32(scene.render.step / unit)
        self.r_light = np.float32(scene.light.step / unit)
        self.vol = dev.buffer(block.values.astype(np.float32, copy=False))
        self.vol_args = [self.vol, _i4(block.held), _i4(block.off), _i4(block.own_lo),
                         _i4(block.own_hi), _i4(block.closed()), _f4(block.origin),
                         _f4(1.0 / np.asarray(block.spacing))]
        lo, hi = block.bounds()
        self.lo, self.hi = lo, hi
        def macrocells(values):
            # skip_empty=False: one "occupied" macrocell, the plain march.
            occ = occupancy(values, tf.points, tf_range) if skip_empty else np.ones((1, 1, 1), np.uint8)
            return occ, dev.buffer(occ), _i4(occ.shape[::-1])
        occ, self.occ, self.mdim = macrocells(block.values)
        self.empty_fraction = 1.0 - float(occ.mean())
        self.dummy = dev.buffer(np.zeros(4, dtype=np.float32))
        # Kernels built once, up front (timed as the `build` phase).
        self.k_render = dev.kernel("render.cl", "render", {"SHADING": SHADING_CODES[self.shading]})
        self.k_shadow = dev.kernel("shadow_local.cl", "shadow_local") if self.shading == "shadow" else None
        self.whole = self.grad = None
        self.wocc, self.wmdim = self.occ, self.mdim
        if self.shading == "exact":
            w = whole if whole is not None else block
            if w.held != w.dims:
                raise DeviceError("exact shading needs the whole volume on every rank")
            self.whole = self.vol if w is block else dev.buffer(w.values.astype(np.float32, copy=False))
            self.whole_dim = _i4(w.dims)
            if w is not block:
                _, self.wocc, self.wmdim = macrocells(w.values)
        if self.shading == "phong":
            k = dev.kernel("render.cl", "vertex_gradient", {"SHADING": SHADING_CODES[self.shading]})
            n = int(np.prod(block.held))
            self.grad = dev.empty(16 * n)
            k(dev.queue, block.held, None, self.vol, _i4(block.held),
              _f4(block.spacing), self.grad)
            dev.queue.finish()
        res = scene.shadow.resolution
        self.sres = _i4(res)
        self.shadow_grid = dev.empty(4 * int(np.prod(res))) if self.shading == "shadow" else None
        self._out = None

    # -- paper 3.2.1 -------------------------------------------------------
    def shadow_local(self) -> None:
        """Fill this rank's shadow grid with the local transmittance."""
        s = self.scene
        self.k_shadow(self.dev.queue, tuple(int(r) for r in s.shadow.resolution), None,
                      *self.vol_args, self.tf_pts, self.tf_smin, self.tf_inv, self.tf_n,
                      _f4(s.light.position), np.float32(s.light.step), self.r_light,
                      self.sres, _f4(self.lo), _f4(self.hi), self.occ, self.mdim,
                      self.shadow_grid)
        self.dev.queue.finish()

    def read_shadow(self) -> np.ndarray:
        """The shadow grid as numpy (H, W, L), x fastest."""
        L, W, H = self.scene.shadow.resolution
        out = np.empty((H, W, L), dtype=np.float32)
        cl.enqueue_copy(self.dev.queue, out, self.shadow_grid)
        return out

    # -- paper 3.2.3 -------------------------------------------------------
    def global_kernel(self):
        """cl/shadow_global.cl for the scene's traversal (built once per device)."""
        traversal = 0 if self.scene.shadow.traversal == "all-domains" else 1
        return self.dev.kernel("shadow_global.cl", "shadow_global", {"TRAVERSAL": traversal})

    def shadow_global(self, ex, me: int, blocks, me_index, rank_of, planes) -> None:
        """Multiply in the other domains' exit-face transmittances (ex is the
        face exchange's ExchangeResult)."""
        s = self.scene
        k = self.global_kernel()
        nd = ex.bounds.shape[0]
        k(self.dev.queue, tuple(int(r) for r in s.shadow.resolution), None,
          self.shadow_grid, self.sres, _f4(self.lo), _f4(self.hi), _f4(s.light.position),
          np.int32(me), np.int32(nd),
          self.dev.buffer(ex.bounds.astype(np.float32).ravel()),
          self.dev.buffer(ex.face_off.astype(np.int32).ravel()),
          self.dev.buffer(ex.faces.astype(np.float32).ravel()),
          _i4(blocks), _i4(me_index), self.dev.buffer(rank_of.astype(np.int32)),
          self.dev.buffer(planes.astype(np.float32)))
        self.dev.queue.finish()

    # -- paper 3.3.1 -------------------------------------------------------
    def render(self, cam: Camera | None = None) -> tuple[tuple[int, int, int, int], np.ndarray]:
        """Ray-cast the owned block; returns its screen rectangle and the
        partial image there, float32 (h, w, 4) premultiplied RGBA."""
        s = self.scene
        frame = camera_frame(cam or s.camera)
        rect = screen_rect(frame, self.lo, self.hi)
        x, y, w, h = rect
        img = np.zeros((h, w, 4), dtype=np.float32)
        if w == 0 or h == 0:
            return rect, img
        if self._out is None or self._out[1] < img.nbytes:    # reused across frames
            self._out = (self.dev.empty(img.nbytes), img.nbytes)
        out = self._out[0]
        ph = s.phong
        args = [*self.vol_args, self.tf_pts, self.tf_smin, self.tf_inv, self.tf_n,
                _f4(frame.eye), _f4(frame.forward), _f4(frame.right), _f4(frame.up),
                np.float32(frame.tan_x), np.float32(frame.tan_y),
                np.int32(frame.width), np.int32(frame.height),
                np.int32(x), np.int32(y), np.int32(w), np.int32(h),
                np.float32(s.render.step), self.r_view, np.float32(s.render.ambient),
                _or(self.shadow_grid, self.dummy), self.sres, _f4(self.lo), _f4(self.hi),
                _f4(s.light.position), np.float32(s.light.step), self.r_light,
                _or(self.whole, self.dummy),
                self.whole_dim if self.whole is not None else _i4((1, 1, 1)),
                self.occ, self.mdim, self.wocc, self.wmdim,
                _or(self.grad, self.dummy), np.float32(ph.diffuse), np.float32(ph.specular),
                np.float32(ph.shininess), out]
        self.k_render(self.dev.queue, (w, h), None, *args)
        cl.enqueue_copy(self.dev.queue, img, out)
        self.dev.queue.finish()
        return rect, img
