"""Several lights on P ranks (MODEL.md 4-6): a point light outside, one inside
a block, a directional light, and a directional light whose rays lie in the
block planes, in one scene.

- `exact` on 8 ranks equals one rank (PSNR >= 60 dB, MODEL.md 7);
- the three exchanges x two traversals give one set of shadow grids, every
  light's (all in one collective, one launch of the global phase);
- every light's grid on 8 ranks is near the exact T at its vertices, and the
  8-rank `shadow` image near the reference's 8-rank model.

One mpiexec launch per rank count runs every configuration (tests/mpi_job.py).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import reference as R  # noqa: E402
from test_mpi import CUBE, JOB, ORIGIN, SPACING, blobs, mpirun, toml_vec, write_scene  # noqa: E402

from miniapp.decomposition import decompose
from miniapp.scene import load_scene

pytestmark = pytest.mark.mpi

MODES = [("allreduce", "all-domains"), ("allgather", "block-walk"),
         ("exit-faces", "block-walk"), ("exit-faces", "all-domains")]
LIGHTS_TOML = """
[[light]]
position = [-20.0, 40.0, 30.0]
intensity = 0.5

[[light]]
direction = [0.35, -1.0, 0.25]
intensity = 0.4
step = 0.6

[[light]]
position = {inside}
intensity = 0.3

