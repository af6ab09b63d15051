"""Independent float64 numpy reference of the rendering model (MODEL.md).

Written from ``shared/MODEL.md`` alone, not from any kernel, so that the test
suite can hold the OpenCL kernels against it.  Everything is float64 and
vectorised; rays and light rays are processed in chunks to bound memory.
Clarity first, then speed.

Conventions (MODEL.md sections 1-3):

* A volume array has numpy shape ``(nz, ny, nx)``; ``origin`` and ``spacing``
  are ``(x, y, z)``; world bounds are ``[origin, origin + (n - 1) * spacing]``,
  closed (a point on the bounds is inside).
* Points are ``(..., 3)`` arrays of world ``(x, y, z)``.
* Images are ``(height, width, 4)`` premultiplied linear RGBA, row 0 at the top.

Choices made where MODEL.md is silent (each is also noted where it is used):

* The sample set of a ray is decided literally: a candidate ``t_k = k * step``
  is taken iff the float64 point ``origin + t_k * dir`` passes the closed bounds
  test.  A slab intersection only proposes candidates (with one step of margin
  on each side), it never decides.
* NaN rule: a vertex "has non-zero weight" iff the product of its three
  per-axis trilinear weights is > 0 in float64.  A NaN with zero weight does
  not enter the sum at all.  A transparent sample has ``a' = 0`` (its colour
  is irrelevant).  The same holds for light samples.
* ``transfer_function.range = None`` (auto) is the min and max of the
  volume's finite values (docs/model.md; +-Inf and NaN are left out).  A degenerate range (``smax == smin``, a constant field) maps
  ``s <= smin`` to ``u = 0`` and ``s > smin`` to ``u = 1``.
* Phong: no clamping of the shaded colour (the spec has none, so specular can
  push a channel above 1 before premultiplying).  A zero or non-finite
  interpolated gradient gives ``tf_colour * ambient``.  If ``l + v`` is the
  zero vector the specular term is 0; a sample exactly at the light has
  ``l = 0`` (no diffuse), one exactly at the camera has ``v = 0``.  The
  gradient is interpolated with the same NaN rule as the value (a NaN vertex
  gradient with non-zero weight makes the gradient NaN -> ambient).
* Light samples use ``ds = light_step`` in the opacity correction; view
  samples use ``ds = render.step``.
* ``interp_grid`` clamps points to the grid's box.
* Multi-box shadow (``shadow_boxes``): a sample belongs to the box that owns
  it under section 3's rule ``t_in <= t_k < t_out``: the box that contains it
  (closed), unless it lies on a face through which the ray leaves that box.
  A sample on the global exit face, owned by no box under that rule, goes to
  a box that contains it.  Each box's grid holds the *exact global* T at its
  own vertices: this is the ideal that the distributed local/face-exchange/
  global algorithm (section 6) approximates; the distributed result differs
  from it only by interpolating on exit faces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "camera_rays", "scalar_to_u", "tf_lookup", "corrected_opacity", "RefTF",
    "resolve_tf", "Field", "transmittance", "shadow_grid", "interp_grid",
    "render", "metrics", "make_scene",
]

# Budget of elements (samples) per vectorised chunk.
_CHUNK = 1 << 19


# ---------------------------------------------------------------------------
# Section 3: camera


def _normalise(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def camera_rays(cam):
    """``(origin (3,), dirs (h, w, 3))``: the ray of pixel (i, j) is ``dirs[j, i]``.

    Column i from the left, row j from the top (MODEL.md section 3).
    """
    pos = np.asarray(cam.position, dtype=np.float64)
    look = np.asarray(cam.look_at, dtype=np.float64)
    up = np.asarray(cam.up, dtype=np.float64)
    w, h = int(cam.width), int(cam.height)
    forward = _normalise(look - pos)
    right = _normalise(np.cross(forward, up))
    true_up = np.cross(right, forward)
    tan_half = math.tan(math.radians(float(cam.fov)) / 2.0)
    i = np.arange(w, dtype=np.float64)
    j = np.arange(h, dtype=np.float64)
    x_ndc = (2.0 * (i + 0.5) / w - 1.0) * tan_half * w / h          # (w,)
    y_ndc = (1.0 - 2.0 * (j + 0.5) / h) * tan_half                  # (h,)
    d = (forward[None, None, :]
         + x_ndc[None, :, None] * right[None, None, :]
         + y_ndc[:, None, None] * true_up[None, None, :])
    return pos.copy(), _normalise(d)


# ---------------------------------------------------------------------------
# Section 2: transfer function


def scalar_to_u(s, srange):
    """``u = clamp((s - smin) / (smax - smin), 0, 1)``; NaN stays NaN."""
    s = np.asarray(s, dtype=np.float64)
    smin, smax = float(srange[0]), float(srange[1])
    if smax > smin:
        u = (s - smin) / (smax - smin)
        return np.where(np.isnan(u), np.nan, np.clip(u, 0.0, 1.0))
    # Degenerate range (constant field with range "auto"): a step at smin.
    return np.where(np.isnan(s), np.nan, np.where(s > smin, 1.0, 0.0))


def tf_lookup(u, points):
    """Piecewise-linear ``(rgb (..., 3), a (...))`` at ``u``.

    ``points`` is a sequence of ``(u, r, g, b, a)`` with non-decreasing u.
    Below the first and above the last point the end values hold; a repeated
    u is a jump, and at that u the later point applies.  NaN u gives NaN.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 5)
    pu, pv = P[:, 0], P[:, 1:]
    u = np.asarray(u, dtype=np.float64)
    flat = u.reshape(-1)
    n = len(pu)
    # j = number of points with pu <= u: the first point strictly above u.
    j = np.searchsorted(pu, flat, side="right")
    out = np.empty((flat.size, 4))
    low = j == 0                      # u below the first point
    high = j == n                     # u at/above the last point (the later of repeats)
    mid = ~(low | high)
    out[low] = pv[0]
    out[high] = pv[-1]
    jm = j[mid]
    u0, u1 = pu[jm - 1], pu[jm]       # u0 <= u < u1, so u1 > u0: no 0/0
    f = (flat[mid] - u0) / (u1 - u0)
    out[mid] = pv[jm - 1] + f[:, None] * (pv[jm] - pv[jm - 1])
    out[np.isnan(flat)] = np.nan
    out = out.reshape(u.shape + (4,))
    return out[..., :3], out[..., 3]


