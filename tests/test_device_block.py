"""The block's macrocell ranges (device_block._macro_reduce) against a
brute-force loop over every macrocell's vertex box (MACRO + 1 vertices a
side, neighbours sharing a plane, the last one cut at the volume's edge)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from miniapp.device_block import MACRO, _macro_reduce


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
