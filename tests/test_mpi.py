"""The distributed pipeline under mpiexec (paper section 3, MODEL.md 6 and 7).

- `none` and `exact` on P = 2, 3, 4, 8 ranks and on a forced thin
  decomposition match the one-rank image (PSNR >= 60 dB, MODEL.md 7), for
  cameras outside the volume, on its faces, inside it and at the corner
  where the 2 x 2 x 2 blocks meet;
- the three face exchanges x the two global traversals give one shadow
  volume, for a light outside, on a block face, at a block corner, inside a
  block (tests/mpi_job.py runs all of them in one launch);
- every vertex of the P-rank shadow grids against the reference's exact T,
  and the `shadow` image on 1, 2 and 8 ranks against the reference's model
  of that many ranks, with bounds measured and stated where they are used;
- the timings CSV: every rank, phase and frame; bytes of the exchanges;
- a bad decomposition: a non-zero exit on every rank, one line, no hang.

Everything is small (PoCL on the CPU, ranks oversubscribed): volumes of
~25^3 vertices, 48^2 images, shadow grids of 10^3.  Each mpiexec costs
seconds, so one launch renders several frames (--frames, an orbit chosen to
pass inside the volume and over its faces) and one-rank images are shared.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

try:
    import miniapp  # noqa: F401
except ImportError:  # plain `pytest` from elsewhere: the repository root is ours
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from miniapp import registry, timing
from miniapp.decomposition import decompose
from miniapp.pipeline import orbit_cameras
from miniapp.scene import load_scene

sys.path.insert(0, str(Path(__file__).resolve().parent))
import reference as R  # noqa: E402

pytestmark = pytest.mark.mpi

BIN = Path(sys.executable).parent
MPIEXEC = BIN / "mpiexec"
RENDER = BIN / "miniapp-render"
JOB = Path(__file__).resolve().parent / "mpi_job.py"
TIMEOUT = 300

# World geometry shared by the volumes: anisotropic spacing and an origin off
# zero, so that index/world mix-ups show.  The cube has 24 x 22 x 26 cells:
# on 8 ranks (2 x 2 x 2) the blocks meet at vertex (12, 11, 13).
ORIGIN = (-3.0, 1.0, 2.0)
SPACING = (1.0, 1.25, 0.8)
CUBE = (25, 23, 27)            # (nx, ny, nz) vertices
THIN = (25, 23, 5)             # 4 cells along z: --blocks 1 1 4 is one cell per block
FRAMES = 4
TF_POINTS = [[0.0, 0.0, 0.0, 0.0, 0.0], [0.25, 0.9, 0.5, 0.2, 0.0],
             [0.5, 0.9, 0.9, 0.6, 0.25], [0.8, 0.3, 0.6, 1.0, 0.6], [1.0, 1.0, 1.0, 1.0, 0.9]]


def blobs(dims, seed, dense_at=None):
    """A smooth field in [0, 1] of numpy shape (nz, ny, nx): a sum of Gaussians,
    and a dense one centred on vertex `dense_at` (x, y, z) if given."""
    nx, ny, nz = dims
    z, y, x = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    rng = np.random.default_rng(seed)
    v = np.zeros((nz, ny, nx))
    for _ in range(14):
        c = rng.uniform(0, 1, 3) * (np.array(dims) - 1)
        r = rng.uniform(2.0, 5.0)
        v += rng.uniform(0.5, 1.0) * np.exp(-((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2)
                                             / (2 * r * r))
    v /= v.max()
    if dense_at is not None:
        c = dense_at
        v = np.maximum(v, 0.95 * np.exp(-((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2)
                                        / (2 * 2.0 ** 2)))
    return v.astype(np.float32)


def world(dims, index):
    return tuple(o + i * s for o, i, s in zip(ORIGIN, index, SPACING))


def toml_vec(v):
    return "[" + ", ".join(repr(float(x)) for x in v) + "]"


def write_scene(path: Path, volume: str, *, position, look_at, light, shading="none",
                res=(10, 10, 10), width=48, height=48, fov=55.0, exchange="allreduce",
                traversal="block-walk"):
    path.write_text(f"""
[volume]
file = "{volume}"
dataset = "/data"
origin = {toml_vec(ORIGIN)}
spacing = {toml_vec(SPACING)}

[transfer_function]
range = [0.0, 1.0]
points = {json.dumps(TF_POINTS)}

[camera]
position = {toml_vec(position)}
look_at = {toml_vec(look_at)}
up = [0.0, 1.0, 0.0]
fov = {fov}
width = {width}
height = {height}

[render]
shading = "{shading}"
step = 0.5
ambient = 0.2

[light]
position = {toml_vec(light)}