[[light]]
direction = [1.0, 0.0, 0.0]
intensity = 0.2
"""


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    root = tmp_path_factory.mktemp("lights")
    with h5py.File(root / "cube.h5", "w") as f:
        f["/data"] = blobs(CUBE, 11, dense_at=(12, 11, 13))
    d = decompose(CUBE, 8, ORIGIN, SPACING)
    lo4, hi4 = d.bounds(4)
    inside = lo4 + np.array([0.31, 0.62, 0.45]) * (hi4 - lo4)
    scene = write_scene(root / "lights.toml", "cube.h5", position=(40.0, 30.0, 45.0),
                        look_at=(9.0, 14.75, 12.4), light=(0.0, 0.0, 0.0), fov=40.0,
                        width=40, height=40)
    text = scene.read_text()
    text = text[:text.index("[light]")] + LIGHTS_TOML.format(
        inside=json.dumps([float(v) for v in inside])) + text[text.index("[shadow]"):]
    scene.write_text(text)
    configs = {8: [{"name": "exact", "set": ['render.shading="exact"']}]
               + [{"name": f"shadow/{ex}/{tr}",
                   "set": ['render.shading="shadow"', f'shadow.exchange="{ex}"',
                           f'shadow.traversal="{tr}"']} for ex, tr in MODES]
               + [{"name": f"sweep/{ex}/{tr}",
                   "set": ['render.shading="shadow"', 'shadow.method="sweep"',
                           f'shadow.exchange="{ex}"', f'shadow.traversal="{tr}"']}
                  for ex, tr in (MODES[0], MODES[2])],
               1: [{"name": "exact", "set": ['render.shading="exact"']}]}
    out = {}
    for n, cfg in configs.items():
        path = root / f"job{n}.npz"
        p = mpirun(n, [sys.executable, JOB, scene, "--out", path, "--configs", json.dumps(cfg)])
        assert p.returncode == 0, p.stderr + p.stdout
        out[n] = np.load(path)
    with h5py.File(root / "cube.h5") as f:
        vol = f["/data"][...]
    return load_scene(scene), vol, out


def _grids(z, name, rank, nlights):
    return [z[f"{name}/grid{rank}"]] + [z[f"{name}/grid{rank}.{l}"] for l in range(1, nlights)]


def test_exact_on_eight_ranks_equals_one_rank(job):
    sc, _, out = job
    assert len(sc.lights) == 4 and sc.lights[1].directional and sc.lights[3].directional
    a, b = out[8]["exact/image"], out[1]["exact/image"]
    assert b[..., 3].max() > 0.3
    assert R.metrics(a, b)["psnr"] >= 60.0


def test_exchanges_and_traversals_agree_for_every_light(job):
    sc, _, out = job
    z = out[8]
    base = [_grids(z, "shadow/allreduce/all-domains", r, 4) for r in range(8)]
    for ex, tr in MODES[1:]:
        for r in range(8):
            for li, (g, b) in enumerate(zip(_grids(z, f"shadow/{ex}/{tr}", r, 4), base[r])):
                assert g.shape == (10, 10, 10)
                diff = float(np.abs(g - b).max())
                assert diff <= 1e-5, f"{ex}/{tr} rank {r} light {li}: {diff:.3g}"


# Measured on 8 ranks (PoCL CPU), vertices whose light ray crosses another
# block: largest |T - exact T| and the mean, per light (point outside,
# directional, point inside block 4, directional in the block planes); the
# bounds are 1.5x those.  Vertices whose ray stays in their own block are
# exact to float rounding (measured <= 1.13e-6; bound 3e-6).
CROSS_MEASURED = {0: (0.0794, 0.00492), 1: (0.235, 0.00921), 2: (0.0798, 0.00710),
                  3: (0.0386, 0.00037)}


def test_every_lights_grid_near_exact_transmittance(job):
    sc, vol, out = job
    z = out[8]
    field = R.Field(vol, ORIGIN, SPACING)
    d = decompose(CUBE, 8, ORIGIN, SPACING)
    own = {l: [] for l in range(4)}
    cross = {l: [] for l in range(4)}
    for r in range(8):
        lo, hi = d.bounds(r)
        V = R.grid_vertices(sc.shadow.resolution, lo, hi)
        grids = _grids(z, "shadow/allreduce/all-domains", r, 4)
        for l, (light, g) in enumerate(zip(sc.lights, grids)):
            e = np.abs(g - R.light_transmittance(field, sc.transfer_function, light, V))
            stays = ~R.crosses_other_domains(field, R.light_origins(field, light, V), V, lo, hi)
            own[l].append(e[stays])
            cross[l].append(e[~stays])
    for l in range(4):
        eo, ec = np.concatenate(own[l]), np.concatenate(cross[l])
        assert eo.size > 200 and ec.size > 1000, (l, eo.size, ec.size)
        mx, mean = float(ec.max()), float(ec.mean())
        assert float(eo.max()) <= 3e-6, (l, float(eo.max()))
        bmx, bmean = CROSS_MEASURED[l]
        assert mx <= 1.5 * bmx and mean <= 1.5 * bmean, (l, mx, mean)


# Measured: RMSE and largest pixel difference of the 8-rank shadow image
# from the reference's 8-rank model; bounds 3x and 2x.
SHADOW_MEASURED = (0.000905, 0.0134)


def test_shadow_image_near_the_reference_p_rank_model(job):
    sc, vol, out = job
    d = decompose(CUBE, 8, ORIGIN, SPACING)
    want = R.render(sc, vol, ORIGIN, SPACING, shading="shadow",
                    shadow_boxes=[d.bounds(r) for r in range(8)])
    img = out[8]["shadow/allreduce/all-domains/image"]
    m = R.metrics(img, want)
    worst = float(np.abs(img[..., :3] - want[..., :3]).max())
    assert want[..., 3].max() > 0.3
    assert m["rmse"] <= 3 * SHADOW_MEASURED[0] and worst <= 2 * SHADOW_MEASURED[1]
    assert m["max_alpha_diff"] <= 1e-5
    exact = out[1]["exact/image"]
    assert R.metrics(img, exact)["rmse"] < 0.5 * R.metrics(
        R.render(sc, vol, ORIGIN, SPACING, shading="none"), exact)["rmse"]


# Measured: the sweep's 8-rank image against the reference's 8-rank model
# (RMSE, largest pixel difference); bounds 1.5x.
SWEEP_MEASURED = (0.00186, 0.0159)     # march: 0.000905, 0.0134


def test_sweep_on_eight_ranks_with_every_light(job):
    """shadow.method = "sweep" with the four lights: both exchanges agree
    (they carry the same local grids), and the image stays near the model."""
    sc, vol, out = job
    z = out[8]
    for r in range(8):
        for a, b in zip(_grids(z, "sweep/allreduce/all-domains", r, 4),
                        _grids(z, "sweep/exit-faces/block-walk", r, 4)):
            assert float(np.abs(a - b).max()) <= 1e-5
    d = decompose(CUBE, 8, ORIGIN, SPACING)
    want = R.render(sc, vol, ORIGIN, SPACING, shading="shadow",
                    shadow_boxes=[d.bounds(r) for r in range(8)])
    img = z["sweep/allreduce/all-domains/image"]
    m = R.metrics(img, want)
    worst = float(np.abs(img[..., :3] - want[..., :3]).max())
    assert m["rmse"] <= 1.5 * SWEEP_MEASURED[0] and worst <= 1.5 * SWEEP_MEASURED[1]


# A directional light that grazes the plane between two blocks (1e-4 off
# it): the upper block's vertices on that plane see the lower block only
# through its face, and the ray's exit from it is ill-conditioned in t
# (t moves by ulp / 1e-4 with the rounding of the ray's start).  The global
# phase used to drop the lower block's attenuation there: 32 vertices lit
# (T = 1) where the exact T is below 0.9, a vertex 0.985 off, the image
# 0.142 off the 2-box model (cl/shadow_global.cl domain_factor now finds
# that face in space).  Measured on 2 ranks (--blocks 1 2 1), both
# exchanges, against the exact T at every vertex: max / mean 0.0448 /
# 1.22e-4 (the exit faces' interpolation, steep at this angle); the image
# against the reference's 2-box model 6.58e-3 (largest pixel); bounds 1.5x.
GRAZING_MEASURED = (0.0448, 1.22e-4, 6.58e-3)


@pytest.fixture(scope="module")
def grazing(tmp_path_factory):
    root = tmp_path_factory.mktemp("grazing")
    with h5py.File(root / "cube.h5", "w") as f:
        f["/data"] = blobs(CUBE, 11, dense_at=(12, 11, 13))
    scene = write_scene(root / "grazing.toml", "cube.h5", position=(40.0, 30.0, 45.0),
                        look_at=(9.0, 14.75, 12.4), light=(0.0, 0.0, 0.0), fov=40.0,
                        width=40, height=40)
    text = scene.read_text()
    scene.write_text(text[:text.index("[light]")] + "[light]\ndirection = [1.0, 0.0001, 0.0]\n\n"
                     + text[text.index("[shadow]"):])
    cfg = [{"name": f"{ex}/{tr}", "blocks": [1, 2, 1],
            "set": ['render.shading="shadow"', f'shadow.exchange="{ex}"', f'shadow.traversal="{tr}"']}
           for ex, tr in (MODES[0], MODES[2])]
    path = root / "job.npz"
    p = mpirun(2, [sys.executable, JOB, scene, "--out", path, "--configs", json.dumps(cfg)])
    assert p.returncode == 0, p.stderr + p.stdout
    with h5py.File(root / "cube.h5") as f:
        vol = f["/data"][...]
    return load_scene(scene), vol, np.load(path)


def test_grazing_directional_light_keeps_the_lower_blocks_attenuation(grazing):
    sc, vol, z = grazing
    field = R.Field(vol, ORIGIN, SPACING)
    d = decompose(CUBE, 2, ORIGIN, SPACING, blocks=(1, 2, 1))
    err, lit_wrong = [], 0
    for r in range(2):
        lo, hi = d.bounds(r)
        V = R.grid_vertices(sc.shadow.resolution, lo, hi)
        want = R.light_transmittance(field, sc.transfer_function, sc.lights[0], V)
        for name in ("allreduce/all-domains", "exit-faces/block-walk"):
            g = z[f"{name}/grid{r}"]
            err.append(np.abs(g - want).ravel())
            lit_wrong += int(((g > 0.999) & (want < 0.9)).sum())
        assert float(want.min()) < 0.05             # the light casts deep shadows
    err = np.concatenate(err)
    assert lit_wrong == 0
    assert float(err.max()) <= 1.5 * GRAZING_MEASURED[0], float(err.max())
    assert float(err.mean()) <= 1.5 * GRAZING_MEASURED[1], float(err.mean())
    ideal = R.render(sc, vol, ORIGIN, SPACING, shading="shadow",
                     shadow_boxes=[d.bounds(r) for r in range(2)])
    worst = float(np.abs(z["allreduce/all-domains/image"] - ideal)[..., :3].max())
    assert ideal[..., 3].max() > 0.3
    assert worst <= 1.5 * GRAZING_MEASURED[2], worst


# Directional lights whose rays lie in the plane between two blocks (y)
# and graze a face of the volume (x hi), 1e-3 and 1e-4 off it: the upper
# block's vertices on that plane and face see the upper block's own samples
# (MODEL.md 3) only through its lower face, which exit-faces sends, while
# its exit at t1 is the volume's face, which it does not; t1 is off by
# ulp / 1e-3.  exit-faces used to drop that block's attenuation there (T = 1
# where the exact T is 0.18-0.60; the image 38 dB against the 2-box model,
# 28 dB at 1e-4; cl/shadow_global.cl domain_factor, on_closed_box).
def _constant_volume_job(root, position, lights_toml, blocks, res, modes):
    """2 ranks over a constant 0.4 volume, directional lights `lights_toml`,
    one run per (exchange, traversal) in `modes`: the scene and the job's npz."""
    with h5py.File(root / "const.h5", "w") as f:
        f["/data"] = np.full((CUBE[2], CUBE[1], CUBE[0]), 0.4)
    scene = write_scene(root / "scene.toml", "const.h5", position=position,
                        look_at=(9.0, 14.75, 12.4), light=(0.0, 0.0, 0.0), fov=40.0,
                        width=40, height=40, res=res)
    text = scene.read_text()
    scene.write_text(text[:text.index("[light]")] + lights_toml + text[text.index("[shadow]"):])
    cfg = [{"name": f"{ex}/{tr}", "blocks": list(blocks),
            "set": ['render.shading="shadow"', f'shadow.exchange="{ex}"', f'shadow.traversal="{tr}"']}
           for ex, tr in modes]
    path = root / "job.npz"
    p = mpirun(2, [sys.executable, JOB, scene, "--out", path, "--configs", json.dumps(cfg)])
    assert p.returncode == 0, p.stderr + p.stdout
    return load_scene(scene), np.load(path)


