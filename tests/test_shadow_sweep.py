"""shadow.method = "sweep" (cl/shadow_sweep.cl, issue 8) on one rank: the
shadow grid against the float64 model's exact T at its vertices
(tests/reference.py shadow_grid, MODEL.md 4), and the image against the
model's `exact` shading, side by side with the paper's "march"."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

import reference as ref
from blocks import OneBlock, whole_block
from test_render import blob_volume, scene_for

LIGHTS = {"outside": (-15.0, 40.0, 5.0), "inside": (6.3, 11.2, 8.7),
          "axis": (9.5, -30.0, 10.5)}      # straight below: rays in the grid's planes


def _grids(device, light, span=4, res=(16, 16, 16), table=0):
    vol = blob_volume()
    sc = scene_for("shadow", light=light, resolution=res)
    sc = dataclasses.replace(sc, transfer_function=dataclasses.replace(sc.transfer_function,
                                                                       table=table))
    out = {}
    for method in ("march", "sweep"):
        s = dataclasses.replace(sc, shadow=dataclasses.replace(sc.shadow, method=method,
                                                                sweep_span=span))
        r = OneBlock(device, s, whole_block(vol), (0.0, 1.0))
        r.shadow_local()
        out[method] = r.read_shadow().astype(np.float64)
    field = ref.Field(vol)
    exact = ref.shadow_grid(field, sc.transfer_function, np.asarray(light, float),
                            sc.lights[0].step, res, field.lo, field.hi)
    return out, exact


# |T - exact T| over the 16^3 vertices, sweep_span 4, the default (max / 99th
# percentile / mean), measured; the bounds are 1.5x.  The march takes the model's own light
# samples: float rounding only (measured < 1e-6).  The sweep interpolates T in
# a grid plane every fourth plane along the ray and samples the segment
# between at its own points: a smoothing of sharp shadow edges.
SWEEP_MEASURED = {"outside": (0.0731, 0.0419, 0.00473), "inside": (0.0667, 0.0611, 0.00687),
                  "axis": (0.0703, 0.0421, 0.00636)}


@pytest.mark.parametrize("light", list(LIGHTS))
def test_sweep_grid_near_exact_transmittance(device, light):
    got, exact = _grids(device, LIGHTS[light])
    assert exact.min() < 0.3, "the light must cast shadows"
    assert np.abs(got["march"] - exact).max() <= 3e-6
    err = np.abs(got["sweep"] - exact)
    m = (float(err.max()), float(np.percentile(err, 99)), float(err.mean()))
    if os.environ.get("MINIAPP_MEASURE"):
        print(light, m)
    for name, v, bound in zip(("max", "p99", "mean"), m, SWEEP_MEASURED[light]):
        assert v <= 1.5 * bound, f"{light}: {name} |T - exact T| {v:.3g} > 1.5 x {bound:.3g}"
    assert np.isfinite(got["sweep"]).all() and got["sweep"].min() >= 0.0
    assert got["sweep"].max() <= 1.0


@pytest.mark.parametrize("light", list(LIGHTS))
def test_sweep_with_the_table_near_exact_transmittance(device, light):
    """With transfer_function.table the sweep's segments take four samples
    at a time in float4 lanes (cl/shadow_sweep.cl segment_depth): the grid
    keeps the sweep's bounds against the exact T, and stays within the
    table's own error of the sweep through the exact function."""
    got, exact = _grids(device, LIGHTS[light], table=1024)
    plain, _ = _grids(device, LIGHTS[light])
    err = np.abs(got["sweep"] - exact)
    m = (float(err.max()), float(np.percentile(err, 99)), float(err.mean()))
    for name, v, bound in zip(("max", "p99", "mean"), m, SWEEP_MEASURED[light]):
        assert v <= 1.5 * bound, f"{light}: {name} |T - exact T| {v:.3g} > 1.5 x {bound:.3g}"
    d = float(np.abs(got["sweep"] - plain["sweep"]).max())
    assert 0.0 < d <= 1e-4, d                  # the table's error, and not the same code
    assert np.abs(got["march"] - exact).max() <= 1e-4


