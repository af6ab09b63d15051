"""The arithmetic of the shared device functions (miniapp/cl/common.h), each
held in isolation against float64 numpy, and the kernels that use them held
against tests/reference.py on the hard cases (docs/numerics.md).

tests/cl/probe.cl exposes common.h's inline functions as tiny kernels; it is
built here with the header inlined, as Device.kernel does.  Every expected
value is a float64 closed form evaluated on the float32 inputs the kernel
saw (so input rounding is not counted as kernel error), or the float64
reference; never a copy of the kernel.

Set MINIAPP_NUMERICS_REPORT=path.json to write the measured errors.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pyopencl as cl
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from miniapp.device import CL_DIR
from miniapp.kernels import f4 as _f4
from miniapp.kernels import grid_struct, light_struct, tf_struct, volume_struct

from blocks import OneBlock, blocks_of, whole_block

try:
    from tests import reference as R
except ImportError:                     # tests/ on sys.path, not a package
    import reference as R

PROBE = Path(__file__).resolve().parent / "cl" / "probe.cl"
U = 2.0 ** -24                          # float32 unit roundoff
F32 = np.float32
HEADER = (CL_DIR / "common.h").read_text()
ERT_TAU = float(re.search(r"#define ERT_TAU\s+([0-9.eE+-]+)f", HEADER).group(1))
ERT_T = math.exp(-ERT_TAU)              # transmittance at which a ray stops (1e-6)

MEASURED: dict[str, float] = {}


def measured(key: str, value) -> None:
    """Record the largest value seen under key (for docs/numerics.md)."""
    v = float(value)
    MEASURED[key] = max(MEASURED.get(key, 0.0), v)


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    path = os.environ.get("MINIAPP_NUMERICS_REPORT")
    if path:
        Path(path).write_text(json.dumps(dict(sorted(MEASURED.items())), indent=1) + "\n")


# ---------------------------------------------------------------------------
# The probe program


class Probe:
    NAMES = ("p_opacity", "p_accumulate", "p_accumulate_seq", "p_clip", "p_owns",
             "p_view_samples", "p_shadow_vertex", "p_sample", "p_tf", "p_light", "p_math",
             "p_math_neg", "p_pown")

    def __init__(self, dev):
        src = PROBE.read_text()
        assert '#include "common.h"' in src
        self.dev = dev
        self.prg = cl.Program(dev.context, src.replace('#include "common.h"', HEADER)).build()
        self.k = {n: cl.Kernel(self.prg, n) for n in self.NAMES}

    def inp(self, a):
        return self.dev.buffer(np.ascontiguousarray(a))

    def call(self, name, gws, args, outs):
        bufs = [self.dev.empty(n * np.dtype(dt).itemsize) for n, dt in outs]
        self.k[name](self.dev.queue, gws, None, *args, *bufs)
        res = []
        for (n, dt), b in zip(outs, bufs):
            h = np.empty(n, dt)
            cl.enqueue_copy(self.dev.queue, h, b)
            res.append(h)
        self.dev.queue.finish()
        return res

    # -- one wrapper per probe --------------------------------------------
    def math(self, x):
        x = np.ascontiguousarray(x, F32).ravel()
        n = x.size
        return self.call("p_math", (n,), [self.inp(x)], [(n, F32)] * 3)

    def math_neg(self, x):
        x = np.ascontiguousarray(x, F32).ravel()
        n = x.size
        return self.call("p_math_neg", (n,), [self.inp(x)], [(n, F32)] * 2)

    def pown(self, x, n):
        x = np.ascontiguousarray(x, F32).ravel()
        return self.call("p_pown", (x.size,), [self.inp(x), np.int32(n)], [(x.size, F32)])[0]

    def opacity(self, a, r):
        a, r = np.broadcast_arrays(np.asarray(a, F32), np.asarray(r, F32))
        n = a.size
        tau, ap = self.call("p_opacity", (n,), [self.inp(a.ravel()), self.inp(r.ravel())],
                            [(n, F32), (n, F32)])
        return tau.reshape(a.shape), ap.reshape(a.shape)

    def accumulate(self, a, r, n, ert):
        a, r, n = (np.ascontiguousarray(x).ravel() for x in
                   np.broadcast_arrays(np.asarray(a, F32), np.asarray(r, F32),
                                       np.asarray(n, np.int32)))
        m = a.size
        return self.call("p_accumulate", (m,),
                         [self.inp(a), self.inp(r), self.inp(n), np.int32(ert)],
                         [(m, F32), (m, F32), (m, F32), (m, np.int32)])

    def accumulate_seq(self, a, r):
        a = np.asarray(a, F32)
        n, m = a.shape
        return self.call("p_accumulate_seq", (n,), [self.inp(a.ravel()), np.int32(m), F32(r)],
                         [(n, F32), (n, F32)])

    def clip(self, o, d, lo, hi):
        o = np.asarray(o, F32).reshape(-1, 3)
        d = np.asarray(d, F32).reshape(-1, 3)
        n = len(o)
        hit, t0, t1 = self.call("p_clip", (n,), [self.inp(o), self.inp(d), _f4(lo), _f4(hi)],
                                [(n, np.int32), (n, F32), (n, F32)])
        return hit, t0, t1

    def owns(self, block, g, d):
        g = np.asarray(g, F32).reshape(-1, 3)
        d = np.broadcast_to(np.asarray(d, F32), g.shape).copy()
        (out,) = self.call("p_owns", (len(g),), [vol_struct(block), self.inp(g), self.inp(d)],
                           [(len(g), np.int32)])
        return out

    def view_samples(self, o, d, step, K, origin, spacing):
        o = np.asarray(o, F32).reshape(-1, 3)
        d = np.asarray(d, F32).reshape(-1, 3)
        n = len(o)
        v = volume_struct((2, 2, 2), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), origin, spacing)
        (g,) = self.call("p_view_samples", (n, K),
                         [self.inp(o), self.inp(d), F32(step), np.int32(K), v], [(3 * n * K, F32)])
        return g.reshape(n * K, 3)

    def shadow_vertices(self, res, lo, hi):
        """(H, W, L, 3) world positions of a shadow grid's vertices."""
        L, W, H = res
        (x,) = self.call("p_shadow_vertex", (L, W, H), [grid_struct(res, lo, hi)],
                         [(3 * L * W * H, F32)])
        return x.reshape(H, W, L, 3)

    def sample(self, block, g):
        g = np.asarray(g, F32).reshape(-1, 3)
        (out,) = self.call("p_sample", (len(g),),
                           [self.inp(block.values.astype(F32)), vol_struct(block), self.inp(g)],
                           [(len(g), F32)])
        return out

    def tf(self, points, srange, s):
        s = np.asarray(s, F32).ravel()
        (out,) = self.call("p_tf", (len(s),), [*tf_args(self, points, srange), self.inp(s)],
                           [(4 * len(s), F32)])
        return out.reshape(-1, 4)

    def light(self, block, points, srange, light, step, r, x):
        x = np.asarray(x, F32).reshape(-1, 3)
        (T,) = self.call("p_light", (len(x),),
                         [self.inp(block.values.astype(F32)), vol_struct(block),
                          *tf_args(self, points, srange), point_light(light, step, r),
                          self.inp(x)], [(len(x), F32)])
        return T