[shadow]
resolution = {list(res)}
exchange = "{exchange}"
traversal = "{traversal}"
""")
    return path


def mpirun(n, args, timeout=TIMEOUT):
    cmd = [str(MPIEXEC), "-n", str(n), *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


# ---------------------------------------------------------------------------
# Fixtures: volumes, scenes and a cache of rendered frames (one launch each)


class Work:
    def __init__(self, root: Path):
        self.root = root
        self.cache: dict = {}
        with h5py.File(root / "cube.h5", "w") as f:
            # Dense where the 8 blocks meet: a light there shades strongly.
            f["/data"] = blobs(CUBE, 11, dense_at=(12, 11, 13))
        with h5py.File(root / "thin.h5", "w") as f:
            f["/data"] = blobs(THIN, 12)
        # The cube's orbit: about look_at, radius 10.4 round the y axis, so
        # frame 0 sits at the corner where the eight blocks of 2 x 2 x 2 meet,
        # frame 1 on the volume's z-lo face, frame 2 outside, frame 3 on its
        # z-hi face (world z of the faces: 2 and 22.8).
        corner = world(CUBE, (12, 11, 13))
        r = corner[2] - ORIGIN[2]                   # 10.4
        self.cube_camera = dict(position=corner, look_at=(corner[0] - r, corner[1], corner[2]))
        self.light = (-20.0, 40.0, 30.0)
        write_scene(root / "cube.toml", "cube.h5", light=self.light, **self.cube_camera)
        # The thin slab (z from 2 to 5.2, blocks 0.8 thick): frame 0 inside, on
        # the plane between blocks 1 and 2; the others outside, below, beside, above.
        mid = world(THIN, (12, 11, 2))
        self.thin_camera = dict(position=mid, look_at=(mid[0] - 10.4, mid[1], mid[2]))
        write_scene(root / "thin.toml", "thin.h5", light=self.light, **self.thin_camera)

    def frames(self, volume: str, n: int, shading: str, blocks=None, extra=()) -> list[np.ndarray]:
        """The FRAMES images of `volume`'s scene on n ranks (one launch, cached)."""
        key = (volume, n, shading, tuple(blocks or ()), tuple(extra))
        if key not in self.cache:
            tag = "-".join(map(str, key[:3])) + ("-b" + "x".join(map(str, blocks)) if blocks else "")
            tag += f"-{len(self.cache)}"
            out = self.root / f"{tag}-{{frame}}.npy"
            args = [RENDER, self.root / f"{volume}.toml", "--set", f'render.shading="{shading}"',
                    "--frames", FRAMES, "--output", out, *extra]
            if blocks:
                args += ["--blocks", *blocks]
            p = mpirun(n, args)
            assert p.returncode == 0, p.stderr + p.stdout
            self.cache[key] = [np.load(str(out).format(frame=f)) for f in range(FRAMES)]
        return self.cache[key]


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return Work(tmp_path_factory.mktemp("mpi"))


def test_orbit_covers_inside_faces_and_outside(work):
    """The frames are the cases asked for (camera at a block corner, on the
    volume's faces, outside), and the one-rank images show something."""
    sc = load_scene(work.root / "cube.toml")
    cams = orbit_cameras(sc.camera, FRAMES)
    lo, hi = np.array(ORIGIN), np.array(world(CUBE, np.array(CUBE) - 1))
    d = decompose(CUBE, 8, ORIGIN, SPACING)
    eye = [np.array(c.position) for c in cams]
    corner = d.bounds(0)[1]                     # block 0's upper corner: the grid's centre
    np.testing.assert_allclose(eye[0], corner, atol=1e-12)
    assert abs(eye[1][2] - lo[2]) < 1e-9 and abs(eye[3][2] - hi[2]) < 1e-9
    assert np.all(eye[1] >= lo - 1e-9) and np.all(eye[1] <= hi + 1e-9)
    assert eye[2][0] < lo[0]
    for img in work.frames("cube", 1, "none"):
        assert img.shape == (48, 48, 4) and np.isfinite(img).all()
        assert img[..., 3].max() > 0.3


# ---------------------------------------------------------------------------
# 1. none and exact: P ranks == one rank (MODEL.md 7)

CASES = [("cube", 2, None), ("cube", 3, None), ("cube", 4, None), ("cube", 8, None),
         ("cube", 4, (4, 1, 1)), ("thin", 4, (1, 1, 4))]


@pytest.mark.parametrize("shading", ["none", "exact"])
@pytest.mark.parametrize("volume,n,blocks", CASES,
                         ids=[f"{v}-P{n}" + ("-" + "x".join(map(str, b)) if b else "")
                              for v, n, b in CASES])
