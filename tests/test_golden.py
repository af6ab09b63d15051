"""Behaviour kept: every image (and every rank's shadow grid) bit-identical to
the ones the commit before the redesign made (tests/golden/make_golden.py),
all four shading modes, on one rank and on four, the three exchanges.

One exception, measured and bounded: `phong`'s specular power is exp2(s
log2 x) since issue 8 (cl/render.cl specular_power, half the cost of pow on
PoCL), which moves a phong image by an ulp or two (measured 1.2e-7); the
phong images are held within PHONG_POW_BOUND, everything else to the bit.

Bit identity is a property of one device's arithmetic: on the device that made
the files (recorded in them) the test asks for equality to the bit; on another
OpenCL device it asks for the float rounding of the kernels (1e-5 absolute),
and says which bound it applied.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "golden"))
import make_golden as G  # noqa: E402

pytestmark = pytest.mark.mpi

PHONG_POW_BOUND = 1e-6       # 8x the measured 1.2e-7 (exp2(s log2 x) against pow)


@pytest.mark.parametrize("ranks", G.RANKS)
def test_images_bit_identical_to_golden(ranks, tmp_path):
    from miniapp.device import describe, pick_device
    out = tmp_path / "now.npz"
    G.run_job(ranks, out)
    golden = np.load(HERE / "golden" / f"golden-P{ranks}.npz")
    same_device = str(golden["__device__"]) == describe(pick_device())
    now = np.load(out)
    names = [k for k in golden.files if k != "__device__"]
    assert len(names) >= (4 if ranks == 1 else 4 + 2 + 3 * 4), names
    for k in names:
        a, b = now[k], golden[k]
        assert a.shape == b.shape, k
        if same_device and "phong" in k:
            assert np.abs(a - b).max() <= PHONG_POW_BOUND, f"{k}: {np.abs(a - b).max():.3g}"
        elif same_device:
            assert np.array_equal(a.view(np.uint32), b.view(np.uint32)), \
                f"{k}: {np.count_nonzero(a != b)} values differ, largest {np.abs(a - b).max():.3g}"
        else:
            assert np.abs(a - b).max() <= 1e-5, f"{k} (other device: 1e-5 bound)"
