"""Every input layout renders the same image on P ranks (each rank reading
only its hyperslab): a plain dataset, VTKHDF ImageData, blocks in one file
and one file per block, whose block grid need not match the ranks'."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from miniapp.inputs import write_blocks, write_perlin

BIN = Path(sys.executable).parent
DEFAULT = Path(__file__).resolve().parents[1] / "inputs" / "default.toml"
SMALL = ["--set", "camera.width=40", "--set", "camera.height=40",
         "--set", "camera.look_at=[11.5,9.5,12.5]", "--set", "camera.position=[60,45,70]",
         "--set", "light.position=[-20,50,10]", "--set", "shadow.resolution=[8,8,8]"]


def render(ranks, volume, dataset, out, shading):
    p = subprocess.run([str(BIN / "mpiexec"), "-n", str(ranks), str(BIN / "miniapp-render"),
                        str(DEFAULT), *SMALL, "--set", f'volume.file="{volume}"',
                        "--set", f'volume.dataset="{dataset}"', "--set", f"render.shading={shading}",
                        "--output", str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return np.load(out)


@pytest.mark.mpi
@pytest.mark.parametrize("shading", ["none", "shadow"])
def test_layouts_give_the_same_image_on_three_ranks(tmp_path, shading):
    plain = tmp_path / "plain.h5"
    write_perlin(plain, (24, 20, 26), seed=4)
    vtk = tmp_path / "img.vtkhdf"
    write_perlin(vtk, (24, 20, 26), seed=4, fmt="vtkhdf")
    one_file, group = write_blocks(plain, "/data", tmp_path / "blocks.h5", blocks=(2, 2, 1))
    (tmp_path / "parts").mkdir()
    per_file, name = write_blocks(plain, "/data", tmp_path / "parts" / "part_{rank}.h5",
                                  blocks=(1, 2, 2), per_file=True)
    want = render(1, plain, "/data", tmp_path / "want.npy", shading)
    assert want[..., 3].max() > 0.3
    got = [render(3, vol, ds, tmp_path / f"got{i}.npy", shading)
           for i, (vol, ds) in enumerate([(plain, "/data"), (vtk, "data"), (one_file, group),
                                          (per_file, name)])]
    for g in got:
        if shading == "none":           # MODEL.md 7: P ranks match one rank
            np.testing.assert_allclose(g, want, atol=2e-6)
        else:                           # the same volume read from every layout
            np.testing.assert_array_equal(g, got[0])