@pytest.fixture(scope="module")
def grazing_face(tmp_path_factory):
    return _constant_volume_job(tmp_path_factory.mktemp("grazing_face"), (45.0, 14.75, 12.4),
                                "[[light]]\ndirection = [0.001, 0.0, -1.0]\n\n"
                                "[[light]]\ndirection = [0.0001, 0.0, -1.0]\n\n",
                                (1, 2, 1), (8, 8, 8),
                                (MODES[0], ("exit-faces", "all-domains"), MODES[2]))


def test_exit_faces_keep_a_blocks_attenuation_for_light_grazing_the_volumes_face(grazing_face):
    sc, z = grazing_face
    vol = np.full((CUBE[2], CUBE[1], CUBE[0]), 0.4)
    field = R.Field(vol, ORIGIN, SPACING)
    d = decompose(CUBE, 2, ORIGIN, SPACING, blocks=(1, 2, 1))
    for r in range(2):
        lo, hi = d.bounds(r)
        V = R.grid_vertices(sc.shadow.resolution, lo, hi)
        for li, light in enumerate(sc.lights):
            want = R.light_transmittance(field, sc.transfer_function, light, V)
            assert float(want.min()) < 0.2                   # deep shadows
            for name in ("allreduce/all-domains", "exit-faces/all-domains",
                         "exit-faces/block-walk"):
                g = z[f"{name}/grid{r}" + (f".{li}" if li else "")]
                err = float(np.abs(g - want).max())     # measured 4.7e-4 (allreduce's
                assert err < 1e-3, (name, r, li, err)   # grazing face), 1.1e-7 (exit-faces)
    ideal = R.render(sc, vol, ORIGIN, SPACING, shading="shadow",
                     shadow_boxes=[d.bounds(r) for r in range(2)])
    for name in ("exit-faces/all-domains", "exit-faces/block-walk"):
        assert R.metrics(z[f"{name}/image"], ideal)["psnr"] >= 40.0, name