def corrected_opacity(a, ds, unit_distance):
    """``a' = 1 - (1 - a) ** (ds / unit_distance)`` in float64 (a == 1 -> 1)."""
    a = np.asarray(a, dtype=np.float64)
    r = float(ds) / float(unit_distance)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 1.0 - np.power(1.0 - a, r)
    return np.where(a >= 1.0, 1.0, out) if r > 0 else np.zeros_like(a)


@dataclass(frozen=True)
class RefTF:
    """A transfer function with its range and unit distance resolved."""
    points: tuple
    range: tuple[float, float]
    unit_distance: float

    def classify(self, values, ds):
        """``(rgb (..., 3), a' (...))`` for scalar values and a step of ``ds``.

        A NaN value (outside, or a NaN vertex with non-zero weight) is
        transparent: ``a' = 0`` and ``rgb = 0``.
        """
        values = np.asarray(values, dtype=np.float64)
        rgb, a = tf_lookup(scalar_to_u(values, self.range), self.points)
        ap = corrected_opacity(np.nan_to_num(a, nan=0.0), ds, self.unit_distance)
        bad = np.isnan(values)
        ap = np.where(bad, 0.0, ap)
        rgb = np.where(bad[..., None], 0.0, rgb)
        return rgb, ap


def finite_range(data) -> tuple[float, float]:
    """The "auto" range: min and max of the finite values (docs/model.md);
    (inf, -inf) where none is.  nanmin / nanmax took +-Inf in: one +Inf
    vertex made the range (smin, inf) and the model's image blank."""
    v = np.asarray(data, dtype=np.float64)
    v = v[np.isfinite(v)]
    return (float(v.min()), float(v.max())) if v.size else (math.inf, -math.inf)


def resolve_tf(tf, field: "Field | None" = None) -> RefTF:
    """A RefTF from a scene TransferFunction (range None = auto from the field)."""
    if isinstance(tf, RefTF):
        return tf
    rng = tf.range
    if rng is None:
        if field is None:
            raise ValueError("range 'auto' needs the field")
        rng = finite_range(field.data)
    ud = tf.unit_distance
    if ud is None:
        if field is None:
            raise ValueError("default unit_distance needs the field's spacing")
        ud = float(np.min(field.spacing))
    return RefTF(tuple(tuple(map(float, p)) for p in tf.points),
                 (float(rng[0]), float(rng[1])), float(ud))