def point_light(position, step, r):
    from miniapp.scene import Light
    return light_struct(Light(tuple(map(float, position)), float(step)), r, ((0, 0, 0), (1, 1, 1)))


def vol_struct(b):
    return volume_struct(b.held, b.ghost_lo, b.lo, b.hi, b.closed(), b.origin, b.spacing)


def tf_args(probe, points, srange):
    return [probe.inp(np.asarray(points, F32).ravel()), tf_struct(len(points), srange)]


@pytest.fixture(scope="module")
def probe(device):
    return Probe(device)


# ---------------------------------------------------------------------------
# Scenes and blocks


PTS = [[0.0, 0.2, 0.3, 0.8, 0.1],
       [0.3, 0.9, 0.5, 0.1, 0.05],
       [1.0, 1.0, 1.0, 1.0, 0.6]]


def smooth_field(shape=(16, 16, 16)):
    """A smooth field in [0, 1], numpy shape (nz, ny, nx), float32."""
    nz, ny, nx = shape
    z, y, x = np.meshgrid(np.linspace(0, 1, nz), np.linspace(0, 1, ny), np.linspace(0, 1, nx),
                          indexing="ij")
    return (0.5 + 0.25 * np.sin(5 * x + 1) * np.cos(4 * y) + 0.25 * np.sin(3 * z + 2 * x)).astype(F32)


def scene(**kw):
    kw.setdefault("points", PTS)
    kw.setdefault("look_at", (7.5, 7.5, 7.5))
    return R.make_scene(**kw)


# ---------------------------------------------------------------------------
# 1. Opacity correction: tau = -(ds/unit) log1p(-a), a' = -expm1(-tau)


A_GRID = np.array([1e-8, 1e-7, 1e-6, 1e-4, 1e-2, 0.3, 0.5, 0.9, 0.999, 0.999999], F32)
R_GRID = np.logspace(-6, 6, 25).astype(F32)


def test_opacity_exact_at_zero_and_one(probe):
    r = np.concatenate([R_GRID, F32([1.0])])
    tau, ap = probe.opacity(np.zeros_like(r), r)
    assert np.all(tau == 0.0) and np.all(ap == 0.0)
    tau, ap = probe.opacity(np.ones_like(r), r)
    assert np.all(np.isposinf(tau)) and np.all(ap == 1.0)


def test_opacity_relative_accuracy(probe):
    a, r = np.meshgrid(A_GRID, R_GRID, indexing="ij")
    tau, ap = probe.opacity(a, r)
    a64, r64 = a.astype(np.float64), r.astype(np.float64)
    tau64 = -r64 * np.log1p(-a64)
    ap64 = -np.expm1(-tau64)
    rel_tau = np.abs(tau - tau64) / tau64
    rel_ap = np.abs(ap - ap64) / ap64
    measured("opacity.tau.rel", rel_tau.max())
    measured("opacity.a'.rel", rel_ap.max())
    assert rel_tau.max() <= 8 * U, rel_tau.max()
    assert rel_ap.max() <= 8 * U, rel_ap.max()
    assert np.all((ap >= 0) & (ap <= 1))
    # r = 1 gives back a itself.
    one = r == 1.0
    assert np.all(np.abs(ap[one] - a[one]) <= 8 * U * a[one])
    # The float64 closed form 1 - (1 - a)^r is the same function (where it is
    # well conditioned) ...
    naive64 = 1.0 - np.power(1.0 - a64, r64)
    ok = a64 >= 1e-4
    np.testing.assert_allclose(naive64[ok], ap64[ok], rtol=1e-6)
    # ... and in float32 it loses everything for tiny a (why the kernel does not use it).
    naive32 = (F32(1) - np.power(F32(1) - a, r)).astype(np.float64)
    rel_naive = np.abs(naive32 - ap64) / ap64
    measured("opacity.naive_f32.rel", rel_naive.max())
    assert rel_naive[A_GRID == F32(1e-8)].min() == 1.0    # 1 - a rounds to 1: a' = 0


# ---------------------------------------------------------------------------
# 2. Light transmittance: Kahan sum of optical depths, T = exp(-tau)


def closed_T(a, r, n):
    """(1 - a')^n = exp(n r log1p(-a)) in float64, on float32 a and r."""
    a = np.asarray(a, F32).astype(np.float64)
    r = np.asarray(r, F32).astype(np.float64)
    n = np.asarray(n, np.float64)
    with np.errstate(divide="ignore"):
        tau = np.atleast_1d(-n * r * np.log1p(-a))
    return np.exp(-tau), tau


@pytest.mark.parametrize("r", [1e-3, 1.0, 10.0, 1e3])
def test_ten_thousand_thin_samples(probe, r):
    a, n = 1e-6, 10_000
    for ert in (0, 1):
        tau, T, A, used = probe.accumulate(a, r, n, ert)
        T64, tau64 = closed_T(a, r, n)
        assert used[0] == n
        rel_T = abs(T[0] - T64[0]) / T64[0]
        alpha64 = -np.expm1(-tau64[0])
        rel_A = abs(A[0] - alpha64) / alpha64
        measured(f"thin.1e4x1e-6.r={r:g}.T.rel", rel_T)
        measured(f"thin.1e4x1e-6.r={r:g}.alpha.rel", rel_A)
        assert rel_T <= 8 * U * (1 + tau64[0]), rel_T
        assert rel_A <= 8 * U, rel_A
    # The plain float32 forms, for the record: the product of (1 - a') and
    # the alpha recursion of MODEL.md 4 (only the r = 1 case, where a' = a).
    if r == 1.0:
        one_minus = F32(1) - F32(a)
        prod = np.cumprod(np.full(n, one_minus, F32))[-1]
        alpha = F32(0)
        for _ in range(n):
            alpha = F32(alpha + (F32(1) - alpha) * F32(a))
        T64, tau64 = closed_T(a, 1.0, n)
        measured("thin.naive_f32_product.T.rel", abs(float(prod) - T64[0]) / T64[0])
        measured("thin.naive_f32_alpha.alpha.rel",
                 abs(float(alpha) + np.expm1(-tau64[0])) / -np.expm1(-tau64[0]))
    # An uncompensated float32 sum of the same depths (what Kahan is for).
    x = F32(-F32(r) * np.log1p(-np.float64(F32(a))))
    plain = np.cumsum(np.full(n, x, F32), dtype=F32)[-1]
    measured(f"thin.1e4x1e-6.r={r:g}.plain_sum.tau.rel", abs(float(plain) - n * float(x)) / (n * float(x)))