def test_image_matches_one_rank(work, volume, n, blocks, shading):
    one = work.frames(volume, 1, shading)
    many = work.frames(volume, n, shading, blocks)
    for f, (a, b) in enumerate(zip(many, one)):
        m = R.metrics(a, b)
        assert m["psnr"] >= 60.0, f"frame {f}: PSNR {m['psnr']:.1f} dB"
        assert m["max_alpha_diff"] <= 1e-4, f"frame {f}: alpha differs by {m['max_alpha_diff']}"
    assert max(float(img[..., 3].max()) for img in one) > 0.3


@pytest.mark.parametrize("shading", ["none", "shadow"])
def test_table_path_on_eight_ranks(work, shading):
    """transfer_function.table on 8 ranks: within the table's error of the
    exact function's 8-rank image (measured 1.75e-4 over the 4 frames, both
    modes: this transfer function is steeper than test_options' 1.8e-5
    scene; bound 3e-4; the shadow volume's light rays read the depth table
    too); and for `none`, which has no shadow
    grid per rank, the one-rank table image to rounding (every rank builds
    the same tables)."""
    table = ("--set", "transfer_function.table=1024")
    many = work.frames("cube", 8, shading, extra=table)
    exact_fn = work.frames("cube", 8, shading)
    one = work.frames("cube", 1, shading, extra=table) if shading == "none" else many
    for f, (a, b, c) in enumerate(zip(many, one, exact_fn)):
        assert R.metrics(a, b)["psnr"] >= 60.0, f"frame {f}"
        assert float(np.abs(a - c).max()) <= 3e-4, f"frame {f}: {np.abs(a - c).max():.3g}"
        assert not np.array_equal(a, c)          # the option reached the kernels
    assert max(float(img[..., 3].max()) for img in many) > 0.3


@pytest.mark.parametrize("n", [1, 3])
def test_auto_range_is_the_whole_fields_range(work, n):
    """transfer_function.range = "auto" (MODEL.md 1): the whole field's finite
    min and max, reduced over the ranks, on a field off [0, 1] whose extremes
    lie in different blocks and one NaN: the image is the float64 model's
    with range None (nanmin, nanmax), and not the one of any rank's own range
    (each block's min and max taken alone)."""
    path = work.root / "auto.h5"
    if not path.exists():
        v = blobs(CUBE, 13).astype(np.float64) * 7.0 + 3.0
        v[0, 0, 0], v[-1, -1, -1], v[13, 11, 12] = 1.5, 12.0, np.nan   # (z, y, x)
        with h5py.File(path, "w") as f:
            f["/data"] = v.astype(np.float32)
        write_scene(work.root / "auto.toml", "auto.h5", light=work.light, **work.cube_camera)
    out = work.root / f"auto-{n}.npy"
    p = mpirun(n, [RENDER, work.root / "auto.toml", "--set", "transfer_function.range=auto",
                   "--output", out])
    assert p.returncode == 0, p.stderr + p.stdout
    img = np.load(out)
    sc = load_scene(work.root / "auto.toml")
    with h5py.File(path) as f:
        vol = f["/data"][...]
    assert (float(np.nanmin(vol)), float(np.nanmax(vol))) == (1.5, 12.0)

    def model(rng):
        s = dataclasses.replace(sc, transfer_function=dataclasses.replace(
            sc.transfer_function, range=rng))
        return R.render(s, vol, ORIGIN, SPACING, shading="none")
    ref = model(None)
    assert float(np.abs(img - ref).max()) <= 2e-5
    assert float(ref[..., 3].max()) > 0.3
    # Each rank's own range, its held values alone, gives another image: the
    # reduction over the ranks is what the test sees.
    d = decompose(CUBE, 3, ORIGIN, SPACING)
    for b in d.blocks:
        (x0, y0, z0), (x1, y1, z1) = b.ghost_lo, b.ghost_hi
        blk = vol[z0:z1 + 1, y0:y1 + 1, x0:x1 + 1]
        own = (float(np.nanmin(blk)), float(np.nanmax(blk)))
        assert own != (1.5, 12.0)
        assert float(np.abs(model(own) - ref).max()) > 1e-2


# ---------------------------------------------------------------------------
# 2. exchange modes x traversals: one shadow volume (P = 8)

MODES = [(e, t) for e in ("allreduce", "allgather", "exit-faces")
         for t in ("all-domains", "block-walk")]


def _lights():
    d = decompose(CUBE, 8, ORIGIN, SPACING)
    corner = d.bounds(0)[1]                                  # where the 8 blocks meet
    lo4, hi4 = d.bounds(4)                                   # block (0, 0, 1)
    face = (lo4 + hi4) / 2 + np.array([0.13, -0.21, 0.0]) * (hi4 - lo4)
    face[2] = lo4[2]                                         # on its z-lo face, z = 12.4
    inside = lo4 + np.array([0.31, 0.62, 0.45]) * (hi4 - lo4)
    return {"outside": (-20.0, 40.0, 30.0), "face": tuple(face), "corner": tuple(corner),
            "inside": tuple(inside),
            # Just off the corner: a yardstick for the corner's accuracy.
            "near-corner": tuple(corner + np.array([0.01, 0.01, 0.01]))}