# ---------------------------------------------------------------------------
# Section 1: the volume


_CORNERS = [(dx, dy, dz) for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)]


class Field:
    """A vertex-centred scalar field: ``data`` of numpy shape (nz, ny, nx)."""

    def __init__(self, volume, origin=(0.0, 0.0, 0.0), spacing=(1.0, 1.0, 1.0)):
        self.data = np.asarray(volume, dtype=np.float64)
        if self.data.ndim != 3 or min(self.data.shape) < 2:
            raise ValueError(f"volume must be 3-D with >= 2 vertices per axis, got {self.data.shape}")
        self.origin = np.asarray(origin, dtype=np.float64).reshape(3)
        self.spacing = np.asarray(spacing, dtype=np.float64).reshape(3)
        nz, ny, nx = self.data.shape
        self.n = np.array([nx, ny, nz])                       # (x, y, z)
        self.lo = self.origin.copy()
        self.hi = self.origin + (self.n - 1) * self.spacing
        self._flat = self.data.reshape(-1)
        self._grad = None

    # -- geometry --------------------------------------------------------
    def inside(self, points):
        """Closed bounds test: a point on the bounds is inside."""
        p = np.asarray(points, dtype=np.float64)
        return np.all((p >= self.lo) & (p <= self.hi), axis=-1)

    def _cells(self, points):
        """Per-axis lower vertex index (..., 3) and fraction (..., 3)."""
        p = np.asarray(points, dtype=np.float64)
        g = (p - self.origin) / self.spacing
        g = np.clip(np.nan_to_num(g, nan=0.0), 0.0, self.n - 1)
        i0 = np.clip(np.floor(g).astype(np.int64), 0, self.n - 2)
        f = g - i0
        return i0, f

    def _interp(self, flat_arrays, points):
        """Trilinear interpolation of one or more flat vertex arrays.

        Only vertices with non-zero weight enter the sum; a NaN there makes
        the result NaN (MODEL.md section 5's rule); +-Inf propagate, and +Inf
        with -Inf in one sum gives NaN (docs/model.md).
        """
        i0, f = self._cells(points)
        nx, ny = int(self.n[0]), int(self.n[1])
        outs = [np.zeros(i0.shape[:-1]) for _ in flat_arrays]
        corners = [[] for _ in flat_arrays]
        nanhit = np.zeros(i0.shape[:-1], dtype=bool)
        for dx, dy, dz in _CORNERS:
            wx = f[..., 0] if dx else 1.0 - f[..., 0]
            wy = f[..., 1] if dy else 1.0 - f[..., 1]
            wz = f[..., 2] if dz else 1.0 - f[..., 2]
            w = wx * wy * wz
            nzw = w > 0.0
            idx = ((i0[..., 2] + dz) * ny + (i0[..., 1] + dy)) * nx + (i0[..., 0] + dx)
            for k, arr in enumerate(flat_arrays):
                v = arr[idx]
                corners[k].append(v)
                nanhit |= nzw & np.isnan(v)
                # Zero weights never enter (0 * Inf would be NaN); with non-zero
                # weights Inf stays Inf and +Inf + -Inf is NaN, hence transparent
                # (docs/model.md).
                with np.errstate(invalid="ignore"):
                    outs[k] += np.where(nzw, w * np.where(np.isnan(v), 0.0, v), 0.0)
        # Finite corners: the same trilinear function by lerps, a + f (b - a),
        # which is exact where the corners are equal (the weights' sum is 1
        # only to rounding: a constant label of 10 came out 10 - 2e-15, below
        # a transfer-function jump at its value, MODEL.md 2).
        fx, fy, fz = f[..., 0], f[..., 1], f[..., 2]
        with np.errstate(invalid="ignore", over="ignore"):
            for k, c in enumerate(corners):
                lerp = lambda a, b, t: a + t * (b - a)
                x = [lerp(c[2 * j], c[2 * j + 1], fx) for j in range(4)]
                y = [lerp(x[0], x[1], fy), lerp(x[2], x[3], fy)]
                finite = np.all(np.isfinite(np.stack(c)), axis=0)
                outs[k] = np.where(finite, lerp(y[0], y[1], fz), outs[k])
        for o in outs:
            o[nanhit] = np.nan
        return outs

    # -- values ----------------------------------------------------------
    def value(self, points):
        """``(values, inside)``.

        ``values`` is the trilinear value, NaN where the point is outside the
        bounds or where a NaN vertex has non-zero weight (a transparent
        sample).  So a sample is transparent iff ``inside & isnan(values)``.
        """
        p = np.asarray(points, dtype=np.float64)
        inside = self.inside(p)
        (v,) = self._interp([self._flat], p)
        return np.where(inside, v, np.nan), inside

    def sample(self, points):
        """``(values, inside, transparent)`` with the NaN rule made explicit."""
        v, inside = self.value(points)
        return v, inside, inside & np.isnan(v)

    def vertex_gradient(self):
        """(nz, ny, nx, 3) gradient (gx, gy, gz) at the vertices: numpy.gradient
        with the spacing (central inside, one-sided first order at the bounds)."""
        if self._grad is None:
            sx, sy, sz = (float(s) for s in self.spacing)
            gz, gy, gx = np.gradient(self.data, sz, sy, sx)   # axis order z, y, x
            self._grad = np.stack([gx, gy, gz], axis=-1)
        return self._grad

    def gradient(self, points):
        """Trilinearly interpolated vertex gradient (..., 3); NaN where the NaN
        rule applies to any component (or outside the bounds)."""
        p = np.asarray(points, dtype=np.float64)
        G = self.vertex_gradient()
        comps = self._interp([G[..., c].reshape(-1) for c in range(3)], p)
        g = np.stack(comps, axis=-1)
        g[~self.inside(p)] = np.nan
        return g