def test_three_nearly_opaque_samples(probe):
    a, r, n = 0.999999, 1.0, 3
    T64, tau64 = closed_T(a, r, n)
    tau, T, A, used = probe.accumulate(a, r, n, 0)
    rel = abs(T[0] - T64[0]) / T64[0]
    measured("opaque.3x0.999999.T.rel", rel)
    assert used[0] == 3 and rel <= 8 * U * (1 + tau64[0]), rel
    # With early ray termination the march stops after two samples (tau =
    # 27.6 > ERT_TAU); what it leaves out is below exp(-ERT_TAU) = 1e-6.
    tau, T, A, used = probe.accumulate(a, r, n, 1)
    assert used[0] == 2
    measured("opaque.3x0.999999.ert.T.abs", abs(T[0] - T64[0]))
    assert abs(T[0] - T64[0]) < ERT_T
    assert abs(A[0] - (1 - T64[0])) < ERT_T


def test_early_termination_is_an_absolute_error(probe):
    a = np.array([0.3, 0.05, 0.6, 0.999, 1.0, 1e-3], F32)
    r = np.array([0.5, 1.0, 2.0, 0.1, 1.0, 7.0], F32)
    n = np.full(a.size, 10_000, np.int32)
    tau, T, A, used = probe.accumulate(a, r, n, 1)
    T64, tau64 = closed_T(a, r, n)
    assert np.all(used < n)                       # every one stopped early
    err_T, err_A = np.abs(T - T64), np.abs(A - (1.0 - T64))
    measured("ert.T.abs", err_T.max())
    measured("ert.alpha.abs", err_A.max())
    # alpha = -expm1(-tau) is also rounded to float32 near 1 (spacing 2^-24 below 1).
    assert np.all(err_T < ERT_T) and np.all(err_A < ERT_T + 4 * U)
    # The relative error of such a T is unbounded: that is why the bound is absolute.
    assert np.all(T >= T64)


# transfer_function.table: the view transmittance is a running float32
# product, T *= 1 - a' (cl/common.h ray_acc_add with TF_TABLE).  Each factor
# is rounded to float32 (absolute 2^-25 near 1) and each product once more,
# so after n samples |T - (1 - a')^n| <= n 2^-23 T at worst (docs/numerics.md
# 2); thin samples carry the first as a bias: a' = 1e-6 is held as 1.0133e-6.


@pytest.fixture(scope="module")
def probe_table(device):
    src = PROBE.read_text().replace('#include "common.h"', HEADER)
    prg = cl.Program(device.context, src).build(options=["-DTF_TABLE=1"])
    return device, cl.Kernel(prg, "p_accumulate_table")


def accumulate_table(probe_table, ap, n, ert):
    dev, k = probe_table
    ap, n = (np.ascontiguousarray(x).ravel() for x in
             np.broadcast_arrays(np.asarray(ap, F32), np.asarray(n, np.int32)))
    m = ap.size
    outs = [dev.empty(4 * m) for _ in range(3)]
    k(dev.queue, (m,), None, dev.buffer(ap), dev.buffer(n), np.int32(ert), *outs)
    res = [np.empty(m, dt) for dt in (F32, F32, np.int32)]
    for h, b in zip(res, outs):
        cl.enqueue_copy(dev.queue, h, b)
    dev.queue.finish()
    return res


@pytest.mark.parametrize("ap", [1e-6, 1e-4, 1e-2, 0.3, 0.999999])
def test_table_path_transmittance_is_a_bounded_product(probe_table, ap):
    n = 10_000 if ap < 0.1 else 20
    T, A, used = accumulate_table(probe_table, ap, n, 0)
    T64 = (1.0 - np.float64(F32(ap))) ** n
    err = abs(float(T[0]) - T64)
    measured(f"table.T.abs.a'={ap:g}", err)
    assert used[0] == n
    # (+ n 2^-149: below FLT_MIN the product is subnormal, absolute spacing 2^-149)
    assert err <= n * 2.0 ** -23 * T64 + n * 2.0 ** -149, err
    assert A[0] == F32(1) - T[0]
    # With early termination it stops once T < 1e-6: what it leaves out is
    # below that.
    T, A, used = accumulate_table(probe_table, ap, n, 1)
    if T64 < ERT_T:
        assert used[0] < n and T[0] < ERT_T and abs(A[0] - (1 - T64)) < ERT_T + 4 * U
    else:
        assert used[0] == n


def test_table_path_opaque_and_clear_samples_are_exact(probe_table):
    T, A, used = accumulate_table(probe_table, [1.0, 0.0, 0.5], [3, 10_000, 1], 0)
    assert T[0] == 0.0 and A[0] == 1.0         # a' = 1 absorbs: T = 0 exactly
    assert T[1] == 1.0 and A[1] == 0.0         # a' = 0 leaves T = 1
    assert T[2] == 0.5 and A[2] == 0.5
    T, A, used = accumulate_table(probe_table, [1.0], [5], 1)
    assert used[0] == 1                         # stops at the opaque sample


_a = st.one_of(st.floats(0.0, 1.0), st.sampled_from([0.0, 1.0, 1e-8, 1e-6, 0.999999]))
_r = st.one_of(st.floats(1e-6, 1e3), st.floats(-6.0, 3.0).map(lambda e: 10.0 ** e))
_n = st.one_of(st.integers(1, 10_000), st.sampled_from([1, 2, 3, 10_000]))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(_a, _r, _n), min_size=1, max_size=64))
def test_transmittance_is_always_in_range(probe, cases):
    a, r, n = (np.array(c) for c in zip(*cases))
    T64, tau64 = closed_T(a, r, n)
    for ert in (0, 1):
        tau, T, A, used = probe.accumulate(a, r, n, ert)
        assert not np.isnan(tau).any() and not np.isnan(T).any() and not np.isnan(A).any()
        assert np.all(tau >= 0) and np.all((T >= 0) & (T <= 1)) and np.all((A >= 0) & (A <= 1))
        if ert:
            err = np.abs(T - T64)
            measured("random.ert.T.abs", err.max())
            assert np.all(err < ERT_T), err.max()
        else:
            # Relative in T (an absolute error in tau), down to float32's normal range.
            ok = np.isfinite(tau64)
            err, T64k, tau64k = np.abs(T - T64)[ok], T64[ok], tau64[ok]
            rel = err / (T64k * (1 + tau64k) + 2.0 ** -149)
            measured("random.T.rel/(1+tau)", np.max(np.where(T64k > 2.0 ** -100, rel, 0.0),
                                                    initial=0.0))
            assert np.all(err <= 8 * U * T64k * (1 + tau64k) + 2.0 ** -126)
            assert np.all(T[~ok] == 0)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.lists(_a, min_size=8, max_size=8), min_size=1, max_size=32), _r)
def test_mixed_sequences_with_opaque_samples(probe, rows, r):
    """An a = 1 sample (infinite depth) anywhere in a sequence gives T = 0, never
    NaN (the sum stays infinite whatever follows), else (1 - a') products."""
    a = np.array(rows, F32)
    tau, T = probe.accumulate_seq(a, r)
    a64 = a.astype(np.float64)
    with np.errstate(divide="ignore"):
        tau64 = -np.float64(F32(r)) * np.log1p(-a64).sum(axis=1)
    T64 = np.exp(-tau64)
    assert not np.isnan(tau).any() and not np.isnan(T).any()
    opaque = (a == 1).any(axis=1)
    assert np.all(np.isposinf(tau[opaque])) and np.all(T[opaque] == 0)
    err = np.abs(T - T64)[~opaque]
    assert np.all(err <= 8 * U * T64[~opaque] * (1 + tau64[~opaque]) + 2.0 ** -126)


