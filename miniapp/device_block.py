"""A block on the device: its vertices, its macrocells and the transfer
function, uploaded once and read by every phase (shadow local, render).

Empty-space skipping (cl/common.h skip_empty): the held vertices are cut into
macrocells of MACRO cells a side; a macrocell that the transfer function makes
transparent for every value in it is jumped over by view and light rays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyopencl as cl

from .decomposition import Block
from .device import Device
from .kernels import i4, lights_array, tf_struct, volume_struct

MACRO = 8   # macrocell size in cells (cl/common.h MACRO)
SUPER = 4   # macrocells a side of a super-macrocell (cl/common.h SUPER)
OCC_SUPER, OCC_BOX = 1, 2   # mdim.w: what follows the macrocells (cl/common.h skip_t)


def super_occupancy(occ: np.ndarray) -> np.ndarray:
    """uint8 (sz, sy, sx): 1 where any macrocell of the SUPER^3 block is
    occupied (the coarse level of the skipping, cl/common.h skip_sample)."""
    pad = [(0, -n % SUPER) for n in occ.shape]
    o = np.pad(occ, pad)
    sz, sy, sx = (n // SUPER for n in o.shape)
    return o.reshape(sz, SUPER, sy, SUPER, sx, SUPER).max(axis=(1, 3, 5)).astype(np.uint8)


def occupied_box(occ: np.ndarray) -> np.ndarray:
    """int32 (6,): the first and the last occupied macrocell per axis (x, y,
    z; cl/common.h occupied_run), the bounding box of the occupied ones; (1,
    1, 1, 0, 0, 0) if none is."""
    nz = np.nonzero(occ)                      # (z, y, x) indices
    if not len(nz[0]):
        return np.array([1, 1, 1, 0, 0, 0], dtype=np.int32)
    first = [int(nz[a].min()) for a in (2, 1, 0)]
    last = [int(nz[a].max()) for a in (2, 1, 0)]
    return np.array(first + last, dtype=np.int32)


def skip_levels(occ: np.ndarray, box: np.ndarray) -> np.ndarray:
    """The bytes of the skipping buffer (cl/common.h skip_t): the
    macrocells, their super-macrocells, then, at the next multiple of 4
    bytes, the occupied box (occupied_box(occ))."""
    levels = np.concatenate([occ.ravel(), super_occupancy(occ).ravel()]).astype(np.uint8)
    pad = np.zeros(-len(levels) % 4, dtype=np.uint8)
    return np.concatenate([levels, pad, box.astype(np.int32).view(np.uint8)])


def fold_ranges(values: np.ndarray, axis: int, first: np.ndarray, last: np.ndarray, *fns):
    """Each fn of `fns` (np.fmin, np.fmax: NaN-ignoring) along `axis` over
    the index ranges first[c] .. last[c] (inclusive, possibly overlapping),
    one output slice per c, one array per fn: strided takes folded together
    in place (5x faster than ufunc.reduceat across the slow axes), each
    take shared by the fns."""
    taken = np.take(values, first, axis=axis)
    accs = [taken] + [taken.copy() for _ in fns[1:]]
    for j in range(1, int((last - first).max()) + 1):
        t = np.take(values, np.minimum(first + j, last), axis=axis)
        for fn, acc in zip(fns, accs):
            fn(acc, t, out=acc)
    return accs


def _macro_reduce(values: np.ndarray, fn) -> np.ndarray:
    """fn over each macrocell's vertices: macrocell m spans vertices m*MACRO
    .. min((m+1)*MACRO, n-1) on each axis, so neighbours share a vertex
    plane, as cells do."""
    out = values
    for axis in range(3):
        n = out.shape[axis]
        first = np.arange(max(1, -(-(n - 1) // MACRO))) * MACRO
        out, = fold_ranges(out, axis, first, np.minimum(first + MACRO, n - 1), fn)
    return out


def occupancy(values: np.ndarray, opacity, tf_range) -> np.ndarray:
    """uint8 (mz, my, mx): 0 where the opacity the kernels evaluate
    (`opacity`: opacity_points') is 0 for every sample in the macrocell
    (conservative, opaque_between).  NaN is transparent; +-Inf clamp to the
    range's ends (docs/model.md).  The host
    form, from the values in numpy; DeviceBlock.upload takes the ranges
    from the device (macrocell_ranges), the same numbers."""
    v = values.astype(np.float32, copy=False)
    with np.errstate(invalid="ignore"):
        vmin, vmax = _macro_reduce(v, np.fmin), _macro_reduce(v, np.fmax)
    return opaque_between(vmin, vmax, opacity, tf_range).astype(np.uint8)


def macrocell_shape(held) -> tuple[int, int, int]:
    """Macrocells per axis (x, y, z) over `held` vertices (_macro_reduce's)."""
    return tuple(max(1, -(-(int(n) - 1) // MACRO)) for n in held)


def macrocell_ranges(dev: Device, vol: cl.Buffer, held) -> np.ndarray:
    """float32 (mz, my, mx, 2): each macrocell's (least, greatest) value,
    NaN ignored, computed on the device from the uploaded values
    (cl/macrocells.cl): the numbers of _macro_reduce with np.fmin and
    np.fmax (tests/test_device_block.py), 4-5x faster than numpy here and
    on every core."""
    m = macrocell_shape(held)
    out = dev.empty(8 * int(np.prod(m)))
    k = dev.kernel("macrocells.cl", "macrocell_range")
    dev.launch(k, m, dev.local_size(k, "macrocell_range", 3), vol, i4(held), i4(m), out)
    host = np.empty((m[2], m[1], m[0], 2), np.float32)
    cl.enqueue_copy(dev.queue, host, out)
    dev.queue.finish()
    return host


def _transparent(block: Block, ranges: np.ndarray, opacity, tf_range) -> bool:
    """Does the transfer function give opacity 0 to every owned value?  From
    the macrocell ranges when they decide it (the held values include the
    owned ones: all clear there, clear here; no ghost layer: the same
    values), else from the owned values themselves."""
    with np.errstate(invalid="ignore"):
        lo = np.fmin.reduce(ranges[..., 0], axis=None)
        hi = np.fmax.reduce(ranges[..., 1], axis=None)
        if not opaque_between(lo, hi, opacity, tf_range):
            return True
        if tuple(block.ghost_lo) == tuple(block.lo) and tuple(block.ghost_hi) == tuple(block.hi):
            return False
        own = block.owned_values()
        return not opaque_between(np.fmin.reduce(own, axis=None), np.fmax.reduce(own, axis=None),
                                  opacity, tf_range)


# The kernels sample in float32 (cl/common.h sample_volume, tf_lookup,
# tf_table_at), the host tests below in float64: a sample's value may stray
# from its cell's vertex range by the rounding of the trilinear lerps, and
# its u by that of the float32 range.  A test that called a macrocell
# transparent where a kernel's sample sees opacity would let skipping change
# the image, so u_bounds widens each range by a bound of these errors: with
# EPS32 float32's unit roundoff, M the largest |vertex|, about 15 EPS32 M
# for the three lerps (each rounds b - a, the product and the sum), 3 EPS32
# |u| + EPS32 |smin| / (smax - smin) for u = (s - smin) / srange with float32
# smin and srange (cl/common.h tf_u: rounded as the division), and EPS32 of u
# for the table's x = u (n - 1).  As M /
# (smax - smin) <= |u| + |smin| / (smax - smin), one bound covers them all,
# U_ULPS EPS32 (|u| + |smin| / (smax - smin) + 1), with about twice the room.
EPS32 = 2.0 ** -24
U_ULPS = 40.0


def opacity_points(points, table: int | None = None) -> np.ndarray:
    """float64 (n, 2): (u, a) of the opacity the kernels evaluate, as
    piecewise-linear points with end values held (MODEL.md 2), for the
    host's opacity tests (opaque_between).  The scene's points with u as
    the kernels hold it (float32); with transfer_function.table = n, the
    table's entries at u = i / (n - 1) (tf_table), which the kernels
    interpolate linearly: a value between two entries has opacity where
    either has, so below the function's transparent start the table may
    give a little (it is zero only where both entries are)."""
    pts = np.asarray(points, dtype=np.float64)
    if table:
        u = np.linspace(0.0, 1.0, int(table))
        return np.column_stack([u, tf_lookup(pts, u)[:, 3]])
    return np.column_stack([pts[:, 0].astype(np.float32).astype(np.float64), pts[:, 4]])


def u_bounds(vmin, vmax, tf_range) -> tuple[np.ndarray, np.ndarray]:
    """float64 (umin, umax): bounds of the u (MODEL.md 2) that the kernels
    compute in float32 for a sample between vertices of values in [vmin,
    vmax], elementwise: the exact u of the range widened by the rounding
    bounds above (EPS32), clipped to [0, 1].  A range with an infinite end
    may reach either end of u."""
    smin, smax = tf_range
    inv = 1.0 / (smax - smin) if smax > smin else 0.0
    with np.errstate(invalid="ignore", over="ignore"):
        lo, hi = np.asarray(vmin, np.float64), np.asarray(vmax, np.float64)
        lo, hi = (lo - smin) * inv, (hi - smin) * inv
        du = U_ULPS * EPS32 * (abs(smin) * inv + np.maximum(np.abs(lo), np.abs(hi)) + 1.0)
        # inf - inf (an infinite vertex): either end
        umin = np.nan_to_num(np.clip(lo - du, 0.0, 1.0), nan=0.0)
        umax = np.nan_to_num(np.clip(hi + du, 0.0, 1.0), nan=1.0)
    return umin, umax


def opaque_between(vmin, vmax, opacity, tf_range) -> np.ndarray:
    """bool: may the kernels give opacity > 0 to a sample between vertices
    of values in [vmin, vmax] (elementwise)?  `opacity` is opacity_points'
    (u, a).  Conservative: a piecewise-linear opacity is zero on a segment
    only if it is zero at both of its points, and the u are u_bounds',
    widened by the kernels' float32 rounding.  A NaN vmin (no finite value)
    is transparent."""
    umin, umax = u_bounds(vmin, vmax, tf_range)
    u, a = opacity[:, 0], opacity[:, 1]
    occ = np.zeros(umin.shape, dtype=bool)
    occ |= (umin <= u[0]) & (a[0] > 0)                  # held below the first point
    occ |= (umax >= u[-1]) & (a[-1] > 0)                # held above the last point
    for i in np.flatnonzero(np.maximum(a[:-1], a[1:]) > 0):
        occ |= (umin <= u[i + 1]) & (umax >= u[i])
    occ &= ~np.isnan(np.asarray(vmin))                   # all-NaN: transparent
    return occ


def tf_lookup(points, u: np.ndarray) -> np.ndarray:
    """The transfer function (MODEL.md 2) at u in [0, 1], float64 (n, 4):
    piecewise linear, end values held, the later point at a repeated u
    (cl/common.h tf_lookup)."""
    pts = np.asarray(points, dtype=np.float64)
    uu = np.asarray(u, dtype=np.float64)
    k = np.searchsorted(pts[:, 0], uu, side="right") - 1      # last point with u_k <= u
    out = np.empty((uu.size, 4))
    below, last = k < 0, k >= len(pts) - 1
    out[below] = pts[0, 1:]
    out[last] = pts[-1, 1:]
    mid = ~below & ~last
    km = k[mid]
    u0, u1 = pts[km, 0], pts[km + 1, 0]
    t = ((uu[mid] - u0) / (u1 - u0))[:, None]
    out[mid] = pts[km, 1:] + t * (pts[km + 1, 1:] - pts[km, 1:])
    return out


def tf_table(points, n: int, r_view: float | None = None) -> np.ndarray:
    """transfer_function.table: n float4 entries (r, g, b, w) at u = i / (n
    - 1), flattened float32 (cl/common.h TF_TABLE).  w is tau1 = -log1p(-a),
    the optical depth per unit distance (inf at a = 1), for the light rays;
    with `r_view` (render.step / unit_distance) it is the opacity of one view
    step, a' = 1 - (1 - a)^r_view (MODEL.md 2), for the view table."""
    c = tf_lookup(points, np.linspace(0.0, 1.0, n))
    a = np.clip(c[:, 3], 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        tau1 = np.where(a >= 1.0, np.inf, -np.log1p(-a))
        w = tau1 if r_view is None else np.where(a >= 1.0, 1.0, -np.expm1(-r_view * tau1))
    return np.column_stack([c[:, :3], w]).astype(np.float32).ravel()


@dataclass
class DeviceBlock:
    """The kernels' common arguments for one block: `args` is
    (vol, volume_t, tf points, tf_t, occ, mdim), the head of every kernel's
    argument list that reads the volume."""
    block: Block
    vol: cl.Buffer
    volume: np.ndarray            # volume_t
    tf_points: cl.Buffer
    tf: np.ndarray                # tf_t
    occ: cl.Buffer | None         # None: no skipping (render.skip_empty = false)
    mdim: np.ndarray              # macrocells per axis, int4
    empty_fraction: float         # macrocells skipped, for the run record
    unit_distance: float          # MODEL.md 2: transfer_function.unit_distance or min(spacing)
    # render.skip_empty and the transfer function gives opacity 0 to every
    # value of the owned vertices: the block renders nothing, sends no tile
    # and its local transmittance is 1 everywhere (no work for transparent
    # space; the images are the same to the bit).
    transparent: bool = False
    # the opacity the kernels evaluate (opacity_points) and the resolved
    # range, for host-side opacity tests (opaque_between)
    opacity: np.ndarray = field(default_factory=lambda: np.zeros((1, 2)))
    tf_range: tuple = (0.0, 1.0)
    ranges: np.ndarray | None = None   # macrocell_ranges, kept for a new transfer function

    @classmethod
    def upload(cls, dev: Device, block: Block, tf, tf_range, skip_empty: bool = True,
               tf_points: cl.Buffer | None = None, vol: cl.Buffer | None = None,
               ranges: np.ndarray | None = None) -> "DeviceBlock":
        """`tf` is the scene's TransferFunction; `tf_range` its resolved range
        (auto ranges come from the data).  skip_empty=False passes no
        macrocell table (a null `occ`: the kernels' plain march, no skip
        checks at all).  `vol`: the block's values
        already on the device, and `ranges` their macrocell ranges (a new
        transfer function for the same values: neither is made again).
        The values are aliased, not copied, on a CPU (Device.buffer)."""
        vol = vol if vol is not None else dev.buffer(block.values, alias=True)
        if skip_empty and ranges is None:
            ranges = macrocell_ranges(dev, vol, block.held)
        n_table = tf.table
        opacity = opacity_points(tf.points, n_table)
        occ = None
        if skip_empty:
            with np.errstate(invalid="ignore"):
                occ = opaque_between(ranges[..., 0], ranges[..., 1], opacity,
                                     tf_range).astype(np.uint8)
        host = (tf_table(tf.points, n_table) if n_table
                else np.asarray(tf.points, dtype=np.float32).ravel())
        pts = tf_points or dev.constant(host, f"transfer_function.table = {n_table} (the depth table)"
                                        if n_table else f"{len(tf.points)} transfer-function points")
        unit = tf.unit_distance if tf.unit_distance is not None else min(block.spacing)
        transparent = skip_empty and _transparent(block, ranges, opacity, tf_range)
        # The macrocells, their super-macrocells and the occupied box in one
        # buffer (skip_levels); mdim.w says what follows the macrocells, the
        # box only where it is smaller than the block's macrocells (else
        # cutting rays to it would cost a clip per ray and cut nothing).
        levels, mdim, empty = None, i4((1, 1, 1)), 0.0
        if occ is not None:
            box, whole = occupied_box(occ), np.array(occ.shape[::-1]) - 1
            levels = dev.buffer(skip_levels(occ, box))
            mdim = i4(occ.shape[::-1])
            cuts = bool((box[:3] > 0).any() or (box[3:] < whole).any())
            mdim["w"] = OCC_SUPER | (OCC_BOX if cuts else 0)
            empty = 1.0 - float(occ.mean())
        tf_t = tf_struct(n_table or len(tf.points), tf_range, host if n_table else None)
        return cls(block, vol, _volume_t(block), pts, tf_t, levels, mdim, empty, unit, transparent,
                   opacity, tuple(tf_range), ranges)

    @property
    def args(self) -> list:
        return [self.vol, self.volume, self.tf_points, self.tf, self.occ, self.mdim]



    def ratio(self, step: float) -> np.float32:
        """step / unit_distance, the exponent of the opacity correction (MODEL.md 2)."""
        return np.float32(step / self.unit_distance)


@dataclass
class DeviceLights:
    """The scene's lights as light_t[] in a __constant buffer (MODEL.md 4):
    `args` is (lights, nlights), as every kernel that reads them takes them."""
    buffer: cl.Buffer
    array: np.ndarray
    lights: tuple                 # the scene's Lights, in the same order

    @classmethod
    def upload(cls, dev: Device, lights, db: DeviceBlock) -> "DeviceLights":
        if not lights:     # the kernels read light 0 unconditionally (render_lanes)
            raise ValueError("a scene has at least one light (MODEL.md 4)")
        arr = lights_array(lights, db.unit_distance, db.block.volume_bounds(), db.block.spacing)
        return cls(dev.constant(arr, f"{len(lights)} lights"), arr, tuple(lights))

    @property
    def count(self) -> int:
        return len(self.array)

    @property
    def args(self) -> list:
        return [self.buffer, np.int32(self.count)]


def _volume_t(b: Block) -> np.ndarray:
    return volume_struct(b.held, b.ghost_lo, b.lo, b.hi, b.closed(), b.origin, b.spacing)