@pytest.fixture(scope="module")
def shadow_job(work):
    """One launch on 8 ranks: every light x every mode x every traversal."""
    lights = _lights()
    configs = []
    for ln, lp in lights.items():
        modes = MODES if ln != "near-corner" else MODES[:1]
        for ex, tr in modes:
            configs.append({"name": f"{ln}/{ex}/{tr}",
                            "set": [f"light.position={toml_vec(lp)}", f'shadow.exchange="{ex}"',
                                    f'shadow.traversal="{tr}"', 'render.shading="shadow"',
                                    "camera.width=8", "camera.height=8"]})
        if ln != "near-corner":
            # shadow.method = "sweep" (issue 8), through the same exchanges
            for ex, tr in (MODES[0], MODES[-1]):
                configs.append({"name": f"{ln}/{ex}/{tr}/sweep",
                                "set": [f"light.position={toml_vec(lp)}", f'shadow.exchange="{ex}"',
                                        f'shadow.traversal="{tr}"', 'render.shading="shadow"',
                                        'shadow.method="sweep"', "camera.width=8", "camera.height=8"]})
    # shadow.skip_hidden (issue 8), with and without, a 24^2 image.
    for ln in ("outside", "inside"):
        for skip in ("false", "true"):
            configs.append({"name": f"{ln}/hidden-{skip}",
                            "set": [f"light.position={toml_vec(lights[ln])}",
                                    'render.shading="shadow"', f"shadow.skip_hidden={skip}",
                                    "camera.width=24", "camera.height=24"]})
    cfg = work.root / "shadow-configs.json"
    cfg.write_text(json.dumps(configs))
    out = work.root / "shadow-job.npz"
    p = mpirun(8, [sys.executable, JOB, work.root / "cube.toml", "--out", out, "--configs", cfg])
    assert p.returncode == 0, p.stderr + p.stdout
    z = np.load(out)
    grids = {c["name"]: [z[f"{c['name']}/grid{r}"] for r in range(8)] for c in configs}
    bounds = [z[f"{configs[0]['name']}/bounds{r}"] for r in range(8)]
    assert tuple(z[f"{configs[0]['name']}/blocks"]) == (2, 2, 2)
    return lights, grids, bounds


@pytest.mark.parametrize("light", ["outside", "inside"])
def test_skip_hidden_marches_only_what_visible_samples_read(work, shadow_job, light):
    """shadow.skip_hidden on 8 ranks: the image is the same to the bit; the
    vertices computed hold the same T to the bit, the others NaN, and every
    grid's faces (which the other ranks read) are computed."""
    z = np.load(work.root / "shadow-job.npz")
    on, off = f"{light}/hidden-true", f"{light}/hidden-false"
    assert z[f"{off}/image"][..., 3].max() > 0.1
    np.testing.assert_array_equal(z[f"{on}/image"], z[f"{off}/image"])
    skipped = 0
    for r in range(8):
        g, want = z[f"{on}/grid{r}"], z[f"{off}/grid{r}"]
        done = ~np.isnan(g)
        np.testing.assert_array_equal(g[done], want[done])
        for face in (g[0], g[-1], g[:, 0], g[:, -1], g[:, :, 0], g[:, :, -1]):
            assert not np.isnan(face).any()
        skipped += int((~done).sum())
    assert skipped > 0


@pytest.mark.parametrize("light", ["outside", "face", "corner", "inside"])
def test_exchange_modes_and_traversals_agree(shadow_job, light):
    _, grids, _ = shadow_job
    base = grids[f"{light}/allreduce/all-domains"]
    for ex, tr in MODES:
        g = grids[f"{light}/{ex}/{tr}"]
        for r in range(8):
            assert g[r].shape == (10, 10, 10)
            diff = float(np.abs(g[r] - base[r]).max())
            assert diff <= 1e-5, f"{ex}/{tr} rank {r}: max |diff| {diff:.3g} from allreduce/all-domains"


def _reference_grids(work, light, bounds):
    sc = load_scene(work.root / "cube.toml")
    with h5py.File(work.root / "cube.h5") as f:
        field = R.Field(f["/data"][...], ORIGIN, SPACING)
    return [R.shadow_grid(field, sc.transfer_function, np.asarray(light, float), sc.lights[0].step,
                          (10, 10, 10), b[:3], b[3:]) for b in bounds]