# ---------------------------------------------------------------------------
# 3. Ray-box clipping


def slab64(o, d, lo, hi):
    """Float64 slab reference on the float32 inputs: (hit, t0, t1, margin)."""
    o = np.asarray(o, F32).astype(np.float64).reshape(-1, 3)
    d = np.asarray(d, F32).astype(np.float64).reshape(-1, 3)
    lo = np.asarray(lo, F32).astype(np.float64)
    hi = np.asarray(hi, F32).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (lo - o) / d, (hi - o) / d
    zero = d == 0
    inside = (o >= lo) & (o <= hi)
    tmin = np.where(zero, np.where(inside, -np.inf, np.inf), np.minimum(ta, tb))
    tmax = np.where(zero, np.where(inside, np.inf, -np.inf), np.maximum(ta, tb))
    t0, t1 = tmin.max(axis=1), tmax.min(axis=1)
    return t1 >= t0, t0, t1


NU = float(np.nextafter(F32(1), F32(2)))         # 1 + 2^-23
CLIP_CASES = [   # o, d, (hit, t0, t1) by hand, box [0, 1]^3
    ((0.5, 0.5, -1), (0.0, 0.0, 1.0), (1, 1, 2)),             # parallel to x and y faces
    ((0.5, 0.5, -1), (-0.0, -0.0, 1.0), (1, 1, 2)),           # the same with -0.0
    ((1.0, 0.5, -1), (-0.0, 0.0, 1.0), (1, 1, 2)),            # in the plane of a face
    ((1.0, 1.0, -1), (-0.0, -0.0, 1.0), (1, 1, 2)),           # along an edge
    ((0.0, 0.0, -1), (0.0, 0.0, 1.0), (1, 1, 2)),             # along an edge, corner to corner
    ((NU, 0.5, -1), (0.0, 0.0, 1.0), (0, None, None)),        # one ulp outside a face
    ((-0.0, 0.5, 0.5), (0.0, 0.0, 1.0), (1, -0.5, 0.5)),      # -0.0 on the face x = 0
    ((0.5, 0.5, 0.5), (1.0, -2.0, 0.0), (1, -0.25, 0.25)),    # origin inside
    ((0.0, 0.5, 0.5), (1.0, 0.0, 0.0), (1, 0, 1)),            # origin on a face, inwards
    ((0.0, 0.5, 0.5), (-1.0, 0.0, 0.0), (1, -1, 0)),          # ... outwards
    ((0.0, 0.0, 0.5), (1.0, 1.0, 0.0), (1, 0, 1)),            # origin on an edge
    ((0.0, 0.0, 0.5), (-1.0, 1.0, 0.0), (1, 0, 0)),           # ... leaving at once
    ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (1, 0, 1)),            # origin on a corner
    ((0.0, 0.0, 0.0), (-1.0, -1.0, -1.0), (1, -1, 0)),
    ((0.0, 0.0, 0.0), (1.0, -1.0, 1.0), (1, 0, 0)),
    ((1.0, 1.0, 1.0), (1.0, 0.0, -0.0), (1, -1, 0)),
    ((-1.0, 0.0, 0.5), (1.0, 1.0, 0.0), (1, 1, 1)),           # grazing an edge
    ((-1.0, -1.0, 1.0), (1.0, 1.0, -1.0), (1, 1, 1)),         # grazing a corner
    ((-1.0, -2.0 ** -20, 0.5), (1.0, 1.0, 0.0), (1, 1, 1 + 2.0 ** -20)),  # just hits an edge
    ((-1.0, 2.0 ** -20, 0.5), (1.0, 1.0, 0.0), (0, None, None)),          # just misses it
    ((0.5, 0.5, 1e6), (0.0, 0.0, -1.0), (1, 999999, 1e6)),    # from far away
]


def test_clip_hard_rays(probe):
    o = [c[0] for c in CLIP_CASES]
    d = [c[1] for c in CLIP_CASES]
    hit, t0, t1 = probe.clip(o, d, (0, 0, 0), (1, 1, 1))
    h64, a64, b64 = slab64(o, d, (0, 0, 0), (1, 1, 1))
    for i, (_, _, (h, e0, e1)) in enumerate(CLIP_CASES):
        assert hit[i] == h == h64[i], CLIP_CASES[i]
        if h:
            assert t0[i] == e0 == a64[i] and t1[i] == e1 == b64[i], (CLIP_CASES[i], t0[i], t1[i])


def test_clip_subnormal_direction(probe):
    """A subnormal component is parallel: the hit is kept (1/d = inf would make
    (lo - o) * inf NaN for an origin on the face and lose the ray)."""
    tiny = float(np.float32(1e-45))
    o = [(0.0, 0.5, 0.5), (0.0, 0.5, 0.5), (0.5, 0.5, 0.5)]
    d = [(tiny, 0.0, 1.0), (-tiny, 1.0, 0.0), (tiny, -tiny, 1.0)]
    hit, t0, t1 = probe.clip(o, d, (0, 0, 0), (1, 1, 1))
    h64, a64, b64 = slab64(o, d, (0, 0, 0), (1, 1, 1))
    assert np.all(hit == 1) and np.all(h64)
    assert not np.isnan(t0).any() and not np.isnan(t1).any()
    # The interval may extend past the exact one only where the ray is within
    # |t| * 1e-45 of the face it runs along.
    assert np.all(t0 <= a64) and np.all(t1 >= b64)
    assert np.all(t0 >= -0.5) and np.all(t1 <= 0.5)


def _random_rays(rng, n, lo, hi):
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    ext = hi - lo
    o = lo - ext + 3 * ext * rng.random((n, 3))
    kind = rng.integers(0, 5, n)                  # 0 free, 1 face, 2 edge, 3 corner, 4 grazing
    for i in np.nonzero((kind >= 1) & (kind <= 3))[0]:
        axes = rng.permutation(3)[:kind[i]]
        o[i, axes] = np.where(rng.random(axes.size) < 0.5, lo[axes], hi[axes])
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # Grazing: aimed at a point of an edge or a corner from outside.
    g = np.nonzero(kind == 4)[0]
    for i in g:
        p = lo + ext * rng.random(3)
        axes = rng.permutation(3)[:rng.integers(2, 4)]
        p[axes] = np.where(rng.random(axes.size) < 0.5, lo[axes], hi[axes])
        o[i] = p - (1 + 3 * rng.random()) * np.linalg.norm(ext) * d[i]
    # Zero components, either sign.
    z = rng.random((n, 3)) < 0.15
    z[np.all(z, axis=1), 0] = False
    d = np.where(z, np.where(rng.random((n, 3)) < 0.5, 0.0, -0.0), d)
    # Some on face planes with a zero component along that axis.
    for i in np.nonzero(z.any(axis=1) & (rng.random(n) < 0.5))[0]:
        a = np.nonzero(z[i])[0][0]
        o[i, a] = lo[a] if rng.random() < 0.5 else hi[a]
    return o.astype(F32), d.astype(F32)


