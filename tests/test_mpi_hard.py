"""Hard cases on P ranks (issue: numerical stability): NaN and Inf in the
data, blocks one cell thick, a camera inside the volume, the light on a
block face; the P-rank images hold against one rank and the float64
reference, and no NaN reaches an image."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

import reference as ref
from miniapp.scene import load_scene

BIN = Path(sys.executable).parent
DIMS = (13, 11, 5)          # x, y, z vertices: --blocks 1 1 4 makes blocks one cell thick

SCENE = """
[volume]
file = "hard.h5"
dataset = "/data"

[transfer_function]
range = [0.0, 1.0]
points = [[0.0, 0.0, 0.0, 0.0, 0.0], [0.3, 0.9, 0.5, 0.1, 0.1],
          [0.7, 0.2, 0.8, 0.4, 0.5], [1.0, 1.0, 1.0, 1.0, 0.9]]

[camera]
position = [{cx}, {cy}, {cz}]
look_at = [6.0, 5.0, 2.0]
up = [0.0, 1.0, 0.0]
fov = {fov}
width = 40
height = 36

[render]
shading = "none"
step = 0.4

[light]
position = [6.0, 5.0, 2.0]
step = 0.3

[shadow]
resolution = [8, 8, 4]
"""


def hard_volume():
    rng = np.random.default_rng(5)
    z, y, x = np.meshgrid(*(np.arange(n, dtype=np.float64) for n in DIMS[::-1]), indexing="ij")
    v = 0.5 + 0.45 * np.sin(0.7 * x + 0.3) * np.cos(0.9 * y) * np.cos(1.1 * z + 0.2)
    v[rng.integers(0, 5, 6), rng.integers(0, 11, 6), rng.integers(0, 13, 6)] = np.nan
    v[1, 2:4, 1:3] = np.inf          # +Inf and -Inf never share a cell here
    v[3, 7:9, 9:12] = -np.inf
    return v


@pytest.fixture(scope="module")
def hard(tmp_path_factory):
    d = tmp_path_factory.mktemp("hard")
    vol = hard_volume()
    with h5py.File(d / "hard.h5", "w") as f:
        f["/data"] = vol.astype(np.float32)
    scenes = {}
    for name, (c, fov) in {"outside": ((30.0, 22.0, 25.0), 35.0),
                           "inside": ((3.3, 2.2, 1.6), 90.0)}.items():
        p = d / f"{name}.toml"
        p.write_text(SCENE.format(cx=c[0], cy=c[1], cz=c[2], fov=fov))
        scenes[name] = p
    return d, vol, scenes


def render(scene, ranks, *extra):
    out = Path(scene).with_name(f"{Path(scene).stem}-{ranks}-{abs(hash(extra))}.npy")
    p = subprocess.run([str(BIN / "mpiexec"), "-n", str(ranks), str(BIN / "miniapp-render"),
                        str(scene), "--output", str(out), *extra],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return np.load(out), p.stdout


@pytest.mark.mpi
@pytest.mark.parametrize("cam", ["outside", "inside"])
@pytest.mark.parametrize("shading", ["none", "exact"])
def test_nonfinite_data_thin_blocks_match_one_rank_and_reference(hard, cam, shading):
    d, vol, scenes = hard
    args = ("--set", f"render.shading={shading}")
    one, log = render(scenes[cam], 1, *args)
    many, _ = render(scenes[cam], 4, *args, "--blocks", "1", "1", "4")
    # The run's log counts the NaN and Inf values (6 NaN positions may repeat).
    n_bad = int(np.count_nonzero(~np.isfinite(hard_volume())))
    assert re.search(rf"note: {n_bad} NaN/Inf values", log), log
    assert np.isfinite(one).all() and np.isfinite(many).all()
    assert ref.metrics(many, one)["psnr"] >= 60.0
    want = ref.render(load_scene(scenes[cam]), vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), shading)
    assert want[..., 3].max() > 0.3
    assert np.abs(one - want).max() <= 2e-5


@pytest.mark.mpi
def test_shadow_light_on_block_face_thin_blocks(hard):
    """The light at (6, 5, 2), inside the volume on the face between two
    one-cell-thick blocks of --blocks 1 1 4 (z = 2 is a block plane): the
    P-rank shadow is no worse than one rank's against exact."""
    d, vol, scenes = hard
    exact = ref.render(load_scene(scenes["outside"]), vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), "exact")
    one, _ = render(scenes["outside"], 1, "--set", "render.shading=shadow")
    many, _ = render(scenes["outside"], 4, "--set", "render.shading=shadow",
                     "--blocks", "1", "1", "4")
    assert np.isfinite(many).all()
    e1, ep = ref.metrics(one, exact)["rmse"], ref.metrics(many, exact)["rmse"]
    assert ep <= 1.1 * e1 + 1e-3, (ep, e1)


@pytest.mark.mpi
def test_more_ranks_than_image_rows(hard):
    """8 ranks, a 5 x 3 image: most direct-send tiles are empty rows."""
    d, vol, scenes = hard
    args = ("--set", "camera.width=5", "--set", "camera.height=3")
    one, _ = render(scenes["outside"], 1, *args)
    many, _ = render(scenes["outside"], 8, *args, "--blocks", "2", "2", "2")
    assert one.shape == (3, 5, 4) and one[..., 3].max() > 0.1
    np.testing.assert_allclose(many, one, atol=2e-6)