def _crosses_others(light, box_lo, box_hi):
    """(H, W, L) bool: does the light ray to each vertex of the box's 10^3 grid
    cross the volume outside the box (another domain: the global phase's
    work)?  Else the local phase alone gives its T."""
    L = np.asarray(light, float)
    V = R.grid_vertices((10, 10, 10), box_lo, box_hi)
    field = R.Field(np.zeros(CUBE[::-1]), ORIGIN, SPACING)
    return R.crosses_other_domains(field, np.broadcast_to(L, V.shape), V, box_lo, box_hi)


# Every vertex of every rank's grid against the reference's exact T (float64,
# MODEL.md 4).  A vertex whose light ray stays in its own block gets its T
# from the local phase alone, which takes the same light samples as the
# reference: float32 rounding only (measured max 8.1e-7 over all lights; the
# bound, 3e-6, is ~4x that).  A vertex whose ray crosses other blocks also
# takes their attenuation interpolated on exit faces (MODEL.md 6), the
# approximation's only error.  Measured on these 10^3 grids over 12-cell
# blocks, over those vertices (max / 99th percentile / mean):
#   outside      0.0794 / 0.0438 / 0.00492   (4966 of 8000 vertices cross)
#   inside       0.0798 / 0.0472 / 0.0071    (7000)
#   face         0.345  / 0.126  / 0.0101    (6000; the shadow is sharp next
#                                              to the light, the faces coarse)
#   near-corner  0.0040 / 0.0022 / 0.00052   (7000)
# The bounds are 1.5x those.  A global phase that is skipped, or reads the
# wrong face or the wrong side of it, is off by up to 1.  (The light exactly
# at the corner: see the next test.)
LOCAL_BOUND = 3e-6
CROSS_MEASURED = {"outside": (0.0794, 0.0438, 0.00492), "inside": (0.0798, 0.0472, 0.0071),
                  "face": (0.345, 0.126, 0.0101), "near-corner": (0.0040, 0.0022, 0.00052)}


@pytest.mark.parametrize("light", list(CROSS_MEASURED))
def test_shadow_volume_near_exact_transmittance(work, shadow_job, light):
    lights, grids, bounds = shadow_job
    ref = _reference_grids(work, lights[light], bounds)
    g = grids[f"{light}/allreduce/all-domains"]
    assert min(float(x.min()) for x in ref) < 0.2, "the light must cast shadows"
    local, cross = [], []
    for r in range(8):
        err = np.abs(g[r].astype(np.float64) - ref[r])
        far = _crosses_others(lights[light], bounds[r][:3], bounds[r][3:])
        local.append(err[~far])
        cross.append(err[far])
    local, cross = np.concatenate(local), np.concatenate(cross)
    assert local.size >= 1000 and cross.size >= 4000, (local.size, cross.size)
    assert local.max() <= LOCAL_BOUND, f"local-only vertices: max |T - exact T| {local.max():.3g}"
    got = (float(cross.max()), float(np.percentile(cross, 99)), float(cross.mean()))
    for name, v, m in zip(("max", "99th percentile", "mean"), got, CROSS_MEASURED[light]):
        assert v <= 1.5 * m, f"{light}: {name} of |T - exact T| {v:.3g} > 1.5 x {m:.3g}"


# The light exactly at the corner where 8 blocks meet: its own sample s_0
# belongs, for each light ray, to the block that ray enters (cl/common.h
# owns(), MODEL.md 3's t_in <= t_k < t_out), so every block's vertices see it
# and no light ray crosses another block: every vertex of every block is the
# local phase's, exact to float rounding (measured max 2.4e-7; the same
# 3e-6 bound as above).  A block that lost s_0 would be off by its opacity
# (a factor 1 - a'_0 at every vertex).
def test_light_at_block_corner_exact_at_every_vertex(work, shadow_job):
    lights, grids, bounds = shadow_job
    ref = _reference_grids(work, lights["corner"], bounds)
    g = grids["corner/allreduce/all-domains"]
    assert min(float(x.min()) for x in ref) < 0.2, "the light must cast shadows"
    for r in range(8):
        assert not _crosses_others(lights["corner"], bounds[r][:3], bounds[r][3:]).any()
        err = float(np.abs(g[r].astype(np.float64) - ref[r]).max())
        assert err <= LOCAL_BOUND, f"corner light, rank {r}: max |T - exact T| {err:.3g}"


