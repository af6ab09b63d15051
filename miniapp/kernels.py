"""The kernels' argument structs, packed on the host (cl/common.h).

Each struct is a numpy structured scalar with the layout of its C twin:
every member is a 4-vector or one of four 4-byte scalars, so the layout has
no padding a compiler could choose differently.  They are filled once per
block, light, grid or frame, and passed by value.
"""

from __future__ import annotations

import numpy as np
from pyopencl import cltypes as ct

from .errors import MiniappError

VOLUME_T = np.dtype([("dim", ct.int4), ("off", ct.int4), ("own_lo", ct.int4),
                     ("own_hi", ct.int4), ("closed", ct.int4), ("origin", ct.float4),
                     ("inv_spacing", ct.float4)])
TF_T = np.dtype([("smin", np.float32), ("inv_srange", np.float32), ("n", np.int32),
                 ("table_clear", np.float32), ("srange", np.float32)])
CAMERA_T = np.dtype([("eye", ct.float4), ("forward", ct.float4), ("right", ct.float4),
                     ("up", ct.float4), ("tan_x", np.float32), ("tan_y", np.float32),
                     ("width", np.int32), ("height", np.int32), ("rect", ct.int4),
                     ("step", np.float32), ("r_view", np.float32), ("ambient", np.float32),
                     ("pad", np.float32)])
LIGHT_T = np.dtype([("position", ct.float4), ("direction", ct.float4), ("step", np.float32),
                    ("r", np.float32), ("intensity", np.float32), ("directional", np.int32)])
GRID_T = np.dtype([("res", ct.int4), ("lo", ct.float4), ("hi", ct.float4)])
PHONG_T = np.dtype([("diffuse", np.float32), ("specular", np.float32),
                    ("shininess", np.float32), ("pad", np.float32), ("spacing", ct.float4)])


def i4(v) -> np.ndarray:
    """An int4 of the first three values (w = 0)."""
    a = np.zeros(4, dtype=np.int32)
    a[:3] = v
    return a.view(ct.int4)[0]


def f4(v) -> np.ndarray:
    """A float4 of the first three values (w = 0), rounded to float32 once."""
    a = np.zeros(4, dtype=np.float32)
    a[:3] = v
    return a.view(ct.float4)[0]


def pack(dtype: np.dtype, **fields) -> np.ndarray:
    """A 0-d struct of `dtype` with the given members (the rest zero); every
    member must be named, so a forgotten one is an error, not a zero."""
    missing = [n for n in dtype.names if n not in fields and not n.startswith("pad")]
    if missing:
        raise TypeError(f"{dtype}: members not given: {', '.join(missing)}")
    s = np.zeros((), dtype)
    for name, value in fields.items():
        s[name] = value
    return s


def volume_struct(held, off, own_lo, own_hi, closed, origin, spacing) -> np.ndarray:
    """volume_t: the vertices held (ghosts included) and the part owned."""
    return pack(VOLUME_T, dim=i4(held), off=i4(off), own_lo=i4(own_lo), own_hi=i4(own_hi),
                closed=i4(closed), origin=f4(origin),
                inv_spacing=f4(1.0 / np.asarray(spacing, dtype=np.float64)))


def tf_struct(n_points: int, tf_range, table: np.ndarray | None = None) -> np.ndarray:
    """tf_t: u = (s - smin) / srange (MODEL.md 2; cl/common.h tf_u, by the
    float32 reciprocal and a correction); n the points, or the entries of
    `table` (tf_table's, flattened), and then its transparent start
    (table_clear).  A width outside float32's normal numbers is refused."""
    smin, smax = tf_range
    f32 = np.finfo(np.float32)
    width = smax - smin
    if width > 0 and not float(f32.tiny) <= width <= float(f32.max):
        # u is (s - smin) / width in float32 (cl/common.h TF_U): a width
        # beyond float32's normal numbers has no float32 quotient to give
        # (wider: s - smin overflows; narrower: 1 / width does).
        raise MiniappError(f"transfer_function.range [{smin:g}, {smax:g}]: its width {width:g} "
                           f"is outside float32's normal numbers ({float(f32.tiny):g} to "
                           f"{float(f32.max):g}); the kernels compute u in float32")
    srange = np.float32(width) if width > 0 else np.float32(0.0)
    inv = np.float32(1.0) / srange if srange > 0 else np.float32(0.0)
    return pack(TF_T, smin=np.float32(smin), inv_srange=inv, n=n_points,
                table_clear=table_clear(table) if table is not None else np.float32(-1.0),
                srange=srange)