@pytest.mark.parametrize("box", [((0, 0, 0), (1, 1, 1)), ((-1.25, 0.0, 2.0), (3.0, 2.5, 6.5)),
                                 ((0, 0, 0), (127, 63, 255))])
def test_clip_random_rays_against_float64_slabs(probe, box):
    lo, hi = box
    rng = np.random.default_rng(7)
    o, d = _random_rays(rng, 6000, lo, hi)
    hit, t0, t1 = probe.clip(o, d, lo, hi)
    h64, a64, b64 = slab64(o, d, lo, hi)
    # Scale of the rounding in t: |t| plus the coordinates over the slowest
    # non-zero direction component that set it.
    S = np.abs(o).max() + np.abs(np.asarray(hi, float)).max() + np.abs(np.asarray(lo, float)).max()
    dmin = np.min(np.where(d != 0, np.abs(d), np.inf), axis=1)
    scale = S / dmin
    with np.errstate(invalid="ignore"):
        margin = b64 - a64                      # > 0 hit, < 0 miss, -inf a parallel miss
    sure = np.abs(margin) > 8 * U * scale
    assert np.all(hit[sure] == h64[sure])
    both = (hit == 1) & h64
    assert not np.isnan(t0[hit == 1]).any() and not np.isnan(t1[hit == 1]).any()
    assert np.all(t1[hit == 1] >= t0[hit == 1])
    fin = both & np.isfinite(a64) & np.isfinite(b64)
    e0 = np.abs(t0[fin] - a64[fin]) / scale[fin]
    e1 = np.abs(t1[fin] - b64[fin]) / scale[fin]
    measured("clip.t.err/scale", max(e0.max(), e1.max()))
    measured("clip.undecided_rays", int((~sure).sum()))
    assert e0.max() <= 4 * U and e1.max() <= 4 * U
    # Rays parallel to a slab: exact decisions, infinite ends where float64 has them.
    inf_ends = both & ~np.isfinite(a64)
    assert np.all(np.isneginf(t0[inf_ends]))


# ---------------------------------------------------------------------------
# 4. Light transmittance: light_depth and the local shadow volume


def _ties(V, light, step):
    """Vertices whose distance to the light is (to 1e-5) a multiple of the step:
    a light sample lands on the vertex, and MODEL.md 4's s_k < |x - light|
    decides it by the last bit of the distance."""
    dist = np.linalg.norm(V - np.asarray(light, np.float64), axis=-1) / step
    return (np.abs(dist - np.round(dist)) < 1e-5) & (dist > 0.5)


LIGHTS = {
    "inside": ((7.3, 8.1, 6.6), (8, 8, 8)),
    "outside": ((-10.0, 30.0, 5.0), (8, 8, 8)),
    "face": ((0.0, 7.3, 6.9), (8, 8, 8)),
    "edge": ((0.0, 0.0, 7.5), (8, 8, 8)),
    "corner": ((15.0, 0.0, 15.0), (8, 8, 8)),
    "vertex-corner": ((0.0, 0.0, 0.0), (16, 16, 16)),
    "vertex-inside": ((5.0, 6.0, 9.0), (16, 16, 16)),
    "vertex-face": ((0.0, 6.0, 3.0), (6, 6, 6)),
    "vertex-edge": ((15.0, 15.0, 9.0), (6, 6, 6)),
}


@pytest.mark.parametrize("res,lo,hi", [((8, 8, 8), (0, 0, 0), (15, 15, 15)),
                                       ((5, 7, 3), (-3.0, 1.0, 2.0), (9.0, 28.5, 22.8)),
                                       ((2, 2, 2), (0.1, 0.2, 0.3), (0.7, 0.5, 0.9))])
def test_shadow_vertex_positions(probe, res, lo, hi):
    """shadow_vertex (every shadow kernel's vertex): within float rounding of
    lo + i / (n - 1) (hi - lo), and on the domain's faces exactly, so that
    neighbouring domains' face vertices coincide (MODEL.md 6)."""
    X = probe.shadow_vertices(res, lo, hi).astype(np.float64)
    lo32, hi32 = np.asarray(lo, F32).astype(np.float64), np.asarray(hi, F32).astype(np.float64)
    want = R.grid_vertices(res, lo32, hi32)
    span = np.abs(hi32 - lo32).max() + np.abs(lo32).max()
    assert np.abs(X - want).max() <= 4 * U * span
    L, W, H = res
    assert np.all(X[:, :, 0, 0] == lo32[0]) and np.all(X[:, :, L - 1, 0] == hi32[0])
    assert np.all(X[:, 0, :, 1] == lo32[1]) and np.all(X[:, W - 1, :, 1] == hi32[1])
    assert np.all(X[0, :, :, 2] == lo32[2]) and np.all(X[H - 1, :, :, 2] == hi32[2])


@pytest.mark.parametrize("where", list(LIGHTS))
def test_shadow_local_against_reference(device, where):
    light, res = LIGHTS[where]
    vol = smooth_field()
    sc = scene(position=(40, 30, 50), shading="shadow", light=light, light_step=0.5,
               resolution=res)
    r = OneBlock(device, sc, whole_block(vol), (0.0, 1.0))
    r.shadow_local()
    grid = r.read_shadow()
    ref = R.shadow_grid(R.Field(vol), sc.transfer_function, light, 0.5, res, (0, 0, 0),
                        (15, 15, 15))
    assert not np.isnan(grid).any() and np.all((grid >= 0) & (grid <= 1))
    V = R.grid_vertices(res, (0, 0, 0), (15, 15, 15))
    at_light = np.all(V == np.asarray(light), axis=-1)
    if where.startswith("vertex"):
        assert at_light.sum() == 1 and grid[at_light][0] == 1.0   # distance zero: T = 1 exactly
    tie = _ties(V, light, 0.5)
    err = np.abs(grid - ref)
    measured(f"shadow_local.{where}.abs", err[~tie].max())
    assert err[~tie].max() <= 2e-6, err[~tie].max()
    # At a tie the kernel's float32 distance may fall on the other side of
    # s_k: it must then be the reference T just before or just past the
    # sample at the vertex (the two one-sided limits of T along the ray).
    flip = tie & (err > 2e-6)
    measured(f"shadow_local.{where}.ties", int(tie.sum()))
    measured(f"shadow_local.{where}.ties_flipped", int(flip.sum()))
    if flip.any():
        L = np.asarray(light, np.float64)
        X = V[flip]
        u = (X - L) / np.linalg.norm(X - L, axis=-1, keepdims=True)
        field, tf = R.Field(vol), sc.transfer_function
        before = R.transmittance(field, tf, L, 0.5, X - 1e-6 * u)
        past = R.transmittance(field, tf, L, 0.5, X + 1e-6 * u)
        g = grid[flip]
        assert np.all(np.minimum(np.abs(g - before), np.abs(g - past)) <= 2e-6)