# sweep_span 4 on this small scene, where the march is nearly exact (58 and
# 68 dB): measured 58.99 / 68.06 dB against the march's 58.65 / 68.67 (the
# default span 2: 57.17 / 63.61, the smoothing shows at this level).
@pytest.mark.parametrize("light", ["outside", "inside"])
def test_sweep_image_within_1db_of_march(device, light):
    """The issue's bar: sweep's PSNR against exact shading within 1 dB of march's."""
    vol = blob_volume()
    sc = scene_for("shadow", light=LIGHTS[light], resolution=(16, 16, 16))
    sc = dataclasses.replace(sc, shadow=dataclasses.replace(sc.shadow, sweep_span=4))
    want = ref.render(sc, vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), shading="exact")
    psnr = {}
    for method in ("march", "sweep"):
        s = dataclasses.replace(sc, shadow=dataclasses.replace(sc.shadow, method=method))
        r = OneBlock(device, s, whole_block(vol), (0.0, 1.0))
        r.shadow_local()
        (x, y, w, h), part = r.render()
        img = np.zeros((sc.camera.height, sc.camera.width, 4), np.float32)
        img[y:y + h, x:x + w] = part
        psnr[method] = ref.metrics(img, want)["psnr"]
    if os.environ.get("MINIAPP_MEASURE"):
        print(light, psnr)
    assert psnr["march"] >= 30.0, psnr
    assert psnr["sweep"] >= psnr["march"] - 1.0, psnr


def test_default_sweep_within_1db_of_march_on_the_default_scene(device):
    """The default sweep_span (2) at the issue's ratio of grid to volume (a
    32^3 grid over the 64^3 default volume; the issue's is 64^3 over 128^3):
    PSNR against the `exact` image within 1 dB of the march's (measured
    36.66 against 36.89 dB at 96x96; at 128^3 with a 64^3 grid 38.25
    against 38.76, docs/performance.md).  `exact` is the kernels' own (test_render holds it
    to the float64 model at 100 dB)."""
    from pathlib import Path
    from mpi4py import MPI
    from miniapp import pipeline
    from miniapp.scene import load_scene
    scene = Path(__file__).resolve().parents[1] / "inputs" / "default.toml"
    base = ["camera.width=96", "camera.height=96"]
    img = {}
    for name, sets in (("exact", ["render.shading=exact"]), ("march", []),
                       ("sweep", ["shadow.method=sweep"])):
        sc = load_scene(scene, base + sets)
        img[name] = pipeline.run(sc, MPI.COMM_SELF, pipeline.RunOptions(opened=device)).image
    psnr = {m: ref.metrics(img[m], img["exact"])["psnr"] for m in ("march", "sweep")}
    if os.environ.get("MINIAPP_MEASURE"):
        print(psnr)
    assert psnr["march"] >= 25.0, psnr
    assert psnr["sweep"] >= psnr["march"] - 1.0, psnr


def test_sweep_several_lights_with_a_directional_one(device):
    """Several lights, one of them directional (MODEL.md 4): each light's grid
    swept separately (its own levels, its grid at l L W H), each near the
    exact T as the single point lights above are; a directional light along
    a grid axis (rays in the grid's planes) too."""
    vol = blob_volume()
    lights = [dict(position=LIGHTS["outside"]), dict(direction=(0.35, -1.0, 0.25)),
              dict(direction=(0.0, -1.0, 0.0))]
    sc = scene_for("shadow", lights=lights, resolution=(16, 16, 16))
    s = dataclasses.replace(sc, shadow=dataclasses.replace(sc.shadow, method="sweep",
                                                            sweep_span=4))
    r = OneBlock(device, s, whole_block(vol), (0.0, 1.0))
    r.shadow_local()
    grids = r.read_shadows().astype(np.float64)
    march = OneBlock(device, sc, whole_block(vol), (0.0, 1.0))
    march.shadow_local()
    marched = march.read_shadows().astype(np.float64)
    field = ref.Field(vol)
    V = ref.grid_vertices(sc.shadow.resolution, field.lo, field.hi)
    errs = []
    for light, g in zip(sc.lights, grids):
        exact = ref.light_transmittance(field, sc.transfer_function, light, V)
        assert exact.min() < 0.3, "every light casts shadows"
        assert np.abs(marched[len(errs)] - exact).max() <= 3e-6       # march: rounding only
        e = np.abs(g - exact)
        errs.append((float(e.max()), float(e.mean())))
    if os.environ.get("MINIAPP_MEASURE"):
        print(errs)
    # measured (max, mean), sweep_span 4: the point light as in
    # test_sweep_grid_near_exact_transmittance, the directional ones alike
    for (mx, mean), (bmx, bmean) in zip(errs, SWEEP_SEVERAL):
        assert mx <= 1.5 * bmx and mean <= 1.5 * bmean, errs


SWEEP_SEVERAL = [(0.0731, 0.00473), (0.0842, 0.00497), (0.0674, 0.00296)]