# The sweep (shadow.method = "sweep", its defaults sweep_span 3 and
# sweep_step 3) on the same 8 ranks: its local phase approximates the local
# T (tests/test_shadow_sweep.py), the face exchange and the global phase
# carry it as they carry the march's.  Every vertex against the reference's
# exact T, measured (max / 99th percentile / mean over all 8000 vertices;
# the bounds are 1.5x); the two exchanges agree to float rounding, and the
# error stays of the order of the march's own:
#   outside  0.118  / 0.0504 / 0.00628    inside  0.116  / 0.0627 / 0.00848
#   face     0.346  / 0.107  / 0.0104     corner  0.0143 / 0.00461 / 0.00030
# (sweep_span 2 and sweep_step 1, the defaults before the ninth session:
# 0.141 / 0.0580 / 0.00789, 0.130 / 0.0744 / 0.00984, 0.345 / 0.114 /
# 0.0121, 0.0195 / 0.00381 / 0.00030.)
SWEEP_MEASURED = {"outside": (0.118, 0.0504, 0.00628), "inside": (0.116, 0.0627, 0.00848),
                  "face": (0.346, 0.107, 0.0104), "corner": (0.0143, 0.00461, 0.00030)}


@pytest.mark.parametrize("light", list(SWEEP_MEASURED))
def test_sweep_on_p_ranks_near_exact_transmittance(work, shadow_job, light):
    lights, grids, bounds = shadow_job
    ref = _reference_grids(work, lights[light], bounds)
    sweep = grids[f"{light}/allreduce/all-domains/sweep"]
    other = grids[f"{light}/exit-faces/block-walk/sweep"]
    err = np.concatenate([np.abs(sweep[r].astype(np.float64) - ref[r]).ravel() for r in range(8)])
    for r in range(8):
        assert float(np.abs(other[r] - sweep[r]).max()) <= 1e-5, f"rank {r}: exchanges differ"
    got = (float(err.max()), float(np.percentile(err, 99)), float(err.mean()))
    if os.environ.get("MINIAPP_MEASURE"):
        print("sweep", light, got)
    for name, v, m in zip(("max", "99th percentile", "mean"), got, SWEEP_MEASURED[light]):
        assert v <= 1.5 * m, f"{light}: sweep {name} of |T - exact T| {v:.3g} > 1.5 x {m:.3g}"


# ---------------------------------------------------------------------------
# 3. shadow on P ranks against one-rank exact (MODEL.md 7)

# The P-rank image against the reference's P-rank model (tests/reference.py,
# render(shadow_boxes=the P domains)): each block's 10^3 grid holding the
# exact T at its vertices, each sample reading the grid of the block that
# owns it.  The kernels differ from that ideal by float rounding on one rank
# and, on P ranks, by the exit-face interpolation of the global phase
# (MODEL.md 6).  Measured over the four frames (RMS of the frames' RMSE; the
# largest |RGB difference| of any pixel):
#   1 rank  6.4e-8 / 6.4e-7    2 ranks 0.00227 / 0.0233    8 ranks 0.00109 / 0.0098
# The bounds are 3x the RMSE and 2x the largest difference (on one rank, 1e-6
# and 2e-6: float rounding).  For scale: a one-rank grid (10^3 over the whole
# volume) is 0.106 RMSE from exact, the 8-rank image 0.0095, none 0.337.
SHADOW_BOUNDS = {1: (1e-6, 2e-6), 2: (3 * 0.00227, 2 * 0.0233), 8: (3 * 0.00109, 2 * 0.0098)}


def _reference_frames(work, n):
    sc = load_scene(work.root / "cube.toml")
    with h5py.File(work.root / "cube.h5") as f:
        vol = f["/data"][...]
    d = decompose(CUBE, n, ORIGIN, SPACING)
    boxes = [d.bounds(r) for r in range(n)]
    return [R.render(dataclasses.replace(sc, camera=cam), vol, ORIGIN, SPACING, shading="shadow",
                     shadow_boxes=boxes) for cam in orbit_cameras(sc.camera, FRAMES)]


def _rms_rmse(images, refs):
    return math.sqrt(np.mean([R.metrics(a, e)["rmse"] ** 2 for a, e in zip(images, refs)]))


@pytest.mark.parametrize("n", [1, 2, 8])
def test_distributed_shadow_matches_reference_model(work, n):
    many = work.frames("cube", n, "shadow")
    ref = _reference_frames(work, n)
    rmse_bound, max_bound = SHADOW_BOUNDS[n]
    rp = _rms_rmse(many, ref)
    worst = max(float(np.abs(a[..., :3] - b[..., :3]).max()) for a, b in zip(many, ref))
    assert rp <= rmse_bound, f"{n} ranks: RMSE {rp:.4g} from the reference's {n}-rank model"
    assert worst <= max_bound, f"{n} ranks: a pixel differs by {worst:.4g} from the reference"
    # Shadows change colour, not opacity (MODEL.md 5).
    assert max(R.metrics(a, b)["max_alpha_diff"] for a, b in zip(many, ref)) <= 1e-5
    # The shadows are there, and the finer P-rank grid is nearer exact.
    exact = work.frames("cube", 1, "exact")
    none = work.frames("cube", 1, "none")
    re = _rms_rmse(many, exact)
    assert _rms_rmse(none, exact) > 3 * re
    if n > 1:
        assert re < _rms_rmse(work.frames("cube", 1, "shadow"), exact)