# ---------------------------------------------------------------------------
# Ray / box helpers


def _slab(o, d, lo, hi):
    """Parametric interval [t_in, t_out] of the lines o + t d with the closed
    box [lo, hi] (a proposal only: callers decide inside-ness literally)."""
    o = np.broadcast_to(np.asarray(o, dtype=np.float64), np.shape(d))
    d = np.asarray(d, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / d
        t2 = (hi - o) / d
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    zero = d == 0.0
    in_axis = (o >= lo) & (o <= hi)
    tmin = np.where(zero, np.where(in_axis, -np.inf, np.inf), tmin)
    tmax = np.where(zero, np.where(in_axis, np.inf, -np.inf), tmax)
    return tmin.max(axis=-1), tmax.min(axis=-1)


def _candidate_k(o, d, lo, hi, step, tmax_cap):
    """Per-ray candidate index range [kmin, kmax] (kmax < kmin: none) for
    samples t_k = k * step, k >= 0, t_k <= tmax_cap, with one step of margin."""
    t_in, t_out = _slab(o, d, lo, hi)
    t_in = np.maximum(t_in, 0.0)
    t_out = np.minimum(t_out, tmax_cap)
    ok = np.isfinite(t_in) & np.isfinite(t_out) & (t_out + step >= t_in)
    t_in = np.where(ok, t_in, 0.0)
    t_out = np.where(ok, t_out, -2.0 * step)
    kmin = np.maximum(np.ceil(t_in / step) - 1.0, 0.0).astype(np.int64)
    kmax = (np.floor(t_out / step) + 1.0).astype(np.int64)
    kmax = np.where(ok, kmax, kmin - 1)
    return kmin, kmax


def _far_distance(p, lo, hi):
    """Distance from point(s) p to the farthest corner of [lo, hi] (bounds t)."""
    p = np.asarray(p, dtype=np.float64)
    far = np.maximum(np.abs(p - lo), np.abs(p - hi))
    return np.linalg.norm(far, axis=-1)


# ---------------------------------------------------------------------------
# Section 4: light attenuation


def transmittance(field: Field, tf, light_pos, light_step, points):
    """Exact ``T(x)`` (...,) at ``points`` (..., 3) for a point light: MODEL.md 4.

    Light samples at ``s_k = k * light_step`` from the light toward x, every
    k >= 0 with ``s_k < |x - light|`` whose point ``light + s_k * dir`` lies
    inside the volume bounds; ``T = prod(1 - a'_n)`` with ``ds = light_step``;
    ``T = 1`` at ``x == light``.
    """
    L = np.asarray(light_pos, dtype=np.float64).reshape(3)
    pts = np.asarray(points, dtype=np.float64)
    P = pts.reshape(-1, 3)
    diff = P - L
    dist = np.linalg.norm(diff, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        dirs = np.where(dist[:, None] > 0, diff / dist[:, None], 0.0)
    origins = np.broadcast_to(L, P.shape)
    return _march_light(field, tf, origins, dirs, dist, float(light_step)).reshape(pts.shape[:-1])


def first_corner(field: Field, direction) -> np.ndarray:
    """The corner c of the volume bounds with the least c . d (MODEL.md 4)."""
    d = np.asarray(direction, dtype=np.float64)
    return np.where(d >= 0, field.lo, field.hi)


def _directional_origins(field: Field, d, P):
    """q = x - D d and D = (x - c) . d for the first corner c (MODEL.md 4);
    along an axis q is on the volume's face through c exactly (the plane's
    coordinate, not x - D d, which float64 can round off the face)."""
    c = first_corner(field, d)
    D = (P - c) @ d
    q = P - D[..., None] * d
    axis = np.abs(d) == 1.0
    if axis.any():
        q[..., axis] = c[axis]
    return q, D


def transmittance_directional(field: Field, tf, direction, light_step, points):
    """Exact ``T(x)`` for a directional light of unit direction d (MODEL.md 4):
    with ``D = (x - c) . d`` for the first corner c, the ray starts at
    ``q = x - D d`` and its samples are ``q + s_k d``, ``s_k = k step`` for
    every k >= 0 with ``s_k < D`` inside the bounds; ``D <= 0``: T = 1."""
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    d = d / np.linalg.norm(d)
    pts = np.asarray(points, dtype=np.float64)
    P = pts.reshape(-1, 3)
    origins, D = _directional_origins(field, d, P)
    dirs = np.broadcast_to(d, P.shape)
    return _march_light(field, tf, origins, dirs, np.maximum(D, 0.0),
                        float(light_step)).reshape(pts.shape[:-1])


def light_transmittance(field: Field, tf, light, points):
    """T_l at points for a scene Light (point or directional)."""
    if getattr(light, "direction", None) is not None:
        return transmittance_directional(field, tf, light.direction, light.step, points)
    return transmittance(field, tf, light.position, light.step, points)


def light_origins(field: Field, light, points):
    """Where the light ray to each point starts (MODEL.md 4): the point light,
    or q = x - D d on a directional light's start plane."""
    P = np.asarray(points, dtype=np.float64)
    if getattr(light, "direction", None) is not None:
        return _directional_origins(field, np.asarray(light.direction, dtype=np.float64), P)[0]
    return np.broadcast_to(np.asarray(light.position, dtype=np.float64), P.shape)


def crosses_other_domains(field: Field, origins, points, box_lo, box_hi):
    """bool per point: does the light ray origins -> points enter the volume
    before it enters the box [box_lo, box_hi] (so it crosses another domain:
    the global phase's work)?  Else the box's local phase alone gives its T."""
    d = np.asarray(points, dtype=np.float64) - origins     # the segment o + t d, t in [0, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        t_vol, _ = _slab(origins, d, field.lo, field.hi)
        t_box, _ = _slab(origins, d, np.asarray(box_lo, float), np.asarray(box_hi, float))
    return np.maximum(t_vol, 0.0) < t_box - 1e-9


def _march_light(field: Field, tf, origins, dirs, dist, ls):
    """prod(1 - a'_n) over the samples origins + k ls dirs, k >= 0, k ls < dist,
    inside the bounds (one ray per row)."""
    tf = resolve_tf(tf, field)
    N = origins.shape[0]
    T = np.ones(N)
    if N == 0:
        return T
    has = dist > 0
    kmin, kmax = _candidate_k(origins, np.where(has[:, None], dirs, 1.0), field.lo, field.hi,
                              ls, dist)
    kmax = np.where(has, kmax, kmin - 1)
    count = np.maximum(kmax - kmin + 1, 0)
    K = int(count.max())
    if K == 0:
        return T
    per = max(1, _CHUNK // K)
    for s0 in range(0, N, per):
        sl = slice(s0, min(N, s0 + per))
        Kc = int(count[sl].max())
        if Kc == 0:
            continue
        k = kmin[sl, None] + np.arange(Kc)[None, :]
        s = k * ls
        q = origins[sl, None, :] + s[..., None] * dirs[sl, None, :]
        valid = (k <= kmax[sl, None]) & (s < dist[sl, None])
        valid &= field.inside(q)
        vals, _ = field.value(q[valid])
        _, ap = tf.classify(vals, ls)
        factor = np.ones(valid.shape)
        factor[valid] = 1.0 - ap
        T[sl] = np.prod(factor, axis=1)
    return T


# ---------------------------------------------------------------------------
# Section 6: the shadow volume (exact values at its vertices)


def grid_vertices(res, lo, hi):
    """(H, W, L, 3) world positions of an L x W x H vertex grid over [lo, hi]."""
    L, W, H = (int(r) for r in res)
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    xs = np.linspace(lo[0], hi[0], L)     # lo + i (hi - lo)/(L - 1), last == hi
    ys = np.linspace(lo[1], hi[1], W)
    zs = np.linspace(lo[2], hi[2], H)
    Z, Y, X = np.meshgrid(zs, ys, xs, indexing="ij")
    return np.stack([X, Y, Z], axis=-1)


def shadow_grid(field: Field, tf, light_pos, light_step, res, lo, hi):
    """Exact T at the ``L x W x H`` vertices over the box [lo, hi]: (H, W, L)."""
    return transmittance(field, tf, light_pos, light_step, grid_vertices(res, lo, hi))


def interp_grid(grid, lo, hi, points):
    """Trilinear interpolation of a (H, W, L) vertex grid over [lo, hi] at
    ``points`` (..., 3); points are clamped to the box."""
    grid = np.asarray(grid, dtype=np.float64)
    H, W, L = grid.shape
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    n = np.array([L, W, H])
    p = np.asarray(points, dtype=np.float64)
    g = (p - lo) / (hi - lo) * (n - 1)
    g = np.clip(g, 0.0, n - 1)
    i0 = np.clip(np.floor(g).astype(np.int64), 0, n - 2)
    f = g - i0
    out = np.zeros(p.shape[:-1])
    for dx, dy, dz in _CORNERS:
        wx = f[..., 0] if dx else 1.0 - f[..., 0]
        wy = f[..., 1] if dy else 1.0 - f[..., 1]
        wz = f[..., 2] if dz else 1.0 - f[..., 2]
        out += wx * wy * wz * grid[i0[..., 2] + dz, i0[..., 1] + dy, i0[..., 0] + dx]
    return out


def _owner_box(points, dirs, boxes):
    """Index of the box owning each sample (section 3's t_in <= t < t_out)."""
    owner = np.full(points.shape[:-1], -1, dtype=np.int64)
    closed_any = np.full(points.shape[:-1], -1, dtype=np.int64)
    for b, (lo, hi) in enumerate(boxes):
        lo = np.asarray(lo, dtype=np.float64)
        hi = np.asarray(hi, dtype=np.float64)
        closed = np.all((points >= lo) & (points <= hi), axis=-1)
        leaving = np.any(((points == hi) & (dirs > 0)) | ((points == lo) & (dirs < 0)), axis=-1)
        owner = np.where((owner < 0) & closed & ~leaving, b, owner)
        closed_any = np.where((closed_any < 0) & closed, b, closed_any)
    owner = np.where(owner < 0, closed_any, owner)
    if np.any(owner < 0):
        raise ValueError("shadow_boxes do not cover every sample of the volume")
    return owner


# ---------------------------------------------------------------------------
# Section 5 and 3: shading and compositing


def _phong(rgb, grad, x, lights, v, ambient, ph):
    """VTK two-sided Blinn-Phong summed over the lights (MODEL.md 5), white
    specular, no light attenuation; l towards a point light, -d for a
    directional one; v the unit vector to the camera, given as -d for the
    sample's view ray d: the same at every sample but one on the camera
    itself, where "to the camera" has no direction and -d is its limit
    along the ray (docs/model.md)."""
    gn = np.linalg.norm(grad, axis=-1)
    good = np.isfinite(gn) & (gn > 0)

    def unit(v):
        nv = np.linalg.norm(v, axis=-1, keepdims=True)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(nv > 0, v / nv, 0.0)

    n = unit(np.where(good[:, None], grad, 0.0))
    diffuse = np.zeros(x.shape[0])
    specular = np.zeros(x.shape[0])
    for light in lights:
        if getattr(light, "direction", None) is not None:
            l = np.broadcast_to(-np.asarray(light.direction, dtype=np.float64), x.shape)
        else:
            l = unit(np.asarray(light.position, dtype=np.float64) - x)
        h = unit(l + v)
        i = float(getattr(light, "intensity", 1.0))
        diffuse += i * np.abs(np.sum(n * l, axis=-1))
        specular += i * np.abs(np.sum(n * h, axis=-1)) ** ph.shininess
    c = rgb * (ambient + ph.diffuse * diffuse)[:, None] + (ph.specular * specular)[:, None]
    return np.where(good[:, None], c, rgb * ambient)


def render(scene, volume, origin, spacing, shading=None, shadow_boxes=None):
    """Reference image (h, w, 4), premultiplied linear RGBA, alpha last.

    ``shading``: none | exact | shadow | phong (None: ``scene.render.shading``).
    ``shadow_boxes``: for ``shadow``, an optional list of ``(lo, hi)`` boxes
    partitioning the volume bounds, each with a ``scene.shadow.resolution``
    grid holding the exact global T at its vertices (the ideal of the P-rank
    algorithm); None: one grid over the whole volume (one rank).
    """
    field = Field(volume, origin, spacing)
    tf = resolve_tf(scene.transfer_function, field)
    mode = scene.render.shading if shading is None else shading
    if mode not in ("none", "exact", "shadow", "phong"):
        raise ValueError(f"unknown shading {mode!r}")
    step = float(scene.render.step)
    ambient = float(scene.render.ambient)
    lights = scene.lights

    cam_o, dirs = camera_rays(scene.camera)
    hgt, wid = dirs.shape[:2]
    D = dirs.reshape(-1, 3)
    nrays = D.shape[0]

    boxes = grids = None
    if mode == "shadow":
        boxes = ([(field.lo, field.hi)] if shadow_boxes is None
                 else [(np.asarray(lo, float), np.asarray(hi, float)) for lo, hi in shadow_boxes])
        # One grid per light and box: the exact T_l at the box's vertices.
        grids = [[light_transmittance(field, tf, light,
                                      grid_vertices(scene.shadow.resolution, lo, hi))
                  for light in lights] for lo, hi in boxes]

    cap = float(_far_distance(cam_o, field.lo, field.hi)) + step
    kmin, kmax = _candidate_k(cam_o, D, field.lo, field.hi, step, cap)
    count = np.maximum(kmax - kmin + 1, 0)
    K = int(count.max()) if nrays else 0
    img = np.zeros((nrays, 4))
    if K == 0:
        return img.reshape(hgt, wid, 4)
    # exact does a light march per sample: keep its view chunks small.
    budget = _CHUNK // 16 if mode == "exact" else _CHUNK
    per = max(1, budget // K)
    for r0 in range(0, nrays, per):
        sl = slice(r0, min(nrays, r0 + per))
        Kc = int(count[sl].max())
        if Kc == 0:
            continue
        k = kmin[sl, None] + np.arange(Kc)[None, :]
        t = k * step
        d = D[sl]
        p = cam_o + t[..., None] * d[:, None, :]
        valid = (k <= kmax[sl, None]) & field.inside(p)
        x = p[valid]                                   # (M, 3) sample points
        vals, _ = field.value(x)
        rgb, ap = tf.classify(vals, step)
        if mode == "none":
            c = rgb
        elif mode == "exact":
            # MODEL.md 4-5: S = sum_l intensity_l T_l, each T_l by a light march.
            S = sum(float(light.intensity) * light_transmittance(field, tf, light, x)
                    for light in lights)
            c = rgb * (ambient + (1.0 - ambient) * S)[:, None]
        elif mode == "shadow":
            dx = np.broadcast_to(d[:, None, :], p.shape)[valid]
            owner = _owner_box(x, dx, boxes)
            S = np.zeros(x.shape[0])
            for b, (lo, hi) in enumerate(boxes):
                m = owner == b
                for light, grid in zip(lights, grids[b]):
                    S[m] += float(light.intensity) * interp_grid(grid, lo, hi, x[m])
            c = rgb * (ambient + (1.0 - ambient) * S)[:, None]
        else:  # phong
            dx = np.broadcast_to(d[:, None, :], p.shape)[valid]
            c = _phong(rgb, field.gradient(x), x, lights, -dx, ambient, scene.phong)
        # Transparent samples contribute nothing whatever their colour.
        c = np.where((ap > 0)[:, None], c, 0.0)
        A_s = np.zeros(valid.shape)
        C_s = np.zeros(valid.shape + (3,))
        A_s[valid] = ap
        C_s[valid] = c
        C = np.zeros((d.shape[0], 3))
        A = np.zeros(d.shape[0])
        for kk in range(Kc):                           # front to back
            a_k = A_s[:, kk]
            C += ((1.0 - A) * a_k)[:, None] * C_s[:, kk]
            A += (1.0 - A) * a_k
        img[sl, :3] = C
        img[sl, 3] = A
    return img.reshape(hgt, wid, 4)


# ---------------------------------------------------------------------------
# Section 7: error


def metrics(img, ref, ssim=False):
    """``dict(rmse, psnr, max_alpha_diff)`` on premultiplied RGB (data range 1);
    psnr is inf when the RGB is identical.  ``ssim=True`` adds section 7's
    SSIM of the luminance (needs scikit-image)."""
    img = np.asarray(img, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if img.shape != ref.shape:
        raise ValueError(f"shapes differ: {img.shape} vs {ref.shape}")
    mse = float(np.mean((img[..., :3] - ref[..., :3]) ** 2))
    out = {
        "rmse": math.sqrt(mse),
        "psnr": math.inf if mse == 0.0 else 10.0 * math.log10(1.0 / mse),
        "max_alpha_diff": float(np.max(np.abs(img[..., 3] - ref[..., 3]))) if img.size else 0.0,
    }
    if ssim:
        from skimage.metrics import structural_similarity
        wts = np.array([0.2125, 0.7154, 0.0721])
        out["ssim"] = float(structural_similarity(img[..., :3] @ wts, ref[..., :3] @ wts,
                                                  data_range=1.0))
    return out


# ---------------------------------------------------------------------------
# Convenience for tests: a Scene from keywords (miniapp.scene dataclasses).


def make_scene(*, points, position, look_at, up=(0.0, 1.0, 0.0), fov=30.0,
               width=16, height=16, shading="none", step=0.5, ambient=0.2,
               light=(0.0, 0.0, 0.0), light_step=None, lights=None, resolution=(8, 8, 8),
               range=(0.0, 1.0), unit_distance=None, diffuse=0.7, specular=0.3,
               shininess=20.0, origin=None, spacing=None):
    """Build a ``miniapp.scene.Scene`` directly (no file, no validation).

    ``range=None`` is "auto"; ``unit_distance=None`` is min(spacing).
    ``lights``: a list of dicts (position or direction, intensity, step) for
    several lights; else one point light at ``light``.
    """
    from pathlib import Path
    from miniapp import scene as S
    f3 = lambda v: tuple(float(x) for x in v)
    return S.Scene(
        path=Path("reference.toml"),
        volume=S.VolumeSpec(Path("none.h5"), "/data",
                            None if origin is None else f3(origin),
                            None if spacing is None else f3(spacing)),
        transfer_function=S.TransferFunction(
            None if range is None else (float(range[0]), float(range[1])),
            None if unit_distance is None else float(unit_distance),
            tuple(tuple(float(x) for x in p) for p in points)),
        camera=S.Camera(f3(position), f3(look_at), f3(up), float(fov), int(width), int(height)),
        render=S.RenderSpec(shading, float(step), float(ambient)),
        lights=_make_lights(S, lights, light, step if light_step is None else light_step),
        shadow=S.ShadowSpec(tuple(int(r) for r in resolution)),
        phong=S.PhongSpec(float(diffuse), float(specular), float(shininess)),
    )


def _make_lights(S, lights, light, light_step):
    if lights is None:
        return (S.Light(tuple(float(x) for x in light), float(light_step)),)
    out = []
    for item in lights:
        d = item.get("direction")
        if d is not None:
            d = np.asarray(d, dtype=np.float64)
            d = tuple(float(x) for x in d / np.linalg.norm(d))
        pos = item.get("position")
        out.append(S.Light(None if pos is None else tuple(float(x) for x in pos),
                           float(item.get("step", light_step)), d,
                           float(item.get("intensity", 1.0))))
    return tuple(out)
