"""Checks of the numpy reference itself against closed forms (guarding the guard).

Every expected value here is computed by hand (or by a few lines of scalar
arithmetic from MODEL.md's formulas), never by calling the reference twice.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:          # miniapp.scene, for make_scene
    sys.path.insert(0, str(_ROOT))

try:
    from tests import reference as R
except ImportError:                     # tests/ on sys.path, not a package
    import reference as R


C0 = (0.8, 0.6, 0.4)


def const_tf(rgb=C0, a=0.3):
    return [[0.0, *rgb, a], [1.0, *rgb, a]]


def corrected(a, ds, unit):
    return 1.0 - (1.0 - a) ** (ds / unit)


# ---------------------------------------------------------------------------
# Transfer function and opacity


def test_tf_lookup_ends_interpolation_and_jumps():
    pts = [[0.2, 0.0, 0.0, 0.0, 0.1],
           [0.5, 1.0, 0.5, 0.0, 0.3],
           [0.5, 0.0, 1.0, 1.0, 0.9],     # jump at 0.5: this later point applies
           [0.8, 0.5, 0.5, 0.5, 0.5],
           [0.8, 0.2, 0.2, 0.2, 0.2]]     # jump at the last u: held after it
    u = np.array([0.0, 0.2, 0.35, 0.5 - 1e-12, 0.5, 0.65, 0.8, 0.9, 1.0])
    rgb, a = R.tf_lookup(u, pts)
    exp_a = [0.1, 0.1, 0.2, 0.3, 0.9, 0.7, 0.2, 0.2, 0.2]
    exp_rgb = [[0, 0, 0], [0, 0, 0], [0.5, 0.25, 0], [1, 0.5, 0], [0, 1, 1],
               [0.25, 0.75, 0.75], [0.2, 0.2, 0.2], [0.2, 0.2, 0.2], [0.2, 0.2, 0.2]]
    np.testing.assert_allclose(a, exp_a, atol=1e-11)
    np.testing.assert_allclose(rgb, exp_rgb, atol=1e-11)
    # Shape is kept; a single point is a constant.
    rgb, a = R.tf_lookup(np.zeros((2, 3)), [[0.5, 0.1, 0.2, 0.3, 0.4]])
    assert rgb.shape == (2, 3, 3) and a.shape == (2, 3)
    assert np.all(a == 0.4) and np.all(rgb == [0.1, 0.2, 0.3])
    # A jump at the first u: below it the first point, at it the later one.
    rgb, a = R.tf_lookup([0.0, 0.3, 0.65, 1.0], [[0.3, 0, 0, 0, 0.0], [0.3, 1, 1, 1, 0.4],
                                                  [1.0, 1, 1, 1, 1.0]])
    np.testing.assert_allclose(a, [0.0, 0.4, 0.7, 1.0], atol=1e-12)


def test_scalar_to_u_clamps():
    u = R.scalar_to_u([-1.0, 2.0, 3.0, 6.0, 10.0, np.nan], (2.0, 6.0))
    np.testing.assert_allclose(u[:5], [0.0, 0.0, 0.25, 1.0, 1.0])
    assert np.isnan(u[5])


def test_corrected_opacity():
    a = np.array([0.0, 0.3, 0.99, 1.0])
    np.testing.assert_allclose(R.corrected_opacity(a, 1.0, 1.0), a, rtol=0, atol=1e-15)
    np.testing.assert_allclose(R.corrected_opacity(a, 0.5, 2.0), 1 - (1 - a) ** 0.25)
    assert R.corrected_opacity(1.0, 0.1, 1.0) == 1.0
    # Two half steps compose to one full step.
    h = R.corrected_opacity(0.3, 0.5, 1.0)
    assert abs(1 - (1 - h) ** 2 - 0.3) < 1e-15


# ---------------------------------------------------------------------------
# Camera


def test_camera_centre_pixel_is_forward_for_odd_sizes():
    sc = R.make_scene(points=const_tf(), position=(3.0, -2.0, 7.5), look_at=(-1.0, 4.0, 0.5),
                      up=(0.2, 1.0, 0.1), fov=41.0, width=7, height=5)
    o, d = R.camera_rays(sc.camera)
    fwd = np.array([-4.0, 6.0, -7.0]) / math.sqrt(16 + 36 + 49)
    assert d.shape == (5, 7, 3)
    np.testing.assert_array_equal(o, [3.0, -2.0, 7.5])
    np.testing.assert_allclose(d[2, 3], fwd, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-15)
    # Top-left pixel by hand: right = fwd x up, true up = right x fwd.
    up = np.array([0.2, 1.0, 0.1])
    right = np.cross(fwd, up); right /= np.linalg.norm(right)
    tup = np.cross(right, fwd)
    t = math.tan(math.radians(41.0) / 2)
    xn = (2 * 0.5 / 7 - 1) * t * 7 / 5
    yn = (1 - 2 * 0.5 / 5) * t
    v = fwd + xn * right + yn * tup
    np.testing.assert_allclose(d[0, 0], v / np.linalg.norm(v), atol=1e-15)
    # Column i grows to the right, row j grows downwards.
    assert np.dot(d[2, 6] - d[2, 0], right) > 0
    assert np.dot(d[4, 3] - d[0, 3], tup) < 0


# ---------------------------------------------------------------------------
# Compositing: homogeneous cube head-on


@pytest.mark.parametrize("shape, spacing, unit", [
    ((9, 9, 9), (1.0, 1.0, 1.0), 1.0),
    ((7, 13, 9), (1.0, 0.75, 1.25), None),          # unit = min(spacing) = 0.75
])
def test_homogeneous_cube_head_on(shape, spacing, unit):
    nz, ny, nx = shape
    hx, hy, hz = (nx - 1) * spacing[0], (ny - 1) * spacing[1], (nz - 1) * spacing[2]
    w, h, fov, step, a = 7, 5, 20.0, 0.7, 0.3
    zc = -3.3
    sc = R.make_scene(points=const_tf(a=a), position=(hx / 2, hy / 2, zc),
                      look_at=(hx / 2, hy / 2, hz / 2), fov=fov, width=w, height=h,
                      step=step, unit_distance=unit)
    vol = np.full(shape, 0.5)
    img = R.render(sc, vol, (0.0, 0.0, 0.0), spacing, shading="none")
    ap = corrected(a, step, 0.75 if unit is None else unit)
    t = math.tan(math.radians(fov) / 2)
    for j in range(h):
        for i in range(w):
            xn = (2 * (i + 0.5) / w - 1) * t * w / h
            yn = (1 - 2 * (j + 0.5) / h) * t
            dz = 1 / math.sqrt(1 + xn * xn + yn * yn)
            # Every ray enters by the face z = 0 and leaves by z = hz.
            assert (hz - zc) * max(abs(xn), abs(yn)) < min(hx, hy) / 2
            k_in, k_out = (0 - zc) / (step * dz), (hz - zc) / (step * dz)
            for q in (k_in, k_out):
                assert abs(q - round(q)) > 1e-6   # no sample on a face
            n = math.floor(k_out) - math.ceil(k_in) + 1
            alpha = 1 - (1 - ap) ** n
            np.testing.assert_allclose(img[j, i, 3], alpha, rtol=1e-12)
            np.testing.assert_allclose(img[j, i, :3], np.array(C0) * alpha, rtol=1e-12)


def test_rays_that_miss_are_transparent_black():
    sc = R.make_scene(points=const_tf(a=0.9), position=(20.0, 20.0, -5.0),
                      look_at=(20.0, 20.0, 4.0), fov=10.0, width=3, height=3)
    img = R.render(sc, np.ones((5, 5, 5)), (0, 0, 0), (1, 1, 1))
    assert np.all(img == 0.0)


def test_camera_inside_samples_from_k0():
    # Camera at z = 2.2 inside [0, 4]^3 looking +z, step 0.5: t = 0, 0.5, 1, 1.5 -> 4 samples.
    sc = R.make_scene(points=const_tf(a=0.2), position=(2.0, 2.0, 2.2), look_at=(2.0, 2.0, 9.0),
                      width=1, height=1, step=0.5, unit_distance=1.0)
    img = R.render(sc, np.ones((5, 5, 5)), (0, 0, 0), (1, 1, 1))
    np.testing.assert_allclose(img[0, 0, 3], 1 - (1 - corrected(0.2, 0.5, 1.0)) ** 4, rtol=1e-13)


@pytest.mark.parametrize("mode", ["none", "exact", "shadow", "phong"])
def test_transparent_volume_gives_zeros(mode):
    rng = np.random.default_rng(1)
    vol = rng.random((6, 7, 8))
    sc = R.make_scene(points=[[0.0, 1, 1, 1, 0.0], [1.0, 0.5, 0.2, 1, 0.0]],
                      position=(15.0, 9.0, 12.0), look_at=(3.5, 3.0, 2.5), width=9, height=8,
                      light=(-3.0, 8.0, 1.0), resolution=(4, 4, 4), range=None)
    img = R.render(sc, vol, (0, 0, 0), (1, 1, 1), shading=mode)
    assert img.shape == (8, 9, 4)
    assert np.all(img == 0.0)


# ---------------------------------------------------------------------------
# Light attenuation through a homogeneous slab


def _slab_count(L, x, ls, x_lo, x_hi):
    """Number of light samples in x_lo <= x <= x_hi for a ray from L to x."""
    L, x = np.asarray(L, float), np.asarray(x, float)
    dist = float(np.linalg.norm(x - L))
    c = (x[0] - L[0]) / dist                  # x component of the unit direction
    lo_k, hi_k = (x_lo - L[0]) / (ls * c), (x_hi - L[0]) / (ls * c)
    last = dist / ls
    for q in (lo_k, hi_k, last):
        assert abs(q - round(q)) > 1e-6 or q < 0
    kmin = max(0, math.ceil(lo_k))
    kmax = min(math.floor(hi_k), math.ceil(last) - 1)   # s_k < dist
    return max(0, kmax - kmin + 1)


@pytest.mark.parametrize("L, x, m", [
    ((-2.35, 10.0, 10.0), (11.0, 10.0, 10.0), 14),   # crosses the slab
    ((-2.35, 10.0, 10.0), (5.1, 10.0, 10.0), 9),     # ends inside
    ((-2.35, 10.0, 10.0), (9.0, 14.0, 12.5), None),  # oblique
    ((3.05, 10.0, 10.0), (9.5, 10.0, 10.0), 9),      # light inside: from s_0
    ((3.05, 10.0, 10.0), (-1.5, 7.0, 12.0), None),   # light inside, oblique, backwards
])
def test_transmittance_homogeneous_slab(L, x, m):
    ls, a = 0.6, 0.25
    field = R.Field(np.full((21, 21, 9), 0.7))          # x in [0, 8], y, z in [0, 20]
    tf = R.RefTF(tuple(map(tuple, const_tf(a=a))), (0.0, 1.0), 1.0)
    if x[0] < L[0]:      # count with the mirrored problem: same geometry
        n = _slab_count((8 - L[0], L[1], L[2]), (8 - x[0], x[1], x[2]), ls, 0.0, 8.0)
    else:
        n = _slab_count(L, x, ls, 0.0, 8.0)
    if m is not None:
        assert n == m
    T = R.transmittance(field, tf, L, ls, np.array([x]))
    np.testing.assert_allclose(T, [(1 - corrected(a, ls, 1.0)) ** n], rtol=1e-13)


def test_transmittance_at_the_light_is_one():
    field = R.Field(np.full((5, 5, 5), 1.0))
    tf = R.RefTF(tuple(map(tuple, const_tf(a=0.9))), (0.0, 1.0), 1.0)
    for L in [(2.0, 2.0, 2.0), (-1.0, 2.0, 2.0), (0.0, 1.5, 4.0)]:
        assert R.transmittance(field, tf, L, 0.5, np.array([L])) == pytest.approx([1.0], abs=0)


# ---------------------------------------------------------------------------
# NaN rule


def test_nan_vertex_field_rule():
    vol = np.ones((9, 9, 9))
    vol[4, 4, 4] = np.nan            # vertex x = y = z = 4
    vol[2, 2, 8] = np.nan            # vertex on the x upper bound: x = 8, y = z = 2
    f = R.Field(vol)
    p = np.array([
        [4.5, 4.2, 3.7],     # in a cell touching the NaN: transparent
        [3.0001, 4.2, 3.7],  # just inside that cell: transparent
        [4.0, 4.0, 4.0],     # on the NaN vertex itself
        [3.0, 4.2, 3.7],     # on the plane x = 3: the NaN beyond (x = 4) has weight 0
        [5.0, 4.2, 3.7],     # on x = 5, the other side
        [4.5, 5.0, 3.7],     # on y = 5
        [7.0, 2.3, 2.4],     # on x = 7: does not see the NaN at x = 8
        [7.5, 2.3, 2.4],     # sees it
        [8.0, 3.0, 2.5],     # on the bound x = 8 and plane y = 3: no weight on y = 2
        [8.0, 2.5, 2.5],     # on the bound x = 8, weight on (8, 2, 2)
    ])
    v, inside, transparent = f.sample(p)
    assert inside.all()
    np.testing.assert_array_equal(transparent, [1, 1, 1, 0, 0, 0, 0, 1, 0, 1])
    np.testing.assert_allclose(v[~transparent], 1.0, rtol=0, atol=1e-15)
    # Outside: no value, not inside, not "transparent" (simply not sampled).
    v, inside, transparent = f.sample(np.array([[-0.1, 1, 1], [8.0, 8.0, 8.0 + 1e-9]]))
    assert not inside.any() and not transparent.any() and np.isnan(v).all()
    # Opacity: 0 for a transparent sample.
    tf = R.RefTF(tuple(map(tuple, const_tf(a=0.5))), (0.0, 2.0), 1.0)
    _, ap = tf.classify(f.value(p[:4])[0], 1.0)
    np.testing.assert_array_equal(ap, [0.0, 0.0, 0.0, 0.5])


def test_nan_vertex_render_rule():
    vol = np.full((9, 9, 9), 0.5)
    vol[4, 4, 4] = np.nan
    step, a = 0.7, 0.3
    ap = corrected(a, step, 1.0)

    def alpha_at(x, y):
        sc = R.make_scene(points=const_tf(a=a), position=(x, y, -3.35), look_at=(x, y, 4.0),
                          width=1, height=1, step=step, unit_distance=1.0, range=None)
        return R.render(sc, vol, (0, 0, 0), (1, 1, 1))[0, 0, 3]

    # z = -3.35 + 0.7 k in [0, 8]: k = 5..16 (12 samples), none within 0.05 of a plane.
    zs = [-3.35 + step * k for k in range(5, 17)]
    assert min(abs(z - round(z)) for z in zs) > 0.04
    # On the grid lines x = 4, y = 4: the NaN vertex has weight > 0 for 3 < z < 5.
    n_nan = sum(3 < z < 5 for z in zs)
    assert n_nan == 2
    assert alpha_at(4.0, 4.0) == pytest.approx(1 - (1 - ap) ** (12 - n_nan), rel=1e-12)
    assert alpha_at(4.5, 3.5) == pytest.approx(1 - (1 - ap) ** (12 - n_nan), rel=1e-12)
    # On the planes x = 3 or x = 5 (beyond the NaN): it is not seen at all.
    assert alpha_at(3.0, 4.0) == pytest.approx(1 - (1 - ap) ** 12, rel=1e-12)
    assert alpha_at(5.0, 3.5) == pytest.approx(1 - (1 - ap) ** 12, rel=1e-12)


def test_nan_vertex_light_rule():
    vol = np.full((9, 9, 9), 0.5)
    vol[4, 4, 4] = np.nan
    f = R.Field(vol)
    tf = R.RefTF(tuple(map(tuple, const_tf(a=0.4))), (0.0, 1.0), 1.0)
    # Light ray along +x at y = z = 4 from x = -0.5, step 1: samples x = 0.5 .. 7.5 (< 8.2);
    # x = 3.5 and 4.5 see the NaN vertex.
    q = 1 - corrected(0.4, 1.0, 1.0)
    T = R.transmittance(f, tf, (-0.5, 4.0, 4.0), 1.0, np.array([[8.2, 4.0, 4.0]]))
    np.testing.assert_allclose(T, [q ** 6], rtol=1e-13)
    # The same ray on the plane y = 3 does not see the NaN at y = 4; on y = 3.5 it does.
    T = R.transmittance(f, tf, (-0.5, 3.0, 4.0), 1.0, np.array([[8.2, 3.0, 4.0]]))
    np.testing.assert_allclose(T, [q ** 8], rtol=1e-13)
    T = R.transmittance(f, tf, (-0.5, 3.5, 4.0), 1.0, np.array([[8.2, 3.5, 4.0]]))
    np.testing.assert_allclose(T, [q ** 6], rtol=1e-13)


# ---------------------------------------------------------------------------
# Shading closed forms (one sample: volume z in [0, 1], camera at z = -0.5, step 1)

PH_C0 = (0.9, 0.5, 0.2)
P_SAMPLE = (2.0, 2.0, 0.5)


def one_sample_scene(light, shading, **kw):
    return R.make_scene(points=const_tf(PH_C0, 0.5), position=(2.0, 2.0, -0.5),
                        look_at=(2.0, 2.0, 4.0), width=1, height=1, step=1.0,
                        unit_distance=1.0, light=light, shading=shading, **kw)


def ramp(slope):
    x = np.arange(5.0)
    return np.broadcast_to(0.3 + slope * x, (2, 5, 5)).copy()   # (nz, ny, nx)


@pytest.mark.parametrize("light, slope", [
    ((5.0, 2.0, 4.5), 0.1),      # l = (0.6, 0, 0.8), n = +x
    ((-1.0, 2.0, 4.5), 0.1),     # l = (-0.6, 0, 0.8): two-sided
    ((5.0, 2.0, 4.5), -0.05),    # n = -x: two-sided
])
def test_phong_on_linear_ramp(light, slope):
    img = R.render(one_sample_scene(light, "phong"), ramp(slope), (0, 0, 0), (1, 1, 1))
    # |n.l| = 0.6; v = (0, 0, -1); h ~ (+-0.6, 0, -0.2): (n.h)^2 = 0.9, (n.h)^20 = 0.9^10.
    c = np.array(PH_C0) * (0.2 + 0.7 * 0.6) + 0.3 * 0.9 ** 10
    np.testing.assert_allclose(img[0, 0], [*(0.5 * c), 0.5], rtol=1e-12)


def test_phong_zero_gradient_is_ambient_and_options_apply():
    img = R.render(one_sample_scene((5.0, 2.0, 4.5), "phong"), np.full((2, 5, 5), 0.4),
                   (0, 0, 0), (1, 1, 1))
    np.testing.assert_allclose(img[0, 0], [*(0.5 * 0.2 * np.array(PH_C0)), 0.5], rtol=1e-13)
    sc = one_sample_scene((5.0, 2.0, 4.5), "phong", ambient=0.1, diffuse=0.5,
                          specular=0.8, shininess=2.0)
    img = R.render(sc, ramp(0.1), (0, 0, 0), (1, 1, 1))
    c = np.array(PH_C0) * (0.1 + 0.5 * 0.6) + 0.8 * 0.9
    np.testing.assert_allclose(img[0, 0, :3], 0.5 * c, rtol=1e-12)


def test_exact_shading_one_sample():
    # Light at (-0.35, 2, 0.5), step 0.6 toward the sample at x = 2: light samples at
    # x = 0.25, 0.85, 1.45 (s = 0.6, 1.2, 1.8 < 2.35; s_0 is outside): T = (0.5^0.6)^3.
    sc = one_sample_scene((-0.35, 2.0, 0.5), "exact", light_step=0.6)
    img = R.render(sc, np.full((2, 5, 5), 0.4), (0, 0, 0), (1, 1, 1))
    T = 0.5 ** 1.8
    c = np.array(PH_C0) * (0.2 + 0.8 * T)
    np.testing.assert_allclose(img[0, 0], [*(0.5 * c), 0.5], rtol=1e-12)


def test_gradient_matches_numpy_conventions():
    # Linear field on a non-unit spacing: exact everywhere, edges included.
    nz, ny, nx = 4, 5, 6
    sx, sy, sz = 0.5, 2.0, 1.5
    z, y, x = np.meshgrid(np.arange(nz) * sz, np.arange(ny) * sy, np.arange(nx) * sx, indexing="ij")
    f = R.Field(2 * x + 3 * y - z, (1.0, -2.0, 0.5), (sx, sy, sz))
    pts = np.array([[1.0, -2.0, 0.5], [2.1, 3.3, 2.0], [3.5, 6.0, 5.0]])
    np.testing.assert_allclose(f.gradient(pts), [[2, 3, -1]] * 3, atol=1e-13)
    # x^2 on unit spacing: one-sided first order at the ends, central inside.
    q = np.broadcast_to(np.arange(5.0) ** 2, (2, 2, 5))
    g = R.Field(q).gradient(np.array([[0.0, 0, 0], [2.0, 0, 0], [4.0, 0, 0], [0.5, 0, 0]]))
    np.testing.assert_allclose(g[:, 0], [1.0, 4.0, 7.0, 0.5 * (1.0 + 2.0)], atol=1e-13)
    np.testing.assert_allclose(g[:, 1:], 0.0, atol=1e-13)


# ---------------------------------------------------------------------------
# Shadow volume


def blob_scene(res, shading="shadow"):
    pts = [[0.0, 0, 0, 0, 0], [0.3, 0.9, 0.5, 0.1, 0.08], [1.0, 1, 1, 1, 0.7]]
    return R.make_scene(points=pts, position=(30.0, 20.0, 26.0), look_at=(5.5, 5.5, 5.5),
                        fov=40.0, width=20, height=20, step=0.5, light=(-8.0, 18.0, 4.0),
                        resolution=res, shading=shading, range=None)


def blob():
    z, y, x = np.mgrid[0:12, 0:12, 0:12].astype(float)
    return np.exp(-((x - 5.0) ** 2 + (y - 6.0) ** 2 + (z - 5.5) ** 2) / 12.0) + 0.3 * np.exp(
        -((x - 9.0) ** 2 + (y - 2.0) ** 2 + (z - 8.0) ** 2) / 4.0)


def test_interp_grid_reproduces_linear_and_vertices():
    lo, hi = np.array([1.0, -1.0, 2.0]), np.array([4.0, 3.0, 3.5])
    V = R.grid_vertices((4, 6, 3), lo, hi)
    assert V.shape == (3, 6, 4, 3)
    np.testing.assert_array_equal(V[0, 0, 0], lo)
    np.testing.assert_array_equal(V[-1, -1, -1], hi)
    np.testing.assert_allclose(V[1, 2, 3], [4.0, 0.6, 2.75])
    lin = lambda p: 0.3 + p[..., 0] - 2 * p[..., 1] + 0.5 * p[..., 2]
    grid = lin(V)
    p = lo + (hi - lo) * np.random.default_rng(0).random((50, 3))
    np.testing.assert_allclose(R.interp_grid(grid, lo, hi, p), lin(p), atol=1e-13)


def test_shadow_grid_holds_closed_form_t():
    # A homogeneous slab (x in [0, 8], y and z in [0, 20]), the light beside its x = 0
    # face: the light ray to a vertex enters by that face, so its samples are counted
    # by hand (_slab_count) and T = (1 - a')^n at each vertex of a grid over a box.
    ls, a = 0.6, 0.25
    field = R.Field(np.full((21, 21, 9), 0.7))
    tf = R.RefTF(tuple(map(tuple, const_tf(a=a))), (0.0, 1.0), 1.0)
    L = (-2.35, 10.0, 10.0)
    lo, hi = (1.0, 4.0, 5.0), (7.0, 16.0, 15.0)
    g = R.shadow_grid(field, tf, L, ls, (4, 5, 3), lo, hi)
    assert g.shape == (3, 5, 4)                          # (H, W, L)
    q = 1 - corrected(a, ls, 1.0)
    counts = set()
    for k, z in enumerate((5.0, 10.0, 15.0)):
        for j, y in enumerate((4.0, 7.0, 10.0, 13.0, 16.0)):
            for i, x in enumerate((1.0, 3.0, 5.0, 7.0)):
                n = _slab_count(L, (x, y, z), ls, 0.0, 8.0)
                counts.add(n)
                np.testing.assert_allclose(g[k, j, i], q ** n, rtol=1e-13)
    assert len(counts) >= 8                              # T varies over the grid


def _t_one_sample(v, ls=0.6):
    """Closed-form T at v for one_sample_scene's light (-0.35, 2, 0.5): a constant
    field of a = 0.5 on x in [0, 4], y in [0, 4], z in [0, 1]; the light ray to v
    (y = 2, z in [0, 1]) is inside the volume where x >= 0."""
    n = _slab_count((-0.35, 2.0, 0.5), v, ls, 0.0, 4.0)
    return (1 - corrected(0.5, ls, 1.0)) ** n


def test_shadow_shading_interpolates_the_grid_closed_form():
    # One view sample at (2.5, 2, 0.5) (camera at x = 2.5): `shadow` reads T
    # trilinearly from the L x W x H grid of the box that holds the sample.
    ls = 0.6
    vol = np.full((2, 5, 5), 0.4)

    def pixel(T):
        c = np.array(PH_C0) * (0.2 + 0.8 * T)
        return [*(0.5 * c), 0.5]

    def scene(res):
        return R.make_scene(points=const_tf(PH_C0, 0.5), position=(2.5, 2.0, -0.5),
                            look_at=(2.5, 2.0, 4.0), width=1, height=1, step=1.0,
                            unit_distance=1.0, light=(-0.35, 2.0, 0.5), light_step=ls,
                            shading="shadow", resolution=res)

    T = {(x, z): _t_one_sample((x, 2.0, z)) for x in (2.0, 2.5, 3.0, 4.0) for z in (0.0, 0.5, 1.0)}
    # One box, 3 x 5 x 2 vertices: x = 0, 2, 4 (weights 0.75, 0.25), z = 0, 1 (0.5, 0.5).
    one = R.render(scene((3, 5, 2)), vol, (0, 0, 0), (1, 1, 1))
    t1 = 0.5 * (0.75 * (T[2, 0] + T[2, 1]) + 0.25 * (T[4, 0] + T[4, 1]))
    np.testing.assert_allclose(one[0, 0], pixel(t1), rtol=1e-12)
    # Two boxes split at x = 2: the sample's box [2, 4] has x = 2, 3, 4 (weights 0.5, 0.5).
    two = R.render(scene((3, 5, 2)), vol, (0, 0, 0), (1, 1, 1),
                   shadow_boxes=[((0, 0, 0), (2, 4, 1)), ((2, 0, 0), (4, 4, 1))])
    t2 = 0.5 * (0.5 * (T[2, 0] + T[2, 1]) + 0.5 * (T[3, 0] + T[3, 1]))
    np.testing.assert_allclose(two[0, 0], pixel(t2), rtol=1e-12)
    # A grid with a vertex at the sample gives exact T there; exact shading too.
    fine = R.render(scene((9, 5, 3)), vol, (0, 0, 0), (1, 1, 1))
    exact = R.render(scene((3, 5, 2)), vol, (0, 0, 0), (1, 1, 1), shading="exact")
    np.testing.assert_allclose(fine[0, 0], pixel(T[2.5, 0.5]), rtol=1e-12)
    np.testing.assert_allclose(exact[0, 0], pixel(T[2.5, 0.5]), rtol=1e-12)
    # The three T differ, so each check above tells the grids apart.
    assert min(abs(t1 - t2), abs(t1 - T[2.5, 0.5]), abs(t2 - T[2.5, 0.5])) > 1e-3, (t1, t2, T)


def test_shadow_converges_to_exact():
    # Convergence of `shadow` to `exact` with the grid's resolution (MODEL.md 6):
    # a property of the model, checked on the reference's own two modes, whose
    # pieces the closed forms above pin down.
    vol = blob()
    exact = R.render(blob_scene((2, 2, 2), "exact"), vol, (0, 0, 0), (1, 1, 1))
    assert exact[..., 3].max() > 0.5
    errs = []
    for r in (4, 8, 16, 32):
        img = R.render(blob_scene((r, r, r)), vol, (0, 0, 0), (1, 1, 1))
        m = R.metrics(img, exact)
        errs.append(m["rmse"])
        assert m["max_alpha_diff"] < 1e-14        # shadows change colour only
    assert all(b < a for a, b in zip(errs, errs[1:])), errs
    assert errs[-1] < 0.1 * errs[0], errs


def test_shadow_boxes_must_cover():
    with pytest.raises(ValueError):
        R.render(blob_scene((4, 4, 4)), blob(), (0, 0, 0), (1, 1, 1),
                 shadow_boxes=[((0, 0, 0), (5.5, 11, 11))])


# ---------------------------------------------------------------------------
# Metrics


def test_metrics():
    a = np.zeros((4, 5, 4))
    assert R.metrics(a, a) == {"rmse": 0.0, "psnr": math.inf, "max_alpha_diff": 0.0}
    b = a.copy()
    b[..., :3] = 0.1
    b[1, 2, 3] = 0.25
    m = R.metrics(b, a)
    assert m["rmse"] == pytest.approx(0.1, rel=1e-12)
    assert m["psnr"] == pytest.approx(20.0, rel=1e-12)
    assert m["max_alpha_diff"] == 0.25
