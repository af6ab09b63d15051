"""miniapp-render as a user runs it: the default scene, outputs, timings, and
bad scenes refused with one clear line and no output."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from miniapp import registry
from miniapp.output import read_image

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "inputs" / "default.toml"
RENDER = Path(sys.executable).parent / "miniapp-render"
SMALL = ["--set", "camera.width=64", "--set", "camera.height=56"]


def run_cli(*args, timeout=300):
    return subprocess.run([str(RENDER), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def test_default_scene_renders_all_formats(tmp_path):
    outs = [tmp_path / "a.png", tmp_path / "a.exr", tmp_path / "a.npy"]
    csvp = tmp_path / "t.csv"
    p = run_cli(DEFAULT, *SMALL, *sum((["--output", o] for o in outs), []), "--timings", csvp)
    assert p.returncode == 0, p.stderr
    for o in outs:
        assert f"image: {o}" in p.stdout
    assert "VERIFY" in p.stdout and "RESULT" in p.stdout
    npy = np.load(outs[2])
    assert npy.shape == (56, 64, 4) and npy.dtype == np.float32
    assert npy[..., 3].max() > 0.5, "the default scene shows something"
    exr = read_image(outs[1])
    np.testing.assert_array_equal(exr, npy)
    png = read_image(outs[0])
    # MODEL.md 7: the PNG is the premultiplied RGB over black, clamped, 8-bit.
    assert png.shape == (56, 64, 3)
    np.testing.assert_allclose(png, np.clip(npy[..., :3], 0, 1), atol=0.5 / 255 + 1e-6)
    rows = list(csv.DictReader(csvp.open()))
    phases = {r["phase"] for r in rows}
    assert phases == set(registry.PHASES)
    assert all(r["shading"] == "shadow" and r["ranks"] == "1" for r in rows)
    assert float(next(r for r in rows if r["phase"] == "render")["seconds"]) > 0
    # Appending a second run keeps one header.
    p = run_cli(DEFAULT, *SMALL, "--set", "render.shading=none", "--timings", csvp)
    assert p.returncode == 0, p.stderr
    text = csvp.read_text().splitlines()
    assert sum(1 for line in text if line.startswith("dataset,")) == 1
    assert {r["shading"] for r in csv.DictReader(csvp.open())} == {"shadow", "none"}
    # The options that change speed are in every row (docs/performance.md 1).
    first = rows[0]
    assert (first["shadow_method"], first["tf_table"], first["skip_empty"], first["skip_hidden"],
            first["lights"], float(first["termination"])) == ("march", "0", "1", "0", "1", 1e-6)
    p = run_cli(DEFAULT, *SMALL, "--set", "shadow.method=sweep", "--set",
                "transfer_function.table=256", "--set", "render.skip_empty=false",
                "--set", "render.termination=0.001", "--timings", csvp)
    assert p.returncode == 0, p.stderr
    assert "sweep" in p.stdout and "transfer_function.table 256" in p.stdout     # the banner
    last = list(csv.DictReader(csvp.open()))[-1]
    assert (last["shadow_method"], last["tf_table"], last["skip_empty"],
            float(last["termination"])) == ("sweep", "256", "0", 0.001)
    assert (last["sweep_span"], float(last["sweep_step"])) == ("3", 3.0)   # the defaults
    assert (first["sweep_span"], float(first["sweep_step"])) == ("0", 0.0)  # march: none
    none_rows = [r for r in csv.DictReader(csvp.open()) if r["shading"] == "none"]
    assert none_rows and all(r["shadow_method"] == "" for r in none_rows)


def test_banner_and_verify_valid_for_the_default_scene():
    """The banner names the run's inputs before it starts; the default scene as
    shipped ends with a VERIFY line its known answer holds (inputs/known_answers.toml)."""
    p = run_cli(DEFAULT)
    assert p.returncode == 0, p.stderr
    out = p.stdout
    head = out[:out.index("rendered (")]
    for word in ("volume", "perlin-64.h5", "64x64x64", "ranks", "blocks 1x1x1", "device",
                 "shading", "shadow", "image", "384x384", "shadow grid", "32x32x32"):
        assert word in head, word
    verify = [ln for ln in out.splitlines() if ln.startswith("VERIFY")]
    assert len(verify) == 1 and verify[0].endswith("(valid)"), verify


def test_verify_invalid_against_a_wrong_known_answer(tmp_path):
    """A known answer the image does not meet says INVALID and what it expected."""
    scene = tmp_path / "default.toml"
    scene.write_text(DEFAULT.read_text().replace('file = "perlin-64.h5"',
                                                 f'file = "{ROOT / "inputs" / "perlin-64.h5"}"')
                     .replace("width = 384", "width = 48").replace("height = 384", "height = 40"))
    (tmp_path / "known_answers.toml").write_text(
        '[default]\n"1" = { mean_rgba = [0.5, 0.5, 0.5, 0.5], tolerance = 1e-4 }\n')
    p = run_cli(scene)
    assert p.returncode == 0, p.stderr
    verify = [ln for ln in p.stdout.splitlines() if ln.startswith("VERIFY")][0]
    assert "(INVALID: expected 0.500000 0.500000 0.500000 0.500000 within 0.0001)" in verify
    p = run_cli(scene, "--set", "render.step=0.25")
    verify = [ln for ln in p.stdout.splitlines() if ln.startswith("VERIFY")][0]
    assert "no known answer" in verify and "INVALID" not in verify


def test_list_devices():
    p = run_cli("--list-devices")
    assert p.returncode == 0 and ":" in p.stdout


BAD = [
    ("render.step=-0.5", "render.step"),
    ("camera.fov=180", "camera.fov"),
    ("camera.fov=0", "camera.fov"),
    ("camera.up=[-1.185, -0.785, -1.385]", "camera.up"),       # parallel to look_at - position
    ("transfer_function.points=[[0.5,0,0,0,0],[0.2,1,1,1,1]]", "transfer_function.points[1]"),
    ("transfer_function.points=[[0.0,0,0,0,0],[1.5,1,1,1,1]]", "transfer_function.points[1][0]"),
    ("shadow.resolution=[0, 32, 32]", "shadow.resolution[0]"),
    ("shadow.resolution=[32, -4, 32]", "shadow.resolution[1]"),
    ("camera.width=\"wide\"", "camera.width"),
    ("render.shadows=true", "render.shadows"),
]


@pytest.mark.parametrize("override,field", BAD)
def test_bad_scene_one_line_no_output(tmp_path, override, field):
    """The driver exits 1 and prints one line naming the field and the file;
    nothing is written."""
    out = tmp_path / "x.png"
    proc = subprocess.run([sys.executable, "-c",
                           "import sys; from miniapp.drivers.render import main; "
                           "sys.exit(main(sys.argv[1:]))",
                           str(DEFAULT), "--set", override, "--output", str(out),
                           "--timings", str(tmp_path / "t.csv")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert field in lines[0] and "default.toml" in lines[0], lines[0]
    assert "Traceback" not in proc.stderr
    assert not out.exists() and not (tmp_path / "t.csv").exists()
    assert list(tmp_path.iterdir()) == []


BAD_PATHS = [
    (["--output", "a{frame}{x}.png"], "a{frame}{x}.png: not a name pattern"),
    (["--output", "a{frame:zz}.png"], "not a name pattern"),
    (["--output", "a{frame.png"], "not a name pattern"),
    (["--output", "x.jpg"], "must end in"),
    (["--output", "dir.png"], "dir.png: is a folder"),
    (["--timings", "nowhere/t.csv"], "folder nowhere does not exist"),
    (["--timings", "dir.png"], "is a folder"),
    (["--timings", "notes.txt"], "not a timings CSV"),
]


@pytest.mark.parametrize("args,needle", BAD_PATHS, ids=[a[1] for a, _ in BAD_PATHS])
def test_bad_output_or_timings_path_refused_before_the_run(tmp_path, args, needle):
    """An output pattern that cannot be formatted, or a timings path that
    cannot take the rows, is one line before the run (no render is lost to
    it at the end), with no traceback, and the files there are untouched."""
    (tmp_path / "dir.png").mkdir()
    (tmp_path / "notes.txt").write_text("hello\n")        # one line: no CSV header of ours
    before = {p.name: (p.read_text() if p.is_file() else None) for p in tmp_path.iterdir()}
    p = subprocess.run([str(RENDER), str(DEFAULT), *SMALL, *args], capture_output=True,
                       text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 1
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], p.stderr
    assert "Traceback" not in p.stderr and "rendered (" not in p.stdout
    assert {q.name: (q.read_text() if q.is_file() else None) for q in tmp_path.iterdir()} == before


def test_bad_scene_file_via_console_script(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(DEFAULT.read_text().replace("fov = 35.0", "fov = 200.0"))
    out = tmp_path / "x.npy"
    p = run_cli(bad, "--output", out)
    assert p.returncode == 1
    assert p.stderr.strip().count("\n") == 0 and "camera.fov" in p.stderr and "bad.toml" in p.stderr
    assert not out.exists()


def test_missing_volume_is_one_line(tmp_path):
    sc = tmp_path / "s.toml"
    sc.write_text(DEFAULT.read_text().replace('"perlin-64.h5"', '"nowhere.h5"'))
    p = run_cli(sc, "--output", tmp_path / "x.png")
    assert p.returncode == 1 and "nowhere.h5" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize("how", [["--device", "0:0"], ["--device", "portable"],
                                 ["--set", 'device.select="portable"'],
                                 ["--device", "0"]])
def test_device_selection(tmp_path, how):
    """--device P:D, P, a name substring, or the scene's [device] select."""
    out = tmp_path / "d.npy"
    p = run_cli(DEFAULT, *SMALL, *how, "--output", out)
    assert p.returncode == 0, p.stderr
    assert "Portable Computing Language" in p.stdout and out.exists()


@pytest.mark.parametrize("flag,name", [("--timings", "t.csv"), ("--output", "o.png")])
def test_an_unwritable_timings_or_output_folder_is_refused_before_the_run(tmp_path, monkeypatch,
                                                                          capsys, flag, name):
    """A read-only folder (os.access says so, as on a read-only mount, root
    included) is one clear line before anything is rendered."""
    import os
    from miniapp import pipeline
    from miniapp.drivers import render as R
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == ro and mode & os.W_OK
                        else real(p, mode, **kw))

    def no_render(*a, **kw):
        raise AssertionError("rendered before refusing the unwritable folder")
    monkeypatch.setattr(pipeline, "execute", no_render)
    assert R.main([str(DEFAULT), *SMALL, flag, str(ro / name)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"miniapp-render: error: {ro / name}: folder {ro} is not writable"]

