"""Behaviour kept: every image (and every rank's shadow grid) bit-identical to
the golden files (tests/golden/make_golden.py), all four shading modes, on
one rank and on four, the three exchanges.

They were made at the commit before the redesign (issue 7) and held to the
bit through it; made again in issue 8, when two changes meant to move
images by float rounding only went in: the trilinear value as seven lerps
(cl/common.h sample_volume, 1.4-1.8x faster) and phong's specular power as
exp2(s log2 x) (half the cost of pow).  Against the pre-redesign files the
new images differ by at most 6.6e-7 (1 and 4 ranks, every mode, image and
shadow grid; measured), as the float64-model tests allow.  Made again when
the kernels' built-in functions were inlined (cl/common.h: mad as a * b + c,
contracted to one fma; LERP for sampled values): at most 2.7e-7 from the
files before (measured, 1 and 4 ranks); and for common.h's own exp, expm1
and log1p on a CPU target (within 2 ulp of float64): at most 1.2e-7; and
for phong in spans (cl/render.cl len3, unit3, dot3, the specular power as
common.h's own exp(s log x) on a CPU): the phong images only, at most
5.4e-7 (1 and 4 ranks), every other image and grid to the bit; and for the
shadow lookup's grid index as one multiply per axis by (res - 1) / (hi -
lo) instead of a division (cl/common.h shadow_lookup, 5 % of the shadow
render): the shadow images only, at most 4.8e-7 (1 and 4 ranks), the grids
to the bit; and for phong's specular power by repeated squaring where the
shininess is an integer (cl/common.h pown_squaring, the default 20): the
phong images only, at most 6.0e-8 (1 and 4 ranks), every other image and
grid to the bit.  The files before that were made on an Intel Xeon
(rocketlake), these on an AMD EPYC (znver3).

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
        if same_device:
            assert np.array_equal(a.view(np.uint32), b.view(np.uint32)), \
                f"{k}: {np.count_nonzero(a != b)} values differ, largest {np.abs(a - b).max():.3g}"
        else:
            assert np.abs(a - b).max() <= 1e-5, f"{k} (other device: 1e-5 bound)"
