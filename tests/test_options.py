"""Scene options that trade work for error (issue 8): render.termination and
render.skip_empty, against the float64 model (tests/reference.py) and the
error bound docs/numerics.md states."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import reference as ref
from test_render import MAX_ABS, blob_volume, kernel_render, scene_for


def _with_render(sc, **kw):
    return dataclasses.replace(sc, render=dataclasses.replace(sc.render, **kw))


def _opaque_scene(shading):
    # Opaque enough that many rays fall below T = 0.05 before they leave.
    pts = ((0.0, 0.0, 0.0, 0.0, 0.0), (0.3, 0.9, 0.5, 0.1, 0.3),
           (0.6, 0.2, 0.8, 0.4, 0.7), (1.0, 1.0, 1.0, 1.0, 0.95))
    return scene_for(shading, points=pts)


@pytest.mark.parametrize("shading", ["none", "exact", "shadow"])
def test_termination_error_within_the_stated_bound(device, shading):
    """A ray stops once T < termination: every channel and alpha is then off by
    less than termination (colours <= 1 here), plus the kernels' rounding;
    termination = 0 never stops, and the default 1e-6 is within rounding."""
    vol = blob_volume()
    base = _opaque_scene(shading)
    want = ref.render(base, vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    assert (1.0 - want[..., 3]).min() < 0.01, "some rays must become nearly opaque"
    errs = {}
    for t in (0.0, 1e-6, 1e-3, 0.05):
        img, _ = kernel_render(device, _with_render(base, termination=t), vol)
        assert np.isfinite(img).all()
        errs[t] = float(np.abs(img - want).max())
        assert errs[t] <= t + MAX_ABS, (t, errs[t])
    # The option reaches the kernels: stopping at 5 % changes the image.
    assert errs[0.05] > 10 * MAX_ABS, errs
    assert errs[0.0] <= MAX_ABS and errs[1e-6] <= MAX_ABS, errs


def test_skip_empty_option_reaches_the_device_and_keeps_the_image(device, monkeypatch):
    """render.skip_empty through the pipeline: false uploads no macrocell
    table (the plain march), true the occupancy; the images are the same
    to the bit."""
    from mpi4py import MPI
    from miniapp import pipeline
    from miniapp.device_block import DeviceBlock
    from miniapp.scene import load_scene
    seen = []
    real = DeviceBlock.upload.__func__

    def spy(cls, *a, **kw):
        db = real(cls, *a, **kw)
        seen.append(db.empty_fraction)
        return db

    monkeypatch.setattr(DeviceBlock, "upload", classmethod(spy))
    images = []
    for skip in ("true", "false"):
        sc = load_scene(pipeline.__file__.replace("miniapp/pipeline.py", "inputs/default.toml"),
                        ["camera.width=48", "camera.height=48", "shadow.resolution=[12,12,12]",
                         "transfer_function.points=[[0,0,0,0,0],[0.7,0,0,0,0],[0.8,1,0.5,0.2,0.8],[1,1,1,1,0.9]]",
                         f"render.skip_empty={skip}"])
        res = pipeline.run(sc, MPI.COMM_SELF, pipeline.RunOptions(opened=device))
        images.append(res.image)
    assert seen[0] > 0.2 and seen[1] == 0.0, seen
    assert images[0][..., 3].max() > 0.2
    np.testing.assert_array_equal(images[0], images[1])


def _with_tf(sc, **kw):
    return dataclasses.replace(sc, transfer_function=dataclasses.replace(sc.transfer_function, **kw))


# transfer_function.table = N against the float64 model (which evaluates the
# exact function per sample): the largest |RGBA difference| over none, shadow,
# phong and exact, measured on this scene (the exact function: about 1e-6,
# float rounding): 256 entries 2.7e-4, 1024 1.8e-5, 4096 1.1e-5 (none is the
# largest; shadow, phong and exact 1.4e-4, 1e-5, 4e-6).  The view rays read
# the view table (a' folded in, T a running product), the light rays the
# depth table (tau1).
TABLE_MEASURED = {256: 2.7e-4, 1024: 1.8e-5, 4096: 1.1e-5}


@pytest.mark.parametrize("shading", ["none", "shadow", "phong", "exact"])
def test_tf_table_error_shrinks_with_its_resolution(device, shading):
    """A table of N entries with the opacity correction folded in: its
    error against the model falls with N (linear interpolation of the
    depth per unit distance, about 1/N^2), within 1.5x of what was measured."""
    vol = blob_volume()
    base = _opaque_scene(shading)
    want = ref.render(base, vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    errs = {}
    for n in TABLE_MEASURED:
        img, _ = kernel_render(device, _with_tf(base, table=n), vol)
        assert np.isfinite(img).all()
        errs[n] = float(np.abs(img - want).max())
    if __import__("os").environ.get("MINIAPP_MEASURE"):
        print(shading, errs)
    for n, e in errs.items():
        assert e <= 1.5 * TABLE_MEASURED[n] + MAX_ABS, (n, errs)
    assert errs[4096] < errs[256], errs


def test_skip_hidden_one_rank_same_image_fewer_rays(device):
    """shadow.skip_hidden on one rank: the image is the same to the bit, and
    the vertices it leaves out (NaN) are those visible_vertices drops."""
    vol = blob_volume()
    pts = ((0.0, 0.0, 0.0, 0.0, 0.0), (0.45, 0.9, 0.5, 0.1, 0.0), (1.0, 1.0, 1.0, 1.0, 0.9))
    base = scene_for("shadow", points=pts)
    out = {}
    for skip in (False, True):
        sc = dataclasses.replace(base, shadow=dataclasses.replace(base.shadow, skip_hidden=skip))
        img, r = kernel_render(device, sc, vol)
        out[skip] = (img, r.read_shadow(), r.shadow.local)
    np.testing.assert_array_equal(out[True][0], out[False][0])
    assert out[False][0][..., 3].max() > 0.2
    grid, full, local = out[True][1], out[False][1], out[True][2]
    done = ~np.isnan(grid)
    np.testing.assert_array_equal(grid[done], full[done])
    assert 0.0 < local.needed_fraction < 0.9 and np.isclose(done.mean(), local.needed_fraction)


def test_skip_hidden_is_recorded_only_where_it_acts(device):
    """The CSV's skip_hidden column is 1 only for shadow shading with the
    march (it read 1 for a sweep, which ignores it, so runs of the same
    work were not repeats of one another)."""
    from miniapp.decomposition import decompose
    from miniapp.pipeline import run_columns
    from miniapp.scene import load_scene
    from pathlib import Path
    sc = load_scene(Path(__file__).resolve().parents[1] / "inputs" / "default.toml")
    d = decompose((8, 8, 8), 1, (0, 0, 0), (1, 1, 1))
    got = {}
    for shading in ("shadow", "none"):
        for method in ("march", "sweep"):
            s = dataclasses.replace(sc, render=dataclasses.replace(sc.render, shading=shading),
                                    shadow=dataclasses.replace(sc.shadow, method=method,
                                                               skip_hidden=True))
            got[shading, method] = run_columns(s, 1, d, device.device, "x")["skip_hidden"]
    assert got == {("shadow", "march"): 1, ("shadow", "sweep"): 0, ("none", "march"): 0,
                   ("none", "sweep"): 0}
