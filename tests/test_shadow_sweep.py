"""shadow.method = "sweep" (cl/shadow_sweep.cl, issue 8) on one rank: the
shadow grid against the float64 model's exact T at its vertices
(tests/reference.py shadow_grid, MODEL.md 4), and the image against the
model's `exact` shading, side by side with the paper's "march"."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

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


# |T - exact T| over the 16^3 vertices, sweep_span 4 and the default
# sweep_step 3 (max / 99th percentile / mean), measured; the bounds are 1.5x.
# The march takes the model's own light samples: float rounding only
# (measured < 1e-6).  The sweep interpolates T in a grid plane every fourth
# plane along the ray and samples the segment between at its own points,
# at most three light steps apart: a smoothing of sharp shadow edges.  (With
# sweep_step 1 the maxima were 0.0731, 0.0667, 0.0703; the 99th percentiles
# and means within 6 % of these.)
SWEEP_MEASURED = {"outside": (0.1005, 0.0432, 0.00488), "inside": (0.0667, 0.0577, 0.00639),
                  "axis": (0.0777, 0.0423, 0.00642)}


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


# On this small scene, where the march is nearly exact (58 and 68 dB; a 16^3
# grid over a 20 x 18 x 22 volume), measured against the march's 58.65 /
# 68.67 dB: the default span 3 gives 58.39 / 66.72 dB, span 4 59.11 / 68.23
# (sweep_step 1: 58.99 / 68.06; span 2 with step 1, the defaults before the
# ninth session: 57.17 / 63.61).  So the default keeps the 1 dB for
# the light outside, and not for the light inside, where its smoothing shows
# at this level (1.95 dB below; docs/performance.md 3, "where the sweep is
# weak"); span 4 keeps it for both.  The bound of each case is its
# measurement's, with 0.5 dB of room where it is not the bar.
@pytest.mark.parametrize("light,span,below", [("outside", 3, 1.0), ("inside", 3, 2.5),
                                              ("outside", 4, 1.0), ("inside", 4, 1.0)])
def test_sweep_image_within_1db_of_march(device, light, span, below):
    """Sweep's PSNR against exact shading at most `below` dB under march's:
    the issue's 1 dB for the default with the light outside and for span 4;
    the default with the light inside the volume as measured."""
    vol = blob_volume()
    sc = scene_for("shadow", light=LIGHTS[light], resolution=(16, 16, 16))
    assert sc.shadow.sweep_span == 3                       # the default
    sc = dataclasses.replace(sc, shadow=dataclasses.replace(sc.shadow, sweep_span=span))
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
        print(light, span, psnr)
    assert psnr["march"] >= 30.0, psnr
    assert psnr["sweep"] >= psnr["march"] - below, psnr


def test_default_sweep_within_1db_of_march_on_the_default_scene(device):
    """The default sweep (sweep_span 3, sweep_step 3) at the issue's ratio
    of grid to volume (a 32^3 grid over the 64^3 default volume; the issue's
    is 64^3 over 128^3): PSNR against the `exact` image within 1 dB of the
    march's (measured 36.74 against 36.89 dB at 96x96; span 2 and step 1,
    the defaults before the ninth session: 36.66; at 128^3 with a 64^3 grid
    40.63 against 40.90 at 256^2, docs/performance.md 3).  `exact` is the kernels' own (test_render holds it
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
    # measured (max, mean), sweep_span 4, sweep_step 3: the point light as in
    # test_sweep_grid_near_exact_transmittance, the directional ones alike
    for (mx, mean), (bmx, bmean) in zip(errs, SWEEP_SEVERAL):
        assert mx <= 1.5 * bmx and mean <= 1.5 * bmean, errs


SWEEP_SEVERAL = [(0.1005, 0.00488), (0.1028, 0.00503), (0.0776, 0.00303)]   # sweep_step 3


