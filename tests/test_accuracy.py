"""miniapp-accuracy (MODEL.md 7): the sweep's CSV and plot, error falling with
the shadow resolution, the exact-image cache, --max-rmse, and the metrics.

Small on purpose: a 24^3 volume, 48x48 images, resolutions 4 8 16.
"""

from __future__ import annotations

import csv
import math
import json
import os
import subprocess
import sys
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from miniapp import accuracy as acc
from miniapp.drivers import accuracy as driver
from miniapp.errors import MiniappError
from miniapp.scene import load_scene

BIN = Path(sys.executable).parent
RES = ["4", "8", "16"]
STEPS = [0.5, 2.0]


def write_volume(path: Path, n: int = 24) -> None:
    z, y, x = np.meshgrid(*(np.linspace(-1.0, 1.0, n),) * 3, indexing="ij")
    blob = np.exp(-3.0 * (x * x + y * y + z * z))
    ripple = 0.15 * np.sin(5.0 * x) * np.cos(4.0 * y + 1.0) * np.sin(3.0 * z + 0.5)
    with h5py.File(path, "w") as f:
        f["data"] = (blob + ripple).astype(np.float32)


SCENE = textwrap.dedent("""\
    [volume]
    file = "vol.h5"
    dataset = "/data"

    [transfer_function]
    range = [0.0, 1.0]
    points = [[0.0, 0.0, 0.0, 0.0, 0.0],
              [0.3, 0.9, 0.6, 0.3, 0.05],
              [1.0, 1.0, 1.0, 1.0, 0.5]]

    [camera]
    position = [60.0, 40.0, 70.0]
    look_at = [11.5, 11.5, 11.5]
    up = [0.0, 1.0, 0.0]
    fov = 35.0
    width = 48
    height = 48

    [render]
    shading = "shadow"
    step = 0.5
    ambient = 0.2

    [light]
    position = [-20.0, 50.0, 10.0]

    [shadow]
    resolution = [8, 8, 8]
    """)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """One driver run: the scene, its out dir, the cache dir, the rows."""
    d = tmp_path_factory.mktemp("acc")
    write_volume(d / "vol.h5")
    (d / "small.toml").write_text(SCENE)
    out, cache = d / "out", d / "cache"
    rc = driver.main([str(d / "small.toml"), "--resolutions", *RES, "--light-steps",
                      *map(str, STEPS), "--repeat", "1", "--out-dir", str(out),
                      "--cache-dir", str(cache)])
    assert rc == 0
    return d, out, cache, acc.read_csv(out / "accuracy.csv")