# A directional light 1e-4 off the plane between two blocks (z), crossing
# into the upper block there: float32 puts the last sample of a ray that
# ends on the plane (1e-7 short of it in float64) on the plane, so it is the
# upper block's (MODEL.md 3).  Every exchange and traversal dropped it for
# the lower block's copies of those vertices (T 0.035 off the exact at 24
# of them, the image 0.018 off the 2-box model; allreduce/all-domains kept
# it by the chance of an ill-conditioned t0 at x = lo only).  A vertex on a
# block's closed box now reads that block's local T at it, which holds
# exactly the samples the block owns (cl/shadow_global.cl domain_factor,
# the blocks ahead of x in the walk), and exit-faces sends the entry faces
# of a plane a light grazes (exchange.GRAZING).
@pytest.fixture(scope="module")
def grazing_entry(tmp_path_factory):
    return _constant_volume_job(tmp_path_factory.mktemp("grazing_entry"), (-30.0, 14.75, 12.4),
                                "[light]\ndirection = [0.0, -1.0, 0.0001]\n\n", (1, 1, 2),
                                (6, 6, 6), MODES)


def test_a_light_grazing_into_a_block_keeps_its_samples_on_the_plane(grazing_entry):
    sc, z = grazing_entry
    vol = np.full((CUBE[2], CUBE[1], CUBE[0]), 0.4)
    field = R.Field(vol, ORIGIN, SPACING)
    d = decompose(CUBE, 2, ORIGIN, SPACING, blocks=(1, 1, 2))
    ideal = R.render(sc, vol, ORIGIN, SPACING, shading="shadow",
                     shadow_boxes=[d.bounds(r) for r in range(2)])
    for ex, tr in MODES:
        name = f"{ex}/{tr}"
        for r in range(2):
            lo, hi = d.bounds(r)
            want = R.light_transmittance(field, sc.transfer_function, sc.lights[0],
                                         R.grid_vertices(sc.shadow.resolution, lo, hi))
            err = float(np.abs(z[f"{name}/grid{r}"] - want).max())
            assert err < 1e-5, (name, r, err)                     # measured 1.7e-8
        assert float(np.abs(z[f"{name}/image"] - ideal).max()) < 1e-5, name


