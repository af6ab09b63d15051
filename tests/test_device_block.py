"""The block's macrocell ranges (device_block._macro_reduce, and the
device's, cl/macrocells.cl) against a brute-force loop over every
macrocell's vertex box (MACRO + 1 vertices a side, neighbours sharing a
plane, the last one cut at the volume's edge)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from miniapp.device_block import (MACRO, _macro_reduce, fold_ranges, macrocell_ranges,
                                  opacity_points, opaque_between, tf_table, u_bounds)


def brute(values, fn):
    def spans(n):
        return [(s, min(s + MACRO, n - 1) + 1) for s in range(0, max(n - 1, 1), MACRO)]
    sz, sy, sx = (spans(n) for n in values.shape)
    out = np.empty((len(sz), len(sy), len(sx)), values.dtype)
    for (k, (z0, z1)), (j, (y0, y1)), (i, (x0, x1)) in itertools.product(
            enumerate(sz), enumerate(sy), enumerate(sx)):
        box = values[z0:z1, y0:y1, x0:x1]
        with np.errstate(invalid="ignore"):
            out[k, j, i] = fn.reduce(box, axis=None)
    return out


@pytest.mark.parametrize("shape", [(1, 1, 1), (2, 9, 1), (9, 17, 16), (20, 8, 33), (17, 18, 25)])
@pytest.mark.parametrize("fn", [np.fmin, np.fmax])
def test_macrocell_ranges_match_a_loop_over_every_macrocell(shape, fn):
    rng = np.random.default_rng(sum(shape))
    v = rng.normal(size=shape).astype(np.float32)
    v.flat[rng.choice(v.size, size=max(1, v.size // 7), replace=False)] = np.nan
    v.flat[rng.choice(v.size, size=max(1, v.size // 50), replace=False)] = np.inf
    if v.size > 300:                      # one macrocell of NaN only: NaN stays
        v[:MACRO + 1, :MACRO + 1, :MACRO + 1] = np.nan
    want = brute(v, fn)
    got = _macro_reduce(v, fn)
    np.testing.assert_array_equal(got, want)
    if v.size > 300:
        assert np.isnan(got[0, 0, 0])


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_fold_ranges_shares_its_takes_between_min_and_max(axis):
    """fold_ranges with fmin and fmax at once (visible_vertices' first
    pass): each output slice is the NaN-ignoring least and greatest over
    its inclusive range, ranges overlapping and of several widths, the
    same as a loop over each range's slices."""
    rng = np.random.default_rng(11 + axis)
    v = rng.normal(size=(13, 11, 12)).astype(np.float32)
    v.flat[rng.choice(v.size, size=v.size // 5, replace=False)] = np.nan
    v[(slice(None),) * axis + (slice(4, 6),)] = np.nan    # a range of NaN only: NaN stays
    n = v.shape[axis]
    first = np.array([0, 0, 2, 4, 3, n - 1, 5])
    last = np.array([0, 3, 7, 5, n - 1, n - 1, 5])
    lo, hi = fold_ranges(v, axis, first, last, np.fmin, np.fmax)
    only_lo, = fold_ranges(v, axis, first, last, np.fmin)
    with np.errstate(invalid="ignore"):
        for fn, got in ((np.fmin, lo), (np.fmax, hi), (np.fmin, only_lo)):
            want = np.stack([fn.reduce(np.take(v, np.arange(f, l + 1), axis=axis), axis=axis)
                             for f, l in zip(first, last)], axis=axis)
            np.testing.assert_array_equal(got, want)
    assert np.isnan(np.take(lo, 3, axis=axis)).all()
    assert not np.isnan(np.take(hi, 2, axis=axis)).all()


@pytest.mark.parametrize("shape", [(1, 1, 1), (2, 9, 1), (9, 17, 16), (20, 8, 33), (17, 18, 25)])
def test_device_macrocell_ranges_match_the_loop(device, shape):
    """The ranges DeviceBlock.upload uses, made on the device: the loop's
    numbers exactly, NaN ignored (NaN where a macrocell has only NaN), Inf
    kept, -0.0 and 0.0 alike."""
    rng = np.random.default_rng(3 + sum(shape))
    v = rng.normal(size=shape).astype(np.float32)
    v.flat[rng.choice(v.size, size=max(1, v.size // 7), replace=False)] = np.nan
    v.flat[rng.choice(v.size, size=max(1, v.size // 50), replace=False)] = np.inf
    v.flat[rng.choice(v.size, size=max(1, v.size // 50), replace=False)] = -np.inf
    if v.size > 300:
        v[:MACRO + 1, :MACRO + 1, :MACRO + 1] = np.nan
        v[-1, -1, -1] = -0.0
    got = macrocell_ranges(device, device.buffer(v), v.shape[::-1])
    assert got.shape == brute(v, np.fmin).shape + (2,)
    np.testing.assert_array_equal(got[..., 0], brute(v, np.fmin))
    np.testing.assert_array_equal(got[..., 1], brute(v, np.fmax))
    if v.size > 300:
        assert np.isnan(got[0, 0, 0]).all()


# ---------------------------------------------------------------------------
# shadow.skip_hidden: the vertices a visible sample may read (shadow/local.py
# visible_vertices), held against the float64 model's opacity at points
# sampled densely in every shadow cell of every block.

def _sparse_field(shape=(21, 18, 25)):
    nz, ny, nx = shape
    z, y, x = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    v = np.exp(-((x - 6.0) ** 2 + (y - 5.0) ** 2 + (z - 14.0) ** 2) / 8.0)
    v += 0.8 * np.exp(-((x - 19.0) ** 2 + (y - 12.0) ** 2 + (z - 4.0) ** 2) / 5.0)
    return v.astype(np.float32)


@pytest.mark.parametrize("blocks", [(1, 1, 1), (2, 2, 1), (1, 2, 3)])
@pytest.mark.parametrize("res", [(9, 7, 8), (17, 17, 17)])
def test_visible_vertices_hold_every_cell_a_visible_sample_reads(device, blocks, res):
    import reference as ref
    from blocks import blocks_of
    from miniapp.device_block import DeviceBlock
    from miniapp.scene import TransferFunction
    from miniapp.shadow.local import visible_vertices
    vol = _sparse_field()
    origin, spacing = (-2.0, 1.0, 0.5), (1.0, 0.75, 1.25)
    points = ((0.0, 0, 0, 0, 0), (0.3, 1, 1, 1, 0.0), (1.0, 1, 1, 1, 0.8))
    tf = TransferFunction((0.0, 1.0), None, points)
    field = ref.Field(vol, origin, spacing)
    _, parts = blocks_of(vol, blocks, origin, spacing)
    rng = np.random.default_rng(7)
    L, W, H = res
    hidden = 0
    for b in parts:
        db = DeviceBlock.upload(device, b, tf, (0.0, 1.0))
        need = visible_vertices(db, res, exchanged=False).reshape(H, W, L).astype(bool)
        lo, hi = b.bounds()
        h = (hi - lo) / (np.array(res) - 1)
        # 40 points in every shadow cell, plus its corners and face centres.
        cells = np.stack(np.meshgrid(np.arange(L - 1), np.arange(W - 1), np.arange(H - 1),
                                     indexing="ij"), -1).reshape(-1, 3)
        frac = np.concatenate([rng.uniform(0, 1, (40, 3)),
                               np.array(list(itertools.product((0, 1), repeat=3)), float),
                               np.array([[.5, .5, 0], [.5, .5, 1], [0, .5, .5], [1, .5, .5]])])
        pts = lo + (cells[:, None, :] + frac[None]) * h
        vals, inside = field.value(pts.reshape(-1, 3))
        _, a = ref.tf_lookup(ref.scalar_to_u(vals, (0.0, 1.0)), points)
        seen = (np.nan_to_num(a) > 0).reshape(len(cells), -1).any(axis=1)
        for (i, j, k) in cells[seen]:
            assert need[k:k + 2, j:j + 2, i:i + 2].all(), (b.lo, (i, j, k))
        hidden += int((~need).sum())
        # P ranks: the faces are always computed (the other ranks read them).
        faces = visible_vertices(db, res, exchanged=True).reshape(H, W, L).astype(bool)
        assert faces[0].all() and faces[-1].all() and faces[:, 0].all() and faces[:, :, -1].all()
        assert (faces >= need).all()
    assert hidden > 0                     # a sparse field: something is skipped


def test_new_transfer_function_reuses_the_ranges(device):
    """A new transfer function for the same values (RenderState.update):
    the macrocell ranges are not made again, and the occupancy made from
    them is the host's (device_block.occupancy) for the new function."""
    import pyopencl as cl
    from mpi4py import MPI
    from miniapp import pipeline
    from miniapp.device_block import macrocell_shape, occupancy, opacity_points
    from miniapp.scene import load_scene
    from miniapp.timing import PhaseTimer
    default = pipeline.__file__.replace("miniapp/pipeline.py", "inputs/default.toml")
    base = ["camera.width=32", "camera.height=32", "render.shading=none"]
    sc = load_scene(default, base)
    p = pipeline.plan(sc, MPI.COMM_SELF, pipeline.RunOptions(opened=device))
    block, whole = pipeline._load(p)
    st = pipeline.RenderState(MPI.COMM_SELF, sc, p.cl_device, opened=device)
    st.load(p.decomp, block, whole)
    st.prepare(PhaseTimer(0))
    first = st.db.ranges
    points = "[[0,0,0,0,0],[0.55,0,0,0,0],[0.6,1,0.5,0.2,0.8],[1,1,1,1,0.9]]"
    st.update(load_scene(default, [*base, f"transfer_function.points={points}"]))
    st.prepare(PhaseTimer(0))
    assert st.built == ("occupancy", "renderer") and st.db.ranges is first
    got = np.empty(macrocell_shape(block.held)[::-1], np.uint8)
    cl.enqueue_copy(device.queue, got, st.db.occ)
    device.queue.finish()
    tf = st.scene.transfer_function
    want = occupancy(block.values, opacity_points(tf.points, tf.table), st.tf_range())
    np.testing.assert_array_equal(got, want)
    assert 0 < want.mean() < 1


@pytest.mark.parametrize("shape", [(1, 1, 1), (3, 5, 4), (4, 8, 9), (7, 2, 13)])
def test_super_occupancy_is_any_over_each_block_of_macrocells(shape):
    """The coarse level of the skipping: a super-macrocell is occupied
    exactly where one of its SUPER^3 macrocells is (the last ones cut at the
    grid's edge)."""
    from miniapp.device_block import SUPER, super_occupancy
    rng = np.random.default_rng(sum(shape))
    occ = (rng.random(shape) < 0.08).astype(np.uint8)
    got = super_occupancy(occ)
    want = np.zeros([-(-n // SUPER) for n in shape], np.uint8)
    for k, j, i in itertools.product(*(range(n) for n in want.shape)):
        want[k, j, i] = occ[k * SUPER:(k + 1) * SUPER, j * SUPER:(j + 1) * SUPER,
                            i * SUPER:(i + 1) * SUPER].max()
    np.testing.assert_array_equal(got, want)
    assert got.dtype == np.uint8


def test_lights_upload_refuses_a_scene_without_lights(device):
    """The kernels read light 0 unconditionally (render_lanes peels it out
    of the lights' loop), so an empty light list is refused up front, with
    the reason, rather than read out of bounds."""
    from miniapp import pipeline
    from miniapp.device_block import DeviceBlock, DeviceLights
    from miniapp.scene import load_scene
    from blocks import whole_block
    default = pipeline.__file__.replace("miniapp/pipeline.py", "inputs/default.toml")
    sc = load_scene(default, ["camera.width=8", "camera.height=8"])
    vol = np.linspace(0.0, 1.0, 5 * 6 * 7, dtype=np.float32).reshape(7, 6, 5)
    db = DeviceBlock.upload(device, whole_block(vol), sc.transfer_function, (0.0, 1.0), True)
    with pytest.raises(ValueError, match="at least one light"):
        DeviceLights.upload(device, (), db)
    assert DeviceLights.upload(device, sc.lights, db).count == len(sc.lights) >= 1


def _lerp32(a, b, f, fused):
    """float32 mad(f, b - a, a) (cl/common.h LERP's order), fused (the
    product and sum rounded once: float64 holds the product exactly) or
    not: a model of float32 arithmetic, not of the kernel's code."""
    d = (b - a).astype(np.float32)
    if fused:
        return (f.astype(np.float64) * d + a).astype(np.float32)
    return ((f * d).astype(np.float32) + a).astype(np.float32)


@pytest.mark.parametrize("fused", [False, True])
def test_u_bounds_hold_every_float32_trilinear_sample(fused):
    """device_block.u_bounds: the u a kernel computes in float32 for a
    trilinear sample of eight corners (three levels of lerps, then (s -
    smin) / srange with both rounded to float32) lies in the bounds of
    the corners' value range, for corners of mixed signs and magnitudes
    (where a lerp's rounding carries a sample out of its corners' range) and
    fractions at 0, 1 and one ulp from them.  Without the widening, some of
    these samples fall outside the range's exact u: the test needs it."""
    rng = np.random.default_rng(5)
    n = 100000
    mixed = rng.choice([-1.0, 1.0], (n, 8)) * 10.0 ** rng.uniform(-3, 10, (n, 8))
    near = 1000.0 + rng.random((n, 8))                       # a range far from 0
    special = np.array([0.0, 1.0, 1.0 - 2.0 ** -24, 2.0 ** -24])
    f = np.where(rng.random((2 * n, 3)) < 0.5, rng.choice(special, (2 * n, 3)),
                 rng.random((2 * n, 3))).astype(np.float32)
    c = np.concatenate([mixed, near]).astype(np.float32)
    x = [_lerp32(c[:, 2 * k], c[:, 2 * k + 1], f[:, 0], fused) for k in range(4)]
    y = [_lerp32(x[0], x[1], f[:, 1], fused), _lerp32(x[2], x[3], f[:, 1], fused)]
    s = _lerp32(y[0], y[1], f[:, 2], fused)
    vmin, vmax = c.min(axis=1), c.max(axis=1)
    outside_exact = 0
    for smin, smax in [(0.0, 1.0), (1000.0, 1001.0), (1000.25, 1000.75), (-1e6, 3e6), (0.0, 1e10)]:
        # cl/common.h tf_u: (s - smin) clamped to [0, srange], divided by it
        # (the kernels' product and correction round as the division)
        d = np.float32(smax - smin)
        x = np.clip((s - np.float32(smin)).astype(np.float32), np.float32(0), d)
        u32 = (x / d).astype(np.float32)
        umin, umax = u_bounds(vmin, vmax, (smin, smax))
        assert ((u32 >= umin) & (u32 <= umax)).all(), (smin, smax)
        lo = np.clip((vmin.astype(np.float64) - smin) / (smax - smin), 0.0, 1.0)
        hi = np.clip((vmax.astype(np.float64) - smin) / (smax - smin), 0.0, 1.0)
        outside_exact += int(((u32 < lo) | (u32 > hi)).sum())
    assert outside_exact > 100


def test_opacity_points_are_what_the_kernels_evaluate():
    """device_block.opacity_points: with the table, a value between the
    last transparent entry and the function's first opaque point has
    opacity (the table interpolates its entries), where the exact function
    has none; a value one float32 ulp below a jump, whose float32 u rounds
    onto the jump's point, may be opaque.  opaque_between says so."""
    points = ((0.0, 1, 1, 1, 0.0), (0.5, 1, 1, 1, 0.0), (1.0, 1, 1, 1, 0.8))
    band = 0.49                                    # between entries 7/15 and 8/15 of 16
    assert not opaque_between(band, band, opacity_points(points), (0.0, 1.0))
    assert opaque_between(band, band, opacity_points(points, 16), (0.0, 1.0))
    assert not opaque_between(0.46, 0.46, opacity_points(points, 16), (0.0, 1.0))
    table = tf_table(points, 16)[3::4]
    assert table[7] == 0.0 and table[8] > 0.0      # the entries the band lies between
    jump = ((0.0, 1, 1, 1, 0.0), (7 / 255, 1, 1, 1, 0.0), (7 / 255, 1, 1, 1, 0.5), (1.0, 1, 1, 1, 0.5))
    below = np.nextafter(np.float32(7.0), np.float32(0.0))
    u32 = (below - np.float32(0.0)) * np.float32(1.0 / 255.0)
    assert u32 >= np.float32(7 / 255) and float(below) / 255.0 < 7 / 255   # float32 rounds up
    assert opaque_between(below, below, opacity_points(jump), (0.0, 255.0))
    assert not opaque_between(np.float32(6.9), np.float32(6.9), opacity_points(jump), (0.0, 255.0))