def test_csv_has_the_rows_and_columns(study):
    d, out, cache, rows = study
    with open(out / "accuracy.csv", newline="") as f:
        header = next(csv.reader(f))
    assert header == list(acc.COLUMNS)
    assert all(r["shadow_method"] == ("march" if r["shading"] == "shadow" else "")
               and r["sweep_span"] == "" for r in rows)
    assert [r["shading"] for r in rows[:3]] == ["exact", "none", "phong"]
    shadow = [r for r in rows if r["shading"] == "shadow"]
    assert len(rows) == 3 + len(RES) * len(STEPS)
    assert {(r["shadow_resolution"], r["light_step"]) for r in shadow} == \
        {(f"{n}x{n}x{n}", s) for n in RES for s in STEPS}
    for r in rows:
        assert r["scene"] == "small" and r["dims"] == "24x24x24" and r["ranks"] == 1
        assert r["device"]
        assert r["total_seconds"] == pytest.approx(r["shadow_seconds"] + r["render_seconds"])
        assert r["render_seconds"] > 0
    for r in shadow:
        assert r["shadow_seconds"] > 0
        assert 0 < r["rmse"] < 1 and 0 < r["ssim"] <= 1 and math.isfinite(r["psnr"])
        assert r["max_alpha_diff"] < 1e-4          # the light changes colour, not opacity
    assert rows[0]["rmse"] == 0 and rows[0]["psnr"] == math.inf
    # The plot is a PNG; nothing half-written is left behind.
    assert (out / "accuracy.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in out.iterdir()) == ["accuracy.csv", "accuracy.png"]


def test_error_falls_as_resolution_grows(study):
    rows = study[3]
    none = next(r for r in rows if r["shading"] == "none")
    for step in STEPS:
        errs = [next(r["rmse"] for r in rows if r["shading"] == "shadow"
                     and r["light_step"] == step and r["shadow_resolution"] == f"{n}x{n}x{n}")
                for n in RES]
        assert errs[0] > errs[1] > errs[2], (step, errs)
        assert errs[-1] < 0.5 * none["rmse"]          # shadows are what the picture is about


def test_exact_is_cached(study, monkeypatch):
    d, out, cache, rows = study
    assert len(list(cache.glob("*.npy"))) == 1
    scene = load_scene(d / "small.toml")
    calls = []
    real = acc.pipeline.run

    def counting(sc, comm=None, options=None):
        calls.append(sc.render.shading)
        return real(sc, comm, options)

    monkeypatch.setattr(acc.pipeline, "run", counting)
    t0 = time.perf_counter()
    ex = acc.exact_image(scene, None, cache)
    assert ex.cached and calls == [] and time.perf_counter() - t0 < 1.0
    assert ex.seconds == pytest.approx(rows[0]["render_seconds"])
    again = acc.sweep(scene, ["4"], [1.0], repeat=1, cache_dir=cache, context=False)
    assert "exact" not in calls and again[0]["cached"]
    assert [r["shading"] for r in again] == ["exact", "shadow"]
    # The key follows what makes the exact image, and nothing else.
    key = acc.exact_cache_key(scene, 1)
    assert acc.exact_cache_key(acc.variant(scene, "shadow", (4, 4, 4)), 1) == key
    assert acc.exact_cache_key(acc.variant(scene, "exact"), 1) == key
    assert acc.exact_cache_key(scene, 2) != key
    assert acc.exact_cache_key(load_scene(d / "small.toml", ["camera.fov=30.0"]), 1) != key
    assert acc.exact_cache_key(load_scene(d / "small.toml", ["light.step=0.25"]), 1) != key
    st = (d / "vol.h5").stat()
    os.utime(d / "vol.h5", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert acc.exact_cache_key(scene, 1) != key
    os.utime(d / "vol.h5", ns=(st.st_atime_ns, st.st_mtime_ns))


def test_exact_cache_follows_the_device_and_every_kernel_source(study, tmp_path, monkeypatch):
    """An exact image made on one device is not another's (--device, or
    another machine's default sharing the cache): the key holds the picked
    device's description; and it hashes every OpenCL source, not only
    render.cl and common.h (the exact render's skipping reads macrocells.cl),
    and the package's Python (a compositor changed reused a stale exact)."""
    d = study[0]
    scene = load_scene(d / "small.toml")
    calls = []
    real = acc.pipeline.run

    def counting(sc, comm=None, options=None):
        calls.append(options.device if options else None)
        return real(sc, comm, options)

    monkeypatch.setattr(acc.pipeline, "run", counting)
    cache = tmp_path / "cache"
    first = acc.exact_image(scene, None, cache, warmup=False)
    assert not first.cached and len(calls) == 1
    assert acc.exact_image(scene, None, cache, warmup=False).cached and len(calls) == 1
    monkeypatch.setattr(acc, "describe", lambda dev: "Another GPU (Another platform, OpenCL 3.0)")
    other = acc.exact_image(scene, None, cache, warmup=False)
    assert not other.cached and len(calls) == 2
    assert len(list(cache.glob("*.npy"))) == 2
    names = {f.name for f in acc.package_sources()}
    assert {"common.h", "render.cl", "macrocells.cl", "shadow_local.cl", "kernels.py",
            "direct_send.py", "pipeline.py"} <= names
    # a host-side source changed (the compositor, say): another key
    src = tmp_path / "direct_send.py"
    src.write_text("x = 1\n")
    monkeypatch.setattr(acc, "package_sources", lambda: [src])
    key = acc.exact_cache_key(scene, 1)
    src.write_text("x = 2\n")
    assert acc.exact_cache_key(scene, 1) != key


@pytest.fixture
def small_scene(tmp_path):
    """The study's scene file, with a volume file (its stamp is in the key)."""
    write_volume(tmp_path / "vol.h5", 4)
    (tmp_path / "small.toml").write_text(SCENE)
    return tmp_path / "small.toml"


def test_variant_is_the_scene_with_those_fields(small_scene):
    scene = load_scene(small_scene)
    v = acc.variant(scene, "exact", (4, 5, 6), 0.25)
    parsed = load_scene(small_scene, ["render.shading=exact", "shadow.resolution=[4, 5, 6]",
                                      "light.step=0.25"])
    assert v == parsed and v.content_hash() == parsed.content_hash()
    assert v.content_hash() != scene.content_hash()
    assert acc.variant(scene, scene.render.shading) == scene
    assert acc.variant(scene, "none").render == replace(scene.render, shading="none")


@pytest.mark.parametrize("override", [
    "shadow.resolution=[4, 4, 4]", "shadow.exchange=allgather", "shadow.exchange=exit-faces",
    "shadow.traversal=all-domains", "render.shading=none", "render.shading=exact",
    "light.step=0.5",          # = render.step: the effective light step is the same
    "transfer_function.table=256",   # the reference is always the exact function
])
def test_exact_cache_key_ignores_what_exact_does_not_use(small_scene, override):
    base = acc.exact_cache_key(load_scene(small_scene), 1)
    assert acc.exact_cache_key(load_scene(small_scene, [override]), 1) == base


@pytest.mark.parametrize("override", [
    "camera.fov=30", "camera.width=40", "camera.position=[60, 40, 71]", "render.step=0.25",
    "render.ambient=0.3", "light.step=0.25", "light.position=[-20, 50, 11]",
    "transfer_function.range=auto", "transfer_function.unit_distance=2",
    "transfer_function.points=[[0, 0, 0, 0, 0], [1, 1, 1, 1, 0.4]]", "volume.dataset=/other",
    "volume.spacing=[1, 1, 2]", "volume.origin=[0, 0, 1]", "phong.diffuse=0.5", "device.select=0:0",
])
def test_exact_cache_key_follows_what_exact_uses(small_scene, override):
    base = acc.exact_cache_key(load_scene(small_scene), 1)
    assert acc.exact_cache_key(load_scene(small_scene, [override]), 1) != base
    # a replace()d scene: the same key as the parsed one
    scene = load_scene(small_scene)
    changed = replace(scene, lights=(replace(scene.lights[0], step=0.125),))
    assert acc.exact_cache_key(changed, 1) == acc.exact_cache_key(
        load_scene(small_scene, ["light.step=0.125"]), 1) != base


def test_exact_cache_key_follows_every_file_of_a_pattern(tmp_path):
    """A volume of one file per block (`file = "blk-*.h5"`): a block file
    rewritten, added or removed changes the key (it stamped the pattern
    itself, which has no stat: a rewritten block reused a stale exact)."""
    import os
    for r in range(2):
        write_volume(tmp_path / f"blk-{r}.h5", 4)
    (tmp_path / "small.toml").write_text(SCENE.replace('"vol.h5"', '"blk-*.h5"'))
    scene = load_scene(tmp_path / "small.toml")
    assert scene.volume.file.name == "blk-*.h5"
    base = acc.exact_cache_key(scene, 1)
    assert acc.exact_cache_key(scene, 1) == base
    st = os.stat(tmp_path / "blk-1.h5")
    os.utime(tmp_path / "blk-1.h5", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))   # rewritten
    moved = acc.exact_cache_key(scene, 1)
    assert moved != base
    write_volume(tmp_path / "blk-2.h5", 4)                                          # one more
    assert acc.exact_cache_key(scene, 1) not in (base, moved)


def test_table_error_is_reported_against_the_exact_function(study):
    """transfer_function.table = N: the reference row is the exact function
    (tf_table 0, the same cached image), every other row says N, and a
    context row renders `exact` through the table: the table's own error,
    small but not zero (the float64-model bound of test_options: 2.7e-4 at
    256 entries, max |difference|)."""
    d, out, cache, plain = study
    scene = load_scene(d / "small.toml", ["transfer_function.table=256"])
    rows = acc.sweep(scene, ["4"], [1.0], repeat=1, cache_dir=cache)
    assert rows[0]["shading"] == "exact" and rows[0]["tf_table"] == 0 and rows[0]["cached"]
    assert [r["shading"] for r in rows[1:4]] == ["exact", "none", "phong"]
    assert all(r["tf_table"] == 256 for r in rows[1:])
    own = rows[1]
    assert 0.0 < own["rmse"] < 1e-3 and own["max_alpha_diff"] < 1e-3, own
    path = acc.write_csv(rows, out / "table.csv")
    back = acc.read_csv(path)
    assert [r["tf_table"] for r in back] == [0] + [256] * (len(rows) - 1)
    # A file written before the column: read as the exact function.
    lines = path.read_text().splitlines()
    old = out / "old.csv"
    old.write_text("\n".join(line.rsplit(",", 4)[0] for line in lines) + "\n")   # before tf_table
    assert [r["tf_table"] for r in acc.read_csv(old)] == [0] * len(rows)


def test_cheapest(study):
    rows = study[3]
    shadow = [r for r in rows if r["shading"] == "shadow"]
    limit = sorted(r["rmse"] for r in shadow)[len(shadow) // 2]
    best = acc.cheapest(rows, limit)
    ok = [r for r in shadow if r["rmse"] <= limit]
    assert best in ok and best["total_seconds"] == min(r["total_seconds"] for r in ok)
    assert acc.cheapest(rows, 0.0) is None
    fake = [dict(shading="shadow", rmse=0.1, total_seconds=1.0),
            dict(shading="shadow", rmse=0.01, total_seconds=3.0),
            dict(shading="shadow", rmse=0.02, total_seconds=2.0),
            dict(shading="none", rmse=0.001, total_seconds=0.1)]
    assert acc.cheapest(fake, 0.05) is fake[2]
    assert acc.cheapest(fake, 0.5) is fake[0]
    assert acc.cheapest(fake, 0.005) is None
    with pytest.raises(acc.AccuracyError):
        acc.cheapest(fake, -1)


def test_max_rmse_driver(study, capsys):
    d, out, cache, rows = study
    base = [str(d / "small.toml"), "--resolutions", "4", "16", "--light-steps", "1",
            "--repeat", "1", "--cache-dir", str(cache), "--no-context"]
    r16 = next(r["rmse"] for r in rows if r["shading"] == "shadow"
               and r["shadow_resolution"] == "16x16x16" and r["light_step"] == 0.5)
    capsys.readouterr()
    rc = driver.main(base + ["--out-dir", str(d / "pick"), "--max-rmse", str(1.5 * r16)])
    text = capsys.readouterr().out
    assert rc == 0
    picked = acc.read_csv(d / "pick" / "accuracy.csv")
    best = acc.cheapest(picked, 1.5 * r16)
    assert best is not None
    assert f"cheapest with RMSE <= {1.5 * r16:g}: resolution {best['shadow_resolution']}" in text
    rc = driver.main(base + ["--out-dir", str(d / "none"), "--max-rmse", "1e-9"])
    text = capsys.readouterr().out
    assert rc == 2 and "no shadow configuration has RMSE <= 1e-09" in text
    assert (d / "none" / "accuracy.csv").exists()


def test_driver_bad_arguments(study, capsys):
    d = study[0]
    for args in (["--resolutions", "1"], ["--light-steps", "0"], ["--repeat", "0"],
                 ["--max-rmse", "-1"], ["--set", "camera.fov=200"]):
        rc = driver.main([str(d / "small.toml"), "--out-dir", str(d / "bad"), *args])
        err = capsys.readouterr().err
        assert rc == 1 and err.startswith("miniapp-accuracy: error:") and len(err.splitlines()) == 1
    assert not (d / "bad").exists()
    assert driver.main([str(d / "small.toml"), "--light-steps", "x"]) == 1    # not 2
    assert driver.main(["--help"]) == 0


def luminance_model(img):
    """MODEL.md 7's Y of premultiplied RGB, in float64."""
    rgb = np.asarray(img, dtype=np.float64)[..., :3]
    return 0.2125 * rgb[..., 0] + 0.7154 * rgb[..., 1] + 0.0721 * rgb[..., 2]


def _ssim_numpy(x, y, win=7, k1=0.01, k2=0.03, data_range=1.0):
    """Wang et al.'s mean SSIM as MODEL.md 7 names it (scikit-image's
    structural_similarity, its defaults): 7 x 7 uniform windows, sample
    (co)variances (N - 1), C1 = (k1 L)^2, C2 = (k2 L)^2, averaged over the
    windows wholly inside the image (scikit-image crops the (win - 1) / 2
    border its filter pads); written from the formula, not the library."""
    wx = np.lib.stride_tricks.sliding_window_view(x, (win, win))
    wy = np.lib.stride_tricks.sliding_window_view(y, (win, win))
    n = win * win
    mx, my = wx.mean(axis=(-2, -1)), wy.mean(axis=(-2, -1))
    dx, dy = wx - mx[..., None, None], wy - my[..., None, None]
    vx = (dx * dx).sum(axis=(-2, -1)) / (n - 1)
    vy = (dy * dy).sum(axis=(-2, -1)) / (n - 1)
    cxy = (dx * dy).sum(axis=(-2, -1)) / (n - 1)
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return float(s.mean())


def test_metrics_match_numpy():
    rng = np.random.default_rng(3)
    ref = rng.random((32, 40, 4)).astype(np.float32)
    img = np.clip(ref + rng.normal(0.0, 0.05, ref.shape), 0, 1).astype(np.float32)
    e = acc.image_error(img, ref)
    d = img.astype(np.float64)[..., :3] - ref.astype(np.float64)[..., :3]
    rmse = math.sqrt(np.mean(d * d))
    assert e["rmse"] == pytest.approx(rmse, rel=1e-12)
    assert e["psnr"] == pytest.approx(20 * math.log10(1.0 / rmse), rel=1e-12)
    assert e["max_alpha_diff"] == pytest.approx(
        np.max(np.abs(img[..., 3].astype(np.float64) - ref[..., 3])), rel=1e-12)
    assert 0 < e["ssim"] < 1
    assert e["ssim"] == pytest.approx(_ssim_numpy(luminance_model(img), luminance_model(ref)),
                                      rel=1e-9)
    y, px = acc.luminance(ref), ref[5, 7].astype(np.float64)
    assert y[5, 7] == pytest.approx(0.2125 * px[0] + 0.7154 * px[1] + 0.0721 * px[2], rel=1e-12)
    same = acc.image_error(ref, ref)
    assert same["rmse"] == 0 and same["psnr"] == math.inf and same["ssim"] == pytest.approx(1.0)
    with pytest.raises(acc.AccuracyError):
        acc.image_error(ref[..., :3], ref[..., :3])
    with pytest.raises(MiniappError):
        acc.parse_resolution("8x8")
    assert acc.parse_resolution("8") == (8, 8, 8) and acc.parse_resolution("8x4x2") == (8, 4, 2)


@pytest.mark.mpi
def test_accuracy_under_mpi(study, tmp_path):
    d = study[0]
    p = subprocess.run([str(BIN / "mpiexec"), "-n", "2", str(BIN / "miniapp-accuracy"),
                        str(d / "small.toml"), "--resolutions", "4", "8", "--light-steps", "1",
                        "--repeat", "1", "--out-dir", str(tmp_path / "o"),
                        "--cache-dir", str(tmp_path / "c"), "--no-context"],
                       capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr + p.stdout
    assert p.stdout.count("miniapp-accuracy:") == 1           # the root prints
    rows = acc.read_csv(tmp_path / "o" / "accuracy.csv")
    assert [r["ranks"] for r in rows] == [2, 2, 2]
    assert rows[1]["rmse"] > rows[2]["rmse"] > 0



@pytest.mark.mpi
def test_sweep_rows_are_every_ranks(study, tmp_path):
    """accuracy.sweep's rows, and cheapest on them, are the same on every
    rank (the phase times are the root's records, broadcast): rank 1's
    shadow rows had zero seconds and cheapest chose another resolution."""
    d = study[0]
    job = tmp_path / "rows.py"
    job.write_text(
        "import json, sys\n"
        "from mpi4py import MPI\n"
        "from miniapp import accuracy as acc\n"
        "from miniapp.scene import load_scene\n"
        "comm = MPI.COMM_WORLD\n"
        "rows = acc.sweep(load_scene(sys.argv[1]), ['4', '8'], [1.0], comm, repeat=1,\n"
        "                 cache_dir=sys.argv[2], context=False)\n"
        "best = acc.cheapest(rows, 1.0)\n"
        "mine = [[r['shadow_resolution'], r['shadow_seconds'], r['total_seconds']] for r in rows]\n"
        "got = comm.gather([mine, best['shadow_resolution'] if best else None], root=0)\n"
        "if comm.rank == 0:\n"
        "    json.dump(got, open(sys.argv[3], 'w'))\n")
    out = tmp_path / "rows.json"
    p = subprocess.run([str(BIN / "mpiexec"), "-n", "2", sys.executable, str(job),
                        str(d / "small.toml"), str(tmp_path / "c"), str(out)],
                       capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr + p.stdout
    (rows0, best0), (rows1, best1) = json.loads(out.read_text())
    assert rows0 == rows1 and best0 == best1 and best0
    assert all(r[1] > 0 for r in rows0[1:])                  # the shadow rows' own seconds


def test_old_accuracy_csvs_read_with_the_later_columns_default(tmp_path):
    """A CSV written before tf_table, or before shadow_method / sweep_span /
    sweep_step, reads with their defaults; a current one keeps its values."""
    row = {"scene": "s", "dims": "8x8x8", "ranks": 1, "device": "d", "shading": "shadow",
           "shadow_resolution": "4x4x4", "light_step": 0.5, "shadow_seconds": 0.1,
           "render_seconds": 0.2, "total_seconds": 0.3, "rmse": 0.01, "psnr": 40.0,
           "ssim": 0.99, "max_alpha_diff": 0.0, "tf_table": 0, "shadow_method": "sweep",
           "sweep_span": 3, "sweep_step": 3.0}
    for upto in (14, 15, len(acc.COLUMNS)):
        cols = acc.COLUMNS[:upto]
        path = tmp_path / f"a{upto}.csv"
        path.write_text(",".join(cols) + "\n" + ",".join(str(row[c]) for c in cols) + "\n")
        (got,) = acc.read_csv(path)
        assert got["tf_table"] == 0 and got["rmse"] == 0.01
        if upto == len(acc.COLUMNS):
            assert (got["shadow_method"], got["sweep_span"], got["sweep_step"]) == ("sweep", 3, 3.0)
        else:
            assert (got["shadow_method"], got["sweep_span"], got["sweep_step"]) == ("", "", "")


@pytest.mark.mpi
def test_a_device_no_rank_has_is_one_line_under_mpi(study, tmp_path):
    """--device matching nothing, under mpiexec: every rank has the error,
    so it is the root's one line and exit 1 (the exact cache key's device
    pick ran outside agree, and each rank aborted the job with its own)."""
    d = study[0]
    p = subprocess.run([str(BIN / "mpiexec"), "-n", "2", str(BIN / "miniapp-accuracy"),
                        str(d / "small.toml"), "--resolutions", "4", "--light-steps", "1",
                        "--repeat", "1", "--no-cache", "--no-context", "--device", "nosuchdevice",
                        "--out-dir", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=240)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 1 and len(lines) == 1, p.stderr
    assert lines[0].startswith("miniapp-accuracy: error: ") and "nosuchdevice" in lines[0]