def table_clear(table: np.ndarray) -> np.float32:
    """A table's transparent start (cl/common.h lanes_tf_clear): m - 1, m
    its first entry of opacity (w) above 0, so that a lookup at x = u (n -
    1) < m - 1 reads two entries of opacity 0 (nothing to skip for m <= 1:
    -1 where entry 0 is not transparent).  The light table's depths and
    the view table's opacities are 0 at the same entries (where the opacity
    is), or the view's also where a' underflows: the light table's start
    serves both."""
    w = np.asarray(table, dtype=np.float32).reshape(-1, 4)[:, 3]
    opaque = np.flatnonzero(~(w <= 0.0))          # a NaN entry counts as opaque
    m = int(opaque[0]) if opaque.size else len(w)
    return np.float32(m - 1 if m >= 1 else -1.0)


def first_corner(direction, lo, hi) -> np.ndarray:
    """The corner c of the box [lo, hi] with the least c . d: a directional
    light's rays start on the plane through it (MODEL.md 4)."""
    d = np.asarray(direction, dtype=np.float64)
    return np.where(d >= 0, np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64))


def index_inward(p, lo, hi, spacing) -> np.ndarray:
    """The point p (x, y, z) in float32, each coordinate moved inward by ulps
    where the kernels' world_to_index ((p - origin) * inv_spacing in
    float32, origin = lo, the volume's) would put it outside [0, n - 1]:
    a point on the volume's face, in world space, is then on it in index
    space too, where its samples are inside the bounds (MODEL.md 3, 4).
    Without it a face whose float32 coordinate maps an ulp past n - 1 held
    no sample: rays along it, or started on it, lost theirs (a constant
    volume's T off by up to 1; docs/numerics.md 5).  Elsewhere p rounded to
    float32.  Only the axes on which p lies within [lo, hi] in float64 move:
    a point light or a camera beyond a face keeps its coordinate there."""
    p64 = np.asarray(p, dtype=np.float64)
    c = p64.astype(np.float32)
    o = np.asarray(lo, dtype=np.float64).astype(np.float32)
    inv = (1.0 / np.asarray(spacing, dtype=np.float64)).astype(np.float32)
    top = np.rint((np.asarray(hi, float) - np.asarray(lo, float)) / np.asarray(spacing, float))
    for a in range(3):
        if not np.asarray(lo, float)[a] <= p64[a] <= np.asarray(hi, float)[a]:
            continue
        for _ in range(16):                  # an ulp or two in practice
            g = (c[a] - o[a]) * inv[a]
            if g > top[a]:
                c[a] = np.nextafter(c[a], np.float32(-np.inf))
            elif g < 0:
                c[a] = np.nextafter(c[a], np.float32(np.inf))
            else:
                break
    return c


def start_corner(direction, lo, hi, spacing=None) -> np.ndarray:
    """first_corner as the kernels take it (float4): with the volume's
    spacing, on its faces in index space (index_inward), so that a light
    along an axis starts every ray's s_0 inside the bounds."""
    c = first_corner(direction, lo, hi)
    return f4(c if spacing is None else index_inward(c, lo, hi, spacing))


def light_struct(light, r, bounds, spacing=None) -> np.ndarray:
    """light_t for a scene Light; `bounds` (lo, hi) are the whole volume's
    and `spacing` its grid's (a directional light's start plane,
    start_corner; a point light on or in the volume moved onto its faces in
    index space, index_inward: on an upper face whose float32 index maps
    past n - 1 it lost its own sample s_0 and the rays in the face, T off
    by 0.32), `r` is step / unit_distance."""
    if light.directional:
        return pack(LIGHT_T, position=start_corner(light.direction, *bounds, spacing),
                    direction=f4(light.direction), step=np.float32(light.step),
                    r=np.float32(r), intensity=np.float32(light.intensity), directional=1)
    position = f4(light.position if spacing is None
                  else index_inward(light.position, *bounds, spacing))
    return pack(LIGHT_T, position=position, direction=f4((0.0, 0.0, 0.0)),
                step=np.float32(light.step), r=np.float32(r),
                intensity=np.float32(light.intensity), directional=0)


def lights_array(lights, unit_distance: float, bounds, spacing=None) -> np.ndarray:
    """light_t[] of a scene's lights, for a __constant buffer."""
    out = np.zeros(len(lights), LIGHT_T)
    for i, light in enumerate(lights):
        out[i] = light_struct(light, np.float32(light.step / unit_distance), bounds, spacing)
    return out


def grid_struct(res, lo, hi, volume=None) -> np.ndarray:
    """grid_t of res vertices over [lo, hi]; with the volume's (lo, hi,
    spacing), its corners on the volume's faces in index space
    (index_inward), so that the vertices there are inside the bounds."""
    if volume is not None:
        lo, hi = index_inward(lo, *volume), index_inward(hi, *volume)
    return pack(GRID_T, res=i4(res), lo=f4(lo), hi=f4(hi))


# The largest shininess taken by repeated squaring (cl/common.h pown_squaring
# takes n < 256; above about 100, exp(s log x) is the more accurate).
SPECULAR_POWER_MAX = 128