@pytest.mark.parametrize("kernel", ["sweep_lanes", "sweep_level"])
@pytest.mark.parametrize("sweep_step", [0.5, 1.0, 2.0, 4.0])
def test_sweep_step_spaces_the_segment_samples(device, sweep_step, kernel):
    """shadow.sweep_step: a vertex's segment back to its face plane takes
    n = ceil(len / (sweep_step light.step)) samples, at the midpoints of n
    equal parts, each with its own length's opacity correction
    (docs/performance.md 3).  A directional light along -y: every face
    point q is a grid vertex (its bilinear weights 1, 0, 0, 0), so T(x) /
    T(q) is the segment's exp(-tau), which the float64 model sums here from
    MODEL.md 2 (trilinear value, transfer function, a' = 1 - (1 - a)^(h /
    unit)).  With the default sweep_span 3 the four steps give 10, 5, 3
    and 2 samples a segment; the model of another step differs by far more
    than the tolerance.  Both kernels:
    sweep_lanes (a CPU's) and sweep_level (one vertex per work item)."""
    from miniapp.kernels import scene_defines
    from miniapp.shadow.local import LOCAL_METHODS
    vol = blob_volume()
    light = dict(direction=(0.0, -1.0, 0.0))
    sc = scene_for("shadow", lights=[light], resolution=(16, 16, 16))
    s = dataclasses.replace(sc, shadow=dataclasses.replace(sc.shadow, method="sweep",
                                                            sweep_step=sweep_step))
    r = OneBlock(device, s, whole_block(vol), (0.0, 1.0))
    defines = scene_defines(s, device.device if kernel == "sweep_lanes" else None)
    r.shadow.local = LOCAL_METHODS["sweep"](device, r.db, r.shadow.lights, defines, s.shadow)
    assert r.shadow.local.kernel.function_name == kernel
    r.shadow_local()
    T = r.read_shadow().astype(np.float64)               # (H, W, L)
    field = ref.Field(vol)
    tf = ref.resolve_tf(sc.transfer_function, field)
    V = ref.grid_vertices(sc.shadow.resolution, field.lo, field.hi)
    span, step = sc.shadow.sweep_span, sc.lights[0].step
    # interior columns (a ray in a bounding face is marched directly), and
    # the vertices whose face plane lies inside the grid, below its top face
    # (the light's start plane, where MODEL.md 4's first sample adds to T(q))
    x = V[1:-1, :-span - 1, 1:-1]
    q = V[1:-1, span:-1, 1:-1]
    length = q[..., 1] - x[..., 1]

    def ratio(st):
        n = np.ceil(length / (st * step)).astype(int)
        tau = np.zeros(length.shape)
        for m in range(int(n.max())):
            h = length / n
            p = x.copy()
            p[..., 1] += (m + 0.5) * h
            vals, _ = field.value(p)
            _, ap = tf.classify(vals, 1.0)          # a' for ds = unit: a itself
            a = np.where(m < n, ap, 0.0)
            tau += -(h / tf.unit_distance) * np.log1p(-a)
        return np.exp(-tau)

    want = T[1:-1, span:-1, 1:-1] * ratio(sweep_step)
    got = T[1:-1, :-span - 1, 1:-1]
    assert T.min() < 0.5, "the light must cast shadows"
    assert np.abs(got - want).max() <= 3e-6       # measured 3.9e-7: float rounding
    other = 1.0 if sweep_step != 1.0 else 2.0
    assert np.abs(T[1:-1, span:-1, 1:-1] * (ratio(other) - ratio(sweep_step))).max() > 2e-4


def test_the_sweeps_tables_are_its_local_phase_not_build(monkeypatch):
    """The sweep's level tables (the vertices' order per light, the launch
    runs) are its own work, booked in shadow.local as every sample of the
    march is: made in build (SweepLocal.warm), 25-45 % of the sweep's local
    phase was left out of its time.  A stand-in that takes 0.4 s to make
    them shows where they are counted."""
    import time as _time
    from mpi4py import MPI
    from miniapp import pipeline
    from miniapp.scene import load_scene
    from miniapp.shadow import local as L
    real = L.sweep_levels

    def slow(per):
        _time.sleep(0.4)
        return real(per)

    monkeypatch.setattr(L, "sweep_levels", slow)
    root = Path(__file__).resolve().parents[1]
    sc = load_scene(root / "inputs" / "default.toml",
                    ["shadow.method=sweep", "camera.width=16", "camera.height=16",
                     "shadow.resolution=[8, 8, 8]"])
    rows = {r["phase"]: r for r in pipeline.run(sc, MPI.COMM_WORLD).records if r["frame"] == 0}
    assert rows["shadow.local"]["seconds"] >= 0.4 > rows["build"]["seconds"], rows