@pytest.fixture(scope="module")
def on_a_plane(tmp_path_factory):
    """A point light on the plane between two blocks in float32, off it in
    float64: spacing 0.1, the plane at 3 * 0.1 = 0.30000000000000004 and
    the light at x = 0.3 (one float32 number).  2 ranks, --blocks 2 1 1."""
    root = tmp_path_factory.mktemp("plane")
    dims = (7, 9, 9)
    with h5py.File(root / "plane.h5", "w") as f:
        f["/data"] = blobs(dims, 5, dense_at=(3, 4, 4))
    text = write_scene(root / "plane.toml", "plane.h5", position=(0.3, 1.6, 1.5),
                       look_at=(0.3, 0.4, 0.4), light=(0.3, 0.4, 0.4), fov=50.0,
                       width=40, height=40, res=(8, 8, 8)).read_text()
    text = text.replace(f"origin = {toml_vec(ORIGIN)}", "origin = [0.0, 0.0, 0.0]")
    text = text.replace(f"spacing = {toml_vec(SPACING)}", "spacing = [0.1, 0.1, 0.1]")
    text = text.replace("step = 0.5", "step = 0.05")
    assert "spacing = [0.1, 0.1, 0.1]" in text and "step = 0.05" in text, text
    (root / "plane.toml").write_text(text)
    cfg = [{"name": f"{ex}/{tr}", "blocks": [2, 1, 1],
            "set": ['render.shading="shadow"', f'shadow.exchange="{ex}"', f'shadow.traversal="{tr}"']}
           for ex, tr in MODES]
    path = root / "job.npz"
    p = mpirun(2, [sys.executable, JOB, root / "plane.toml", "--out", path, "--configs",
                   json.dumps(cfg)])
    assert p.returncode == 0, p.stderr + p.stdout
    return np.load(path)


def test_point_light_on_a_block_plane_in_float32_gets_every_face_it_needs(on_a_plane):
    """shadow.exchange = exit-faces sends the face the other domain reads
    for a light that the global phase sees on their shared plane (float32)
    though float64 puts it off it (exchange.exit_faces): every exchange and
    traversal gives the same grids and image.  Before, block 1 did not send
    its x-lo face, block 0's global phase dropped its attenuation, and the
    image was 0.43 off allreduce's."""
    z = on_a_plane
    base = "allreduce/all-domains"
    assert z[f"{base}/image"][..., 3].max() > 0.3
    for ex, tr in MODES[1:]:
        for r in range(2):
            assert float(np.abs(z[f"{ex}/{tr}/grid{r}"] - z[f"{base}/grid{r}"]).max()) <= 1e-6
        assert float(np.abs(z[f"{ex}/{tr}/image"] - z[f"{base}/image"]).max()) <= 1e-6, (ex, tr)