def phong_defines(shininess: float) -> dict:
    """The build define of `phong`'s specular power: SPECULAR_POWER = s for
    an integer shininess 0 <= s <= SPECULAR_POWER_MAX (x^s by repeated
    squaring, cl/common.h pown_squaring: more accurate than exp(s log x) and
    cheaper); none otherwise (a shininess that is not an integer, or above
    it, where exp(s log x) is the more accurate)."""
    if float(shininess).is_integer() and 0 <= shininess <= SPECULAR_POWER_MAX:
        return {"SPECULAR_POWER": int(shininess)}
    return {}


def phong_struct(diffuse: float, specular: float, shininess: float, spacing) -> np.ndarray:
    """phong_t: the coefficients, and the volume's spacing (x, y, z), which
    the gradient's central differences divide by (cl/common.h vertex_diff)."""
    return pack(PHONG_T, diffuse=diffuse, specular=specular, shininess=shininess,
                spacing=f4(spacing))


def camera_struct(frame, rect, step: float, r_view, ambient: float, volume=None) -> np.ndarray:
    """camera_t for a CameraFrame and a partial image's rectangle (x, y, w,
    h).  `volume` (lo, hi, spacing), the whole volume's: an eye on its faces
    is put on them in index space too (index_inward), so that view rays in
    a face plane keep their samples (MODEL.md 3: a point on the bounds is
    inside; rays in an upper face whose float32 index maps past n - 1 had
    none)."""
    eye = f4(frame.eye if volume is None else index_inward(frame.eye, *volume))
    return pack(CAMERA_T, eye=eye, forward=f4(frame.forward), right=f4(frame.right),
                up=f4(frame.up), tan_x=np.float32(frame.tan_x), tan_y=np.float32(frame.tan_y),
                width=frame.width, height=frame.height,
                rect=np.array([*rect], dtype=np.int32).view(ct.int4)[0],
                step=np.float32(step), r_view=np.float32(r_view), ambient=np.float32(ambient))


DEFAULT_TERMINATION = 1e-6     # cl/common.h's ERT_TAU = -ln(1e-6), as built by default


def termination_defines(termination: float) -> dict:
    """Build defines for render.termination (a ray stops once T < termination):
    none for the default, so the default build is the one cl/common.h states;
    ERT_TAU = -ln(termination) in float32 otherwise, INFINITY for 0 (never)."""
    import math
    if termination == DEFAULT_TERMINATION:
        return {}
    if termination <= 0.0:
        return {"ERT_TAU": "INFINITY"}
    return {"ERT_TAU": f"{float(np.float32(-math.log(termination)))!r}f"}


def scene_defines(scene, device=None) -> dict:
    """The build defines a scene's options ask of every kernel that samples
    the volume: render.termination (ERT_TAU) and transfer_function.table
    (TF_TABLE); none for the defaults.  With `device`, also span_defines."""
    d = termination_defines(scene.render.termination)
    if scene.transfer_function.table:
        d["TF_TABLE"] = 1
    if device is not None:
        d.update(span_defines(scene, device))
    return d


LANES_W = 8         # rays per work item of render_lanes and fetch_lanes (cl/common.h "rays in
                    # lanes"; 4 -> 8 on an AMD EPYC: render_lanes 1.3x, fetch_lanes 1.27x,
                    # docs/performance.md 2)
LANES_X = 2         # ... in a block of LANES_X columns by width / LANES_X rows of pixels (2 x 4
                    # against a row of 8 on an AMD EPYC: render_lanes 1.1-1.2x)


def lanes_defines(width: int) -> dict:
    """The build defines of render_lanes and fetch_lanes at `width` lanes."""
    return {"LANES_W": width, "LANES_X": min(LANES_X, width)}


def lanes_items(w: int, h: int, width: int) -> tuple[int, int]:
    """render_lanes' and fetch_lanes' work items over a w x h rectangle:
    one per block of `width` pixels (lanes_defines, cl/common.h lanes_pixel)."""
    cols = lanes_defines(width)["LANES_X"]
    return -(-w // cols), -(-h // (width // cols))

SPAN_DEPTH = 8      # light-ray samples per span (cl/common.h ray_depth; 32 -> 8: march 1.04-1.09x, docs/performance.md 2)


def span_defines(scene, device) -> dict:
    """On a CPU device, the light marches (cl/common.h ray_depth) take their
    samples in spans the compiler vectorises along the ray (SPAN_DEPTH), the
    same depths to the bit; without the table they unroll the exact
    function's points (TF_POINTS, as render_spans).  None on other devices,
    where one sample at a time is the better loop."""
    import pyopencl as cl
    if not device.type & cl.device_type.CPU:
        return {}
    return {"SPAN_DEPTH": SPAN_DEPTH, **tf_points_define(scene)}


def tf_points_define(scene) -> dict:
    """TF_POINTS, the exact function's number of points, which the span
    loops unroll (cl/common.h span_tf_lookup); none with the table."""
    tf = scene.transfer_function
    return {} if tf.table else {"TF_POINTS": len(tf.points)}