@pytest.mark.parametrize("light", [(0.0, 0.0, 0.0), (15.0, 7.0, 0.0), (0.0, 7.5, 7.5),
                                   (7.25, 8.5, 6.0)])
def test_light_depth_at_and_beside_the_light(probe, light):
    """T(light) = 1 exactly; a point beside the light sees the light's own sample
    (s_0 = 0 < |x - light|); points on integer offsets have exact distances."""
    vol = smooth_field()
    b = whole_block(vol)
    L = np.asarray(light, np.float64)
    offs = np.array([[0, 0, 0], [1e-3, 0, 0], [0, 1e-3, 1e-3], [3, 4, 0], [0, 6, 8], [2, 3, 6],
                     [4, 4, 7], [1, 2, 2], [-1, 4, 8], [2, -6, 9]], np.float64)
    X = np.clip(L + offs, 0, 15)
    X[1:3] = L + offs[1:3] * np.sign(7.5 - L + 1e-9)
    X = X.astype(F32).astype(np.float64)
    T = probe.light(b, PTS, (0, 1), light, 0.5, 0.5, X)
    ref = R.transmittance(R.Field(vol), R.resolve_tf(scene(position=(40, 30, 50)).transfer_function,
                                                      R.Field(vol)), L, 0.5, X)
    assert T[0] == 1.0 and ref[0] == 1.0
    err = np.abs(T - ref)
    measured("light_depth.near_light.abs", err.max())
    assert not np.isnan(T).any() and err.max() <= 2e-6, err


# ---------------------------------------------------------------------------
# 5. Sample ownership across blocks


DECOMPS = [(6, 1, 1), (1, 5, 1), (1, 1, 4), (2, 2, 2), (3, 2, 1), (2, 1, 3)]
ODIMS = (7, 6, 5)                               # nx, ny, nz: blocks one cell thick above
OORIGIN, OSPACING = (-1.5, 0.25, 2.0), (0.5, 1.0, 0.75)


def _axis_values(n):
    v = list(np.arange(-0.5, n - 0.49, 0.5))
    for k in range(n):
        v += [np.nextafter(F32(k), F32(-1e9)), np.nextafter(F32(k), F32(1e9))]
    return np.array(v, F32)


def _view_positions(probe, cams, step, K=80):
    """The float32 index positions of the render kernel's samples along the
    rays of the given cameras (k = 0 .. K-1), and each sample's ray direction."""
    gs, ds = [], []
    for cam in cams:
        o, dirs = R.camera_rays(cam)
        D = dirs.reshape(-1, 3)
        O = np.broadcast_to(o, D.shape)
        gs.append(probe.view_samples(O, D, step, K, OORIGIN, OSPACING))
        ds.append(np.repeat(D, K, axis=0))
    return np.concatenate(gs), np.concatenate(ds)


@pytest.mark.parametrize("blocks", DECOMPS)
def test_every_sample_has_exactly_one_owner(probe, blocks):
    vol = np.zeros(ODIMS[::-1], F32)
    _, bl = blocks_of(vol, blocks, OORIGIN, OSPACING)
    nx, ny, nz = ODIMS
    X, Y, Z = np.meshgrid(_axis_values(nx), _axis_values(ny), _axis_values(nz), indexing="ij")
    lattice = np.stack([X, Y, Z], axis=-1).reshape(-1, 3)
    o, s = np.asarray(OORIGIN), np.asarray(OSPACING)
    w = lambda idx: tuple(o + np.asarray(idx, float) * s)
    cams = [
        R.make_scene(points=PTS, position=w((-4, 9, -3)), look_at=w((3, 2.5, 2)), width=9, height=9).camera,
        # inside the volume
        R.make_scene(points=PTS, position=w((2.5, 2.2, 1.7)), look_at=w((6, 5, 4)), fov=80, width=9, height=9).camera,
        # on block planes, looking along z: the centre column and row lie in x = 3 and y = 2
        R.make_scene(points=PTS, position=w((3, 2, -4)), look_at=w((3, 2, 4)), width=9, height=9).camera,
        R.make_scene(points=PTS, position=w((2, 3, -4)), look_at=w((2, 3, 4)), width=9, height=9).camera,
    ]
    # Lattice points on every face, edge and corner, for rays of every sign
    # pattern (-1, -0.0, +0.0, +1 per axis), then the render kernel's samples.
    signs = np.array(np.meshgrid(*([(-1.0, -0.0, 0.0, 1.0)] * 3), indexing="ij")).reshape(3, -1).T
    gl = np.repeat(lattice, len(signs), axis=0)
    dl = np.tile(signs, (len(lattice), 1))
    gv, dv = _view_positions(probe, cams, 0.375)
    g, d = np.concatenate([gl, gv]), np.concatenate([dl, dv])
    count = sum(probe.owns(b, g, d) for b in bl)
    g64 = g.astype(np.float64)
    inside = np.all((g64 >= 0) & (g64 <= np.array(ODIMS) - 1), axis=1)
    assert np.all(count[inside] == 1), g[inside & (count != 1)][:5]
    assert np.all(count[~inside] == 0)


@pytest.mark.parametrize("blocks", [(2, 2, 2), (15, 1, 1), (1, 3, 5)])
def test_light_samples_split_between_blocks(probe, blocks):
    """The product over blocks of each block's local T is the one-block T:
    every light sample (also those exactly on block faces) is taken once."""
    vol = smooth_field()
    _, bl = blocks_of(vol, blocks)
    whole = whole_block(vol)
    rng = np.random.default_rng(3)
    X = np.concatenate([np.stack(np.meshgrid(*(np.arange(0, 16, 3.0),) * 3, indexing="ij"), -1).reshape(-1, 3),
                        15 * rng.random((200, 3))]).astype(F32)
    for light in [(0.0, 0.0, 0.0), (7.0, 5.0, 3.0), (-6.0, 9.0, 20.0), (7.5, 7.5, 7.5)]:
        T1 = probe.light(whole, PTS, (0, 1), light, 0.5, 0.5, X).astype(np.float64)
        Tp = np.prod([probe.light(b, PTS, (0, 1), light, 0.5, 0.5, X).astype(np.float64)
                      for b in bl], axis=0)
        rel = np.abs(Tp - T1) / np.maximum(T1, ERT_T)
        measured("light.blocks_vs_one.rel", rel.max())
        assert rel.max() <= 1e-5, rel.max()


def _composite(parts, order, W, H):
    """Premultiplied `over`, front to back, in numpy float64."""
    out = np.zeros((H, W, 4))
    for r in order:
        (x, y, w, h), img = parts[r]
        layer = np.zeros((H, W, 4))
        layer[y:y + h, x:x + w] = img
        out = out + (1.0 - out[..., 3:4]) * layer
    return out