# ---------------------------------------------------------------------------
# 4. the timings CSV

PHASES = registry.PHASES
SETUP = registry.SETUP_PHASES
PER_FRAME = registry.FRAME_PHASES


@pytest.fixture(scope="module")
def timings(work):
    """P = 3, --frames 2 --repeat 2 (4 frames), one CSV per exchange mode."""
    out = {}
    for ex in ("allreduce", "allgather", "exit-faces"):
        csvp = work.root / f"t-{ex}.csv"
        p = mpirun(3, [RENDER, work.root / "cube.toml", "--set", 'render.shading="shadow"',
                       "--set", f'shadow.exchange="{ex}"', "--set", "camera.width=24",
                       "--set", "camera.height=24", "--frames", 2, "--repeat", 2,
                       "--timings", csvp])
        assert p.returncode == 0, p.stderr + p.stdout
        with open(csvp, newline="") as f:
            reader = csv.DictReader(f)
            # Every column the pipeline writes is documented in timing.COLUMNS.
            assert reader.fieldnames == list(timing.COLUMNS), reader.fieldnames
            out[ex] = list(reader)
    return out


@pytest.mark.parametrize("ex", ["allreduce", "allgather", "exit-faces"])
def test_timings_every_rank_phase_frame(timings, ex):
    rows = timings[ex]
    seen = {}
    for r in rows:
        key = (int(r["rank"]), int(r["frame"]), r["phase"])
        assert key not in seen, f"duplicate row {key}"
        seen[key] = r
        assert r["ranks"] == "3" and r["exchange"] == ex and r["shading"] == "shadow"
        assert float(r["seconds"]) >= 0 and float(r["wait_seconds"]) >= 0
        assert math.isfinite(float(r["seconds"]))
    assert {k[2] for k in seen} == set(PHASES)
    frames = range(4)                               # 2 cameras x 2 repeats
    for rank in range(3):
        # The shadow volume is computed once (paper 3.1): set-up phases once, at frame 0.
        for ph in SETUP:
            assert (rank, 0, ph) in seen, (rank, ph)
            assert not any((rank, f, ph) in seen for f in frames if f), (rank, ph)
        for f in frames:
            for ph in PER_FRAME:
                assert (rank, f, ph) in seen, (rank, f, ph)
            parts = sum(float(seen[(rank, f, ph)]["seconds"]) for ph in PER_FRAME[:-1])
            assert float(seen[(rank, f, "total")]["seconds"]) >= parts - 1e-6
        setup = sum(float(seen[(rank, 0, ph)]["seconds"]) for ph in SETUP)
        assert float(seen[(rank, 0, "total")]["seconds"]) >= setup - 1e-6
        assert float(seen[(rank, 0, "shadow.local")]["seconds"]) > 0
        assert float(seen[(rank, 0, "render")]["seconds"]) > 0
    assert {int(k[0]) for k in seen} == {0, 1, 2}
    assert {int(k[1]) for k in seen} == set(frames)


def _exchange_bytes(rows):
    ex = sorted((r for r in rows if r["phase"] == "shadow.exchange"), key=lambda r: int(r["rank"]))
    return [int(r["bytes_sent"]) for r in ex], [int(r["bytes_recv"]) for r in ex]


def test_exchange_bytes(timings):
    b = {ex: _exchange_bytes(rows) for ex, rows in timings.items()}
    for ex in ("allreduce", "allgather"):
        sent, recv = b[ex]
        assert len(sent) == 3 and min(sent) > 0 and min(recv) > 0, (ex, sent, recv)
    # exit-faces: ranks with no exit face towards the others send nothing, but
    # faces travel (the light is outside: a 1 x 1 x 3 slab, two inner faces lit).
    sent, recv = b["exit-faces"]
    assert sum(sent) > 0 and sum(recv) > 0 and max(recv) > 0, (sent, recv)
    for k in (0, 1):
        tot = {ex: sum(v[k]) for ex, v in b.items()}
        assert tot["exit-faces"] < tot["allgather"] < tot["allreduce"], (k, tot)
        for rank in range(3):
            assert b["exit-faces"][k][rank] <= b["allgather"][k][rank] < b["allreduce"][k][rank]
    # Sizes from the face counts: N = 2 (LW + WH + HL) floats, 6 bounds.
    N = 2 * 3 * 10 * 10
    assert b["allgather"][0] == [4 * (N + 6)] * 3
    assert b["allgather"][1] == [4 * (N + 6) * 2] * 3
    assert b["allreduce"][0] == [4 * (3 * N + 3 * N * 3 + 3 * 6)] * 3
    # Other phases: compositing moves bytes too, the rest none.
    for rows in timings.values():
        comp = [r for r in rows if r["phase"] == "composite"]
        assert sum(int(r["bytes_sent"]) + int(r["bytes_recv"]) for r in comp) > 0


