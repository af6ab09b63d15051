"""Bad input under MPI: one clear message (from the root only), a non-zero
exit from every rank, no rank left hanging, and nothing half-written."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "inputs" / "default.toml"
BIN = Path(sys.executable).parent


def scene_with(tmp_path, volume_line: str, dataset: str = "/data", extra: str = "") -> Path:
    text = DEFAULT.read_text()
    text = text.replace('file = "perlin-64.h5"', volume_line)
    text = text.replace('dataset = "/data"', f'dataset = "{dataset}"')
    p = tmp_path / "scene.toml"
    p.write_text(text + extra)
    return p


def make_case(tmp_path, case):
    """(scene, extra CLI args, text the message must contain)."""
    small = ["--set", "camera.width=32", "--set", "camera.height=32"]
    if case == "missing file":
        return scene_with(tmp_path, 'file = "absent.h5"'), small, "absent.h5"
    if case == "not hdf5":
        (tmp_path / "text.h5").write_text("hello")
        return scene_with(tmp_path, 'file = "text.h5"'), small, "text.h5"
    with h5py.File(tmp_path / "v.h5", "w") as f:
        f["/data"] = np.random.default_rng(0).random((6, 7, 8), dtype=np.float32)
        f["/flat"] = np.zeros((6, 7), dtype=np.float32)
        f["/flags"] = np.zeros((6, 7, 8), dtype=bool)
        f["/const"] = np.full((6, 7, 8), 0.25, dtype=np.float32)
        f["/tiny"] = np.zeros((3, 2, 2), dtype=np.float32)
    vol = 'file = "v.h5"'
    if case == "no dataset":
        return scene_with(tmp_path, vol, "/nothing"), small, "/nothing"
    if case == "wrong rank":
        return scene_with(tmp_path, vol, "/flat"), small, "3"
    if case == "wrong dtype":
        return scene_with(tmp_path, vol, "/flags"), small, "bool"
    if case == "vtkhdf other type":
        with h5py.File(tmp_path / "u.vtkhdf", "w") as f:
            g = f.create_group("VTKHDF")
            g.attrs["Type"] = np.bytes_("UnstructuredGrid")
            g.attrs["Version"] = [2, 0]
        return scene_with(tmp_path, 'file = "u.vtkhdf"', "data"), small, "UnstructuredGrid"
    if case == "block gap":
        with h5py.File(tmp_path / "b.h5", "w") as f:
            g = f.create_group("blocks")
            g.attrs["dims"] = [8, 7, 6]
            d = g.create_dataset("b0", data=np.zeros((6, 7, 4), dtype=np.float32))
            d.attrs["extent"] = [0, 3, 0, 6, 0, 5]
            d = g.create_dataset("b1", data=np.zeros((6, 7, 2), dtype=np.float32))
            d.attrs["extent"] = [6, 7, 0, 6, 0, 5]           # x = 4, 5 missing
        return scene_with(tmp_path, 'file = "b.h5"', "blocks"), small, "gap"
    if case == "constant auto range":
        return (scene_with(tmp_path, vol, "/const"),
                small + ["--set", 'transfer_function.range="auto"'], "constant")
    if case == "image too large":
        return (scene_with(tmp_path, vol),
                ["--set", "camera.width=200000", "--set", "camera.height=200000"], "allocate")
    if case == "no such device":
        return scene_with(tmp_path, vol), small + ["--device", "no-such-device"], "no-such-device"
    if case == "more ranks than cells":
        return scene_with(tmp_path, vol, "/tiny"), small, "block"
    if case == "exact too large":
        # 1 GiB and a slice over pipeline.EXACT_WHOLE_LIMIT, never written (a
        # few KiB of file): MODEL.md 7, exact on P ranks holds the whole
        # volume on every rank, so the plan refuses it before any read.
        with h5py.File(tmp_path / "big.h5", "w") as f:
            f.create_dataset("/data", shape=(257, 1024, 1024), dtype=np.float32,
                             chunks=(1, 256, 256))
        return (scene_with(tmp_path, 'file = "big.h5"'),
                small + ["--set", 'render.shading="exact"'], "whole volume")
    raise AssertionError(case)


CASES = ["missing file", "not hdf5", "no dataset", "wrong rank", "wrong dtype",
         "vtkhdf other type", "block gap", "constant auto range", "image too large",
         "no such device", "more ranks than cells", "exact too large"]


@pytest.mark.mpi
@pytest.mark.parametrize("case", CASES)
def test_bad_input_under_mpi(tmp_path, case):
    scene, args, needle = make_case(tmp_path, case)
    ranks = "3" if case == "more ranks than cells" else "2"
    before = set(tmp_path.iterdir())
    out, csvp = tmp_path / "out.png", tmp_path / "t.csv"
    p = subprocess.run([str(BIN / "mpiexec"), "-n", ranks, str(BIN / "miniapp-render"), str(scene),
                        *args, "--output", str(out), "--timings", str(csvp)],
                       capture_output=True, text=True, timeout=240)
    assert p.returncode != 0
    lines = [line for line in p.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, p.stderr                   # the root's line, no storm
    assert "error" in lines[0] and needle.lower() in lines[0].lower(), lines[0]
    assert "Traceback" not in p.stderr + p.stdout
    assert set(tmp_path.iterdir()) == before           # no output, no CSV, no temp file


def test_exact_whole_volume_limit_is_for_exact_on_several_ranks():
    """The refusal above is exact's on P > 1 ranks, above the limit only."""
    from miniapp.errors import MiniappError
    from miniapp.pipeline import EXACT_WHOLE_LIMIT, _check_exact_fits
    from miniapp.scene import load_scene
    sc = load_scene(DEFAULT)
    exact = dataclasses.replace(sc, render=dataclasses.replace(sc.render, shading="exact"))
    at = (EXACT_WHOLE_LIMIT // 4, 1, 1)                  # exactly the limit
    over = (EXACT_WHOLE_LIMIT // 4 + 1, 1, 1)
    _check_exact_fits(exact, 2, at)
    _check_exact_fits(exact, 1, over)                    # one rank holds it anyway
    _check_exact_fits(sc, 8, over)                       # shadow: blocks only
    with pytest.raises(MiniappError, match="whole volume"):
        _check_exact_fits(exact, 2, over)


@pytest.mark.parametrize("key, shading, field", [("render.step", "none", "render.step"),
                                                 ("light.step", "exact", "light.step"),
                                                 ("light.step", "shadow", "light.step")])
def test_a_step_too_short_for_a_float32_ray_is_refused(key, shading, field):
    """2^24 samples or more along the longest ray: refused in one line (a
    view step of 1e-9 rendered an empty image and a light step of 1e-9 no
    shadow, silently: the sample counts overflowed an int)."""
    from miniapp.errors import MiniappError
    from miniapp.pipeline import MAX_RAY_SAMPLES, run
    from miniapp.scene import load_scene
    small = ["camera.width=8", "camera.height=8", f"render.shading=\"{shading}\""]
    with pytest.raises(MiniappError, match=rf"{field} = 1e-09 takes .* samples along the "
                                           rf"longest ray .* at most {MAX_RAY_SAMPLES}"):
        run(load_scene(DEFAULT, small + [f"{key}=1e-9"]))
    run(load_scene(DEFAULT, small + [f"{key}=0.5"]))             # as shipped: renders


def test_a_camera_up_of_any_finite_size_is_the_same_camera():
    """camera.up is stored normalised (docs/model.md: directions of any
    finite size): up = 1e-200 failed with "cannot convert float NaN", 1e160
    rendered another image (its cross products under- and overflowed)."""
    from miniapp.pipeline import run
    from miniapp.scene import load_scene
    small = ["camera.width=16", "camera.height=16", "render.shading=\"none\""]
    ref = run(load_scene(DEFAULT, small + ["camera.up=[1.0, 1.0, 0.0]"])).image
    for up in ("[1e-200, 1e-200, 0.0]", "[1e160, 1e160, 0.0]"):
        sc = load_scene(DEFAULT, small + [f"camera.up={up}"])
        assert sc.camera.up == pytest.approx((2 ** -0.5, 2 ** -0.5, 0.0), rel=1e-15)
        assert float(np.abs(run(sc).image - ref).max()) <= 1e-6, up


@pytest.mark.mpi
@pytest.mark.parametrize("what", ["output", "timings"])
def test_write_failure_at_the_end_fails_every_rank(tmp_path, what):
    """The root fails to write (the path is a folder): every rank exits
    non-zero, none hangs, and no temporary file is left behind."""
    target = tmp_path / ("x.png" if what == "output" else "t.csv")
    target.mkdir()
    flag = "--output" if what == "output" else "--timings"
    script = (f'{BIN / "miniapp-render"} {DEFAULT} --set camera.width=24 --set camera.height=24 '
              f'{flag} {target} >/dev/null; echo "rank exit $?"')
    p = subprocess.run([str(BIN / "mpiexec"), "-n", "2", "sh", "-c", script],
                       capture_output=True, text=True, timeout=240)
    assert p.stdout.count("rank exit 1") == 2, p.stdout + p.stderr
    assert "Traceback" not in p.stderr
    assert [e.name for e in tmp_path.iterdir()] == [target.name]