CAMS = {   # in index units of a (13, 11, 9) volume, origin 0, spacing 1
    "outside": dict(position=(30.0, 20.0, -18.0), look_at=(6.0, 5.0, 4.0)),
    "inside": dict(position=(5.2, 4.3, 3.1), look_at=(12.0, 10.0, 8.0), fov=90.0),
    # eye on the planes x = 6 and y = 5, looking along z: the centre row and
    # column of this odd image lie in block faces, the centre ray along a
    # block edge, with samples exactly on block corners (z = 4 at k = 28).
    "faces": dict(position=(6.0, 5.0, -10.0), look_at=(6.0, 5.0, 4.0), fov=50.0),
}


@pytest.mark.parametrize("blocks", [(2, 1, 1), (1, 2, 1), (1, 1, 2), (2, 2, 2), (12, 1, 1), (1, 1, 8)])
@pytest.mark.parametrize("cam", list(CAMS))
def test_block_images_composite_to_the_one_block_image(device, blocks, cam):
    vol = smooth_field((9, 11, 13))
    sc = scene(look_at=CAMS[cam]["look_at"], position=CAMS[cam]["position"],
               fov=CAMS[cam].get("fov", 30.0), width=17, height=17, step=0.5)
    dec, bl = blocks_of(vol, blocks)
    rect, one = OneBlock(device, sc, whole_block(vol), (0.0, 1.0)).render()
    full = _composite([(rect, one)], [0], 17, 17)
    parts = [OneBlock(device, sc, b, (0.0, 1.0)).render() for b in bl]
    img = _composite(parts, dec.visibility_order(sc.camera.position), 17, 17)
    err = np.abs(img - full).max()
    measured("blocks.composite_vs_one.abs", err)
    assert err <= 5e-6, err
    ref = R.render(sc, vol.astype(np.float64), (0, 0, 0), (1, 1, 1), "none")
    measured("blocks.one_vs_reference.abs", np.abs(full - ref).max())
    assert np.abs(full - ref).max() <= 1e-5


# ---------------------------------------------------------------------------
# 6. NaN and Inf in the data (MODEL.md 5)


def test_nan_rule_and_inf_clamp_in_isolation(probe):
    vol = np.full((4, 4, 4), 0.5, F32)
    vol[1, 1, 1] = np.nan                        # (x, y, z) = (1, 1, 1)
    vol[3, 3, 3] = np.inf
    vol[0, 3, 3] = -np.inf                       # (3, 3, 0)
    b = whole_block(vol)
    g = np.array([[2, 1.5, 1.5], [np.nextafter(F32(2), F32(0)), 1.5, 1.5], [1, 1, 1],
                  [0, 1, 1], [1.5, 1, 0.5], [1.5, 0, 1], [0.5, 0.5, 0.5],
                  [3, 3, 3], [2.5, 2.5, 2.5], [3, 3, 0], [2.5, 2.5, 0.5], [3, 3, 1]], F32)
    s = probe.sample(b, g)
    ref, _ = R.Field(vol).value(g.astype(np.float64))
    exp_nan = [False, True, True, False, True, False, True, False, False, False, False, False]
    assert list(np.isnan(s)) == exp_nan == list(np.isnan(ref))
    assert s[7] == np.inf and s[8] == np.inf and s[9] == -np.inf and s[10] == -np.inf
    assert s[0] == s[3] == s[5] == s[11] == 0.5 and ref[11] == 0.5
    pts = [[0.0, 0.1, 0.2, 0.3, 0.25], [1.0, 0.9, 0.8, 0.7, 0.75]]
    c = probe.tf(pts, (0.0, 1.0), [np.inf, -np.inf, np.nan, 0.5])
    np.testing.assert_array_equal(c[0], F32([0.9, 0.8, 0.7, 0.75]))    # +Inf: u = 1
    np.testing.assert_array_equal(c[1], F32([0.1, 0.2, 0.3, 0.25]))    # -Inf: u = 0
    np.testing.assert_array_equal(c[2], F32([0, 0, 0, 0]))             # NaN: transparent


def test_plus_and_minus_inf_in_one_cell_is_transparent(probe):
    """+Inf and -Inf both with non-zero weight: the trilinear value is Inf - Inf
    = NaN, so the sample is transparent (MODEL.md 5's NaN rule)."""
    vol = np.full((2, 2, 2), 0.5, F32)
    vol[0, 0, 0], vol[1, 1, 1] = np.inf, -np.inf
    s = probe.sample(whole_block(vol), [[0.5, 0.5, 0.5], [0.0, 0.5, 0.5]])
    assert np.isnan(s[0]) and s[1] == np.inf
    assert probe.tf(PTS, (0, 1), s[:1])[0, 3] == 0.0


def test_reference_plus_and_minus_inf_in_one_cell():
    vol = np.full((2, 2, 2), 0.5)
    vol[0, 0, 0], vol[1, 1, 1] = np.inf, -np.inf
    v, _ = R.Field(vol).value(np.array([[0.5, 0.5, 0.5]]))
    assert np.isnan(v[0])


def nonfinite_field():
    vol = smooth_field()
    rng = np.random.default_rng(11)
    idx = rng.integers(0, 16, (30, 3))
    vol[idx[:, 0], idx[:, 1], idx[:, 2]] = np.nan
    vol[9, 7:9, 7:9] = np.nan                     # beside the centre ray's samples (z = 9)
    vol[4:6, 3:6, 1:5] = np.inf                   # +Inf at x < 7, -Inf at x > 9: never in
    vol[10:12, 9:12, 11:14] = -np.inf             # one cell together
    vol[2, 12, 3] = np.inf
    vol[13, 2, 12] = -np.inf
    return vol


NF_CAMS = {
    "generic": dict(position=(38.0, 27.0, -21.0), look_at=(7.5, 7.5, 7.5), width=16, height=16),
    # odd image, looking along +z: the centre ray's samples lie exactly on the
    # planes z = 8, 9, 10 (k = 36, 38, 40) beside the NaNs at z = 9
    "axis": dict(position=(7.5, 7.5, -10.0), look_at=(7.5, 7.5, 7.5), width=17, height=17),
}


@pytest.mark.filterwarnings("ignore::RuntimeWarning")      # the reference on Inf data
@pytest.mark.parametrize("mode", ["none", "exact", "shadow", "phong"])
@pytest.mark.parametrize("cam", list(NF_CAMS))
def test_nan_and_inf_images_against_reference(device, mode, cam):
    vol = nonfinite_field()
    sc = scene(shading=mode, light=(-6.3, 24.1, 3.7), light_step=0.5, resolution=(16, 16, 16),
               ambient=0.25, **NF_CAMS[cam])
    rend = OneBlock(device, sc, whole_block(vol), (0.0, 1.0))
    if mode == "shadow":
        rend.shadow_local()
        assert np.isfinite(rend.read_shadow()).all()
    rect, img = rend.render()
    W, H = sc.camera.width, sc.camera.height
    full = _composite([(rect, img)], [0], W, H)
    assert np.isfinite(img).all()
    ref = R.render(sc, vol.astype(np.float64), (0, 0, 0), (1, 1, 1), mode)
    assert np.isfinite(ref).all()
    err = np.abs(full - ref).max()
    measured(f"nonfinite.{mode}.abs", err)
    assert err <= 2e-5, err
    if cam == "axis":
        c = W // 2
        assert abs(full[c, c, 3] - ref[c, c, 3]) <= 2e-6