# ---------------------------------------------------------------------------
# 5. a bad decomposition

WRAP = '"$0" "$@"; rc=$?; echo "RANK-EXIT ${PMI_RANK:-?} $rc"; exit $rc'


@pytest.mark.parametrize("case", ["blocks 1 1 3 on 4 ranks", "4 blocks along 3 cells",
                                  "more ranks than cells"])
def test_bad_decomposition(work, tmp_path, case):
    args = [RENDER, work.root / "cube.toml", "--output", tmp_path / "x.npy",
            "--set", "camera.width=16", "--set", "camera.height=16"]
    needle = "block"
    if case == "blocks 1 1 3 on 4 ranks":
        args += ["--blocks", 1, 1, 3]
        needle = "--blocks 1 1 3 makes 3 blocks for 4 ranks"
    elif case == "4 blocks along 3 cells":
        with h5py.File(tmp_path / "flat.h5", "w") as f:
            f["/data"] = blobs((25, 23, 4), 5)          # nz = 4: 3 cells along z
        args += ["--set", f'volume.file="{tmp_path / "flat.h5"}"', "--blocks", 1, 1, 4]
        needle = "axis z"
    else:
        with h5py.File(tmp_path / "tiny.h5", "w") as f:
            f["/data"] = np.zeros((3, 2, 2), dtype=np.float32)
        args += ["--set", f'volume.file="{tmp_path / "tiny.h5"}"']
        needle = "cannot be arranged"
    p = mpirun(4, ["sh", "-c", WRAP, *args], timeout=120)
    assert p.returncode != 0
    exits = sorted(line.split()[1:] for line in p.stdout.splitlines() if line.startswith("RANK-EXIT"))
    assert len(exits) == 4 and all(rc != "0" for _, rc in exits), p.stdout
    assert sorted(r for r, _ in exits) == ["0", "1", "2", "3"]
    lines = [line for line in p.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith("miniapp-render: error: ") and needle in lines[0], lines[0]
    assert "Traceback" not in p.stderr + p.stdout
    assert not (tmp_path / "x.npy").exists()


# ---------------------------------------------------------------------------
# 6. an error on some ranks only ends the job with its message (no hang)


def _small_case(tmp_path):
    with h5py.File(tmp_path / "cube.h5", "w") as f:
        f["/data"] = blobs(CUBE, 3)
    return write_scene(tmp_path / "cube.toml", "cube.h5", position=(40.0, 30.0, 45.0),
                       look_at=(9.0, 14.75, 12.4), light=(-10.0, 40.0, 5.0), width=16, height=16)


def test_a_scene_file_only_the_root_can_read_is_one_error(tmp_path):
    """A scene on a node-local path that rank 1 cannot see: load_scene ran
    outside pipeline.agree, so rank 1 returned 1 silently while rank 0
    waited in the plan's first collective, forever.  Now every rank ends,
    with the scene's error once."""
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    scene = _small_case(a)
    cmd = [str(MPIEXEC), "-n", "1", "-wdir", str(a), str(RENDER), scene.name, "-o", "x.npy", ":",
           "-n", "1", "-wdir", str(b), str(RENDER), scene.name, "-o", "x.npy"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 1, p.stderr
    lines = [line for line in p.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "cube.toml: cannot read scene file" in lines[0], p.stderr
    assert not (a / "x.npy").exists()


def test_an_error_on_one_rank_aborts_the_job_with_its_message(tmp_path):
    """A MiniappError / OSError / ValueError that only rank 1 raises, in its
    render: the other rank waits in the composite, so the job used to hang
    with nothing printed.  drivers.render.fail_run says it with the rank and
    aborts the job."""
    scene = _small_case(tmp_path)
    job = tmp_path / "inject.py"
    job.write_text(
        "import sys\n"
        "from mpi4py import MPI\n"
        "from miniapp.render import Renderer\n"
        "if MPI.COMM_WORLD.rank == 1:\n"
        "    def boom(self, *a, **k):\n"
        "        raise ValueError('injected on rank 1')\n"
        "    Renderer.render = boom\n"
        "from miniapp.drivers.render import main\n"
        "sys.exit(main(sys.argv[1:]))\n")
    p = mpirun(2, [sys.executable, job, scene, "-o", tmp_path / "x.npy"], timeout=120)
    assert p.returncode != 0
    assert "miniapp-render: error on rank 1: injected on rank 1" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "x.npy").exists()