# ---------------------------------------------------------------------------
# exp, expm1, log1p as the kernels call them (cl/common.h's own on a CPU)

def _ulps(got, want):
    """|got - want| in units of the float32 spacing at want (float64 want)."""
    w = np.asarray(want, np.float64)
    spacing = np.spacing(np.abs(w).astype(F32)).astype(np.float64)
    spacing = np.maximum(spacing, np.float64(np.finfo(F32).smallest_subnormal))
    return np.abs(got.astype(np.float64) - w) / spacing


def _sweep(lo, hi, n, rng):
    """n float32 points over [lo, hi]: log-spaced magnitudes of both signs
    where the range spans zero, uniform otherwise, plus random ones."""
    mags = np.geomspace(1e-30, max(abs(lo), abs(hi)), n // 2)
    pts = np.concatenate([mags, -mags, rng.uniform(lo, hi, n // 2)])
    return pts[(pts >= lo) & (pts <= hi)].astype(F32)


def test_exp_expm1_log1p_within_two_ulps_of_float64(probe):
    rng = np.random.default_rng(5)
    x = np.unique(np.concatenate([_sweep(-103.0, 88.7, 40000, rng),
                                  np.arange(-120, 120, 0.25, dtype=F32)]))
    e, em1, l1p = probe.math(x)
    xd = x.astype(np.float64)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        want_e, want_em1 = np.exp(xd), np.expm1(xd)
    big = np.finfo(F32).max
    fin = (want_e <= big) & (want_e >= np.finfo(F32).tiny)      # normal float32 results
    err_e = _ulps(e[fin], want_e[fin])
    measured("exp_ulps", err_e.max())
    assert err_e.max() <= 2.0, float(err_e.max())
    fin = np.abs(want_em1) <= big
    err_m = _ulps(em1[fin], want_em1[fin])
    measured("expm1_ulps", err_m.max())
    assert err_m.max() <= 2.0, float(err_m.max())
    y = np.unique(np.concatenate([_sweep(-1.0, 3e38, 40000, rng),
                                  -1.0 + np.geomspace(6e-8, 1.0, 2000),
                                  np.arange(-0.999, 50, 0.01)]).astype(F32))
    y = y[y > -1.0]
    _, _, l1p = probe.math(y)
    want = np.log1p(y.astype(np.float64))
    err_l = _ulps(l1p, want)
    measured("log1p_ulps", err_l.max())
    assert err_l.max() <= 2.0, float(err_l.max())


def test_exp_expm1_log1p_edge_cases(probe):
    inf, nan = np.inf, np.nan
    x = np.array([0.0, -0.0, inf, -inf, nan, 89.0, 88.72, -104.0, -87.0, -100.0,
                  1e-40, -1e-40, -1.0, -2.0, 17.0, -18.0, 3e38], F32)
    with np.errstate(all="ignore"):
        want = [np.exp(x.astype(np.float64)).astype(F32), np.expm1(x.astype(np.float64)).astype(F32),
                np.log1p(x.astype(np.float64)).astype(F32)]
    got = probe.math(x)
    for name, g, w in zip(("exp", "expm1", "log1p"), got, want):
        for xi, gi, wi in zip(x, g, w):
            if np.isnan(wi):
                assert np.isnan(gi), (name, xi, gi)
            elif np.isinf(wi) or wi == 0.0:
                assert gi == wi and np.signbit(gi) == np.signbit(wi), (name, xi, gi, wi)
            else:
                assert abs(float(gi) - float(wi)) <= 2.0 * float(np.spacing(np.abs(wi))), \
                    (name, xi, gi, wi)


def test_exp_and_expm1_for_x_at_most_zero(probe):
    """exp_neg and expm1_neg, which the composite calls with -tau (tau >= 0 or
    inf), give exp's and expm1's bits for every x <= 0 (their sign of zero
    too), and so are within 2 ulps of float64 there."""
    rng = np.random.default_rng(11)
    tiny = np.finfo(F32).smallest_subnormal
    x = np.unique(np.concatenate([
        -np.geomspace(1e-30, 120.0, 20000), -rng.uniform(0.0, 120.0, 20000),
        np.arange(-120, 0, 0.125), [0.0, -0.0, -np.inf, -tiny, -1e-40, -17.3286800,
                                    -17.33, -103.972084, -104.0, -87.0, -3e38]]).astype(F32))
    x = np.concatenate([x, np.array([-0.0], F32)])
    e, em1, _ = probe.math(x)
    en, em1n = probe.math_neg(x)
    assert np.array_equal(en.view(np.uint32), e.view(np.uint32))
    assert np.array_equal(em1n.view(np.uint32), em1.view(np.uint32))
    xd = x.astype(np.float64)
    fin = np.isfinite(xd)                    # subnormal results too (_ulps' spacing)
    assert _ulps(en[fin], np.exp(xd[fin])).max() <= 2.0
    assert _ulps(em1n[fin], np.expm1(xd[fin])).max() <= 2.0
    assert en[x == -np.inf][0] == 0.0 and em1n[x == -np.inf][0] == -1.0


@pytest.mark.parametrize("n", [0, 1, 2, 3, 5, 20, 37, 100, 128, 255])
def test_specular_power_by_squaring_within_its_bound(probe, n):
    """pown_squaring, phong's x^s for an integer shininess s (render.cl
    specular_power): within (n - 1) u of float64 x^n over [0, 1] (its
    bound: each squaring doubles the error before it), at most 1 u for
    n <= 2; exact at 0 and 1; 0^0 = 1; NaN stays NaN for n > 0 (NaN^0 = 1,
    as pow).  Results below the
    smallest normal float are allowed that float's spacing (a device may
    flush subnormals)."""
    rng = np.random.default_rng(n)
    x = np.concatenate([rng.uniform(0.0, 1.0, 50000), 1.0 - np.geomspace(1e-7, 0.5, 5000),
                        np.geomspace(1e-30, 1.0, 5000), [0.0, 1.0, 0.5, np.nan]]).astype(F32)
    got = probe.pown(x, n).astype(np.float64)
    xd = x.astype(np.float64)
    want = xd ** n
    fin = np.isfinite(xd)
    tiny = np.finfo(F32).tiny
    err = np.abs(got[fin] - want[fin])
    bound = max(n - 1, 1) * U * want[fin] + np.where(want[fin] < tiny, tiny, 0.0)
    measured(f"pown_squaring_rel_err_n{n}", (err / np.maximum(want[fin], tiny) / U).max())
    assert (err <= bound).all(), (n, float((err / np.maximum(want[fin], tiny) / U).max()))
    assert (got[~fin] == 1.0).all() if n == 0 else np.isnan(got[~fin]).all()
    assert got[x == 1.0][0] == 1.0
    assert got[x == 0.0][0] == (1.0 if n == 0 else 0.0)
