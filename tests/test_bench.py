"""miniapp-bench's counts (issue 8): the samples a render kernel takes, as
its COUNT_SAMPLES build reports them, against the float64 model's own
samples (tests/reference.py: the sample points inside the volume); and the
fetch-only ceiling kernel takes the same samples.  No timing is asserted
anywhere."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import reference as ref
from blocks import OneBlock, whole_block
from test_render import blob_volume, scene_for


def _model_samples(sc, vol):
    """The points the model samples (MODEL.md 3), as ref.render forms them."""
    field = ref.Field(vol)
    o, dirs = ref.camera_rays(sc.camera)
    D = dirs.reshape(-1, 3)
    step = float(sc.render.step)
    cap = float(ref._far_distance(o, field.lo, field.hi)) + step
    kmin, kmax = ref._candidate_k(o, D, field.lo, field.hi, step, cap)
    pts = []
    for r in range(D.shape[0]):
        k = np.arange(kmin[r], kmax[r] + 1)
        p = o + (k * step)[:, None] * D[r]
        pts.append(p[field.inside(p)])
    return field, np.concatenate(pts)


# A transfer function clear below 0.3: whole spans of transparent samples,
# which render_spans classifies and then does no more work for (still taken).
CLEAR_LOW = ((0.0, 0.0, 0.0, 0.0, 0.0), (0.3, 0.9, 0.5, 0.1, 0.0),
             (0.6, 0.2, 0.8, 0.4, 0.35), (1.0, 1.0, 1.0, 1.0, 0.8))


@pytest.mark.parametrize("shading", ["none", "phong"])
@pytest.mark.parametrize("points", ["default", "clear-low"])
def test_count_samples_is_the_models_sample_count(device, shading, points):
    """No skipping, no termination: the kernel takes every sample the model
    does (float rounding at the volume's faces may move one, no more than
    1 in 10^4); with skipping and termination it takes fewer."""
    vol = blob_volume()
    sc = scene_for(shading, **({"points": CLEAR_LOW} if points == "clear-low" else {}))
    _, pts = _model_samples(sc, vol)
    full = dataclasses.replace(sc, render=dataclasses.replace(sc.render, termination=0.0))
    n = OneBlock(device, full, whole_block(vol), (0.0, 1.0), skip_empty=False).renderer.count_samples()
    assert abs(n - len(pts)) <= max(2, len(pts) // 10_000), (n, len(pts))
    fewer = OneBlock(device, sc, whole_block(vol), (0.0, 1.0)).renderer.count_samples()
    assert 0 < fewer <= n


@pytest.mark.parametrize("shading", ["none", "phong"])
def test_count_samples_counts_clear_spans(device, shading):
    """Skipping on, but no macrocell empty (a vertex of value 1 in each, 0
    elsewhere, under a function clear below 0.3): no jump, so the kernel
    still takes every sample the model does, the clear spans' included,
    which render_spans only classifies."""
    vol = np.zeros((21, 21, 21))
    vol[4::8, 4::8, 4::8] = 1.0                  # vertices 4, 12, 20: one per 8^3 macrocell
    sc = scene_for(shading, points=CLEAR_LOW)
    _, pts = _model_samples(sc, vol)
    full = dataclasses.replace(sc, render=dataclasses.replace(sc.render, termination=0.0,
                                                              kernel="spans"))
    r = OneBlock(device, full, whole_block(vol), (0.0, 1.0)).renderer
    assert r.kernel_name == "render_spans"
    n = r.count_samples()
    assert abs(n - len(pts)) <= max(2, len(pts) // 10_000), (n, len(pts))


def test_fetch_ceiling_fetches_the_models_values(device):
    from miniapp.ceilings import fetch_march, stream_bandwidth
    vol = blob_volume()
    sc = scene_for("none")
    r = OneBlock(device, sc, whole_block(vol), (0.0, 1.0), skip_empty=False)
    n, secs = fetch_march(device, r.db, sc, runs=1)
    field, pts = _model_samples(sc, vol)
    assert abs(n - len(pts)) <= max(2, len(pts) // 10_000), (n, len(pts))
    assert secs > 0 and stream_bandwidth(device, 1 << 20, runs=1) > 0
    # Eight rays per work item in float8 lanes, and spans: the very same samples.
    for kind in ("lanes", "spans"):
        n4, secs4 = fetch_march(device, r.db, sc, runs=1, kind=kind)
        assert n4 == n and secs4 > 0


def _model_light_samples(field, light, points) -> int:
    """The light samples of MODEL.md 4 for the rays of `light` to `points`:
    s_k = k step from the ray's start, k >= 0, s_k < the distance, inside
    the bounds (the sample set ref._march_light multiplies over)."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    o = ref.light_origins(field, light, P)
    if light.direction is not None:
        dirs = np.broadcast_to(np.asarray(light.direction, dtype=np.float64), P.shape)
        dist = np.maximum(np.einsum("ij,ij->i", P - o, dirs), 0.0)
    else:
        diff = P - o
        dist = np.linalg.norm(diff, axis=-1)
        dirs = diff / np.where(dist > 0, dist, 1.0)[:, None]
    step = float(light.step)
    kmin, kmax = ref._candidate_k(o, dirs, field.lo, field.hi, step, dist)
    n = 0
    for r in range(P.shape[0]):
        k = np.arange(kmin[r], kmax[r] + 1)
        s = k * step
        q = o[r] + s[:, None] * dirs[r]
        n += int(np.count_nonzero((s < dist[r]) & field.inside(q)))
    return n


TWO_LIGHTS = [{"position": (-15.0, 40.0, 5.0), "step": 0.7},
              {"direction": (0.3, -1.0, 0.2), "step": 0.6}]


def test_light_counts_are_the_models_light_samples(device):
    """The local phase's count (MarchLocal.count_samples: shadow_local built
    with COUNT_LIGHT_SAMPLES) and both light ceilings (fetch_light, one
    sample at a time and in spans) against MODEL.md 4's light samples to
    every grid vertex, a point and a directional light: without skipping
    or stopping, every one of them (float rounding at the volume's faces may
    move one in 10^4); with them, the march takes fewer.  The ceilings'
    two kinds fetch the same values."""
    import pyopencl as cl
    from miniapp.ceilings import fetch_light
    vol = blob_volume()
    sc = scene_for("shadow", lights=TWO_LIGHTS, resolution=(9, 8, 10))
    full = dataclasses.replace(sc, render=dataclasses.replace(sc.render, termination=0.0))
    r = OneBlock(device, full, whole_block(vol), (0.0, 1.0), skip_empty=False)
    field = ref.Field(vol)
    pts = ref.grid_vertices(sc.shadow.resolution, field.lo, field.hi)
    want = sum(_model_light_samples(field, light, pts) for light in sc.lights)
    tol = max(2, want // 10_000)
    n = r.shadow.local.count_samples(r.shadow.grid_t)
    assert abs(n - want) <= tol, (n, want)
    sums = {}
    for kind in ("ray", "spans"):
        got, secs = fetch_light(device, r.db, r.shadow.lights, r.shadow.grid_t, runs=1, kind=kind)
        assert abs(got - want) <= tol and secs > 0, (kind, got, want)
    for kind, name in (("ray", "fetch_light"), ("spans", "fetch_light_spans")):
        from miniapp.kernels import SPAN_DEPTH
        k = device.kernel("bench.cl", name, {"LIGHT_SPAN": SPAN_DEPTH})
        nv = int(np.prod(sc.shadow.resolution))
        out = device.empty(8 * nv)
        device.launch(k, tuple(sc.shadow.resolution), device.local_size(k, name, 3), r.db.vol,
                      r.db.volume, *r.shadow.lights.args, r.shadow.grid_t, out)
        a = np.empty((nv, 2), np.float32)
        cl.enqueue_copy(device.queue, a, out)
        device.queue.finish()
        sums[kind] = a
    np.testing.assert_array_equal(sums["spans"][:, 1], sums["ray"][:, 1])
    np.testing.assert_allclose(sums["spans"][:, 0], sums["ray"][:, 0], rtol=1e-5, atol=1e-5)
    # Skipping: under CLEAR_LOW the values below 0.3 are clear, so the
    # macrocells where the blobs are faint are empty.
    clear = scene_for("shadow", lights=TWO_LIGHTS, resolution=(9, 8, 10), points=CLEAR_LOW)
    sh = {skip: OneBlock(device, clear, whole_block(vol), (0.0, 1.0), skip_empty=skip).shadow
          for skip in (False, True)}
    assert 0 < sh[True].local.count_samples(sh[True].grid_t) < sh[False].local.count_samples(
        sh[False].grid_t)
    # shadow.skip_hidden: the vertices no visible sample reads march nothing.
    hidden = dataclasses.replace(clear, shadow=dataclasses.replace(clear.shadow, skip_hidden=True))
    sh_h = OneBlock(device, hidden, whole_block(vol), (0.0, 1.0)).shadow
    assert 0 < sh_h.local.count_samples(sh_h.grid_t) < sh[True].local.count_samples(sh[True].grid_t)


def test_light_count_counts_clear_spans(device):
    """Skipping on, no macrocell empty, most light spans clear (the volume
    of test_count_samples_counts_clear_spans): the march classifies the
    clear spans and goes on, and counts their samples as taken."""
    vol = np.zeros((21, 21, 21))
    vol[4::8, 4::8, 4::8] = 1.0
    sc = scene_for("shadow", lights=TWO_LIGHTS, resolution=(7, 6, 8), points=CLEAR_LOW)
    full = dataclasses.replace(sc, render=dataclasses.replace(sc.render, termination=0.0))
    sh = OneBlock(device, full, whole_block(vol), (0.0, 1.0)).shadow
    field = ref.Field(vol)
    pts = ref.grid_vertices(sc.shadow.resolution, field.lo, field.hi)
    want = sum(_model_light_samples(field, light, pts) for light in sc.lights)
    n = sh.local.count_samples(sh.grid_t)
    assert abs(n - want) <= max(2, want // 10_000), (n, want)


@pytest.mark.parametrize("mode", ["shadow", "phong"])
def test_reads_ceilings_read_what_the_mode_reads(device, mode):
    """fetch_reads_shadow and fetch_reads_phong take fetch_march's samples
    and sum each one's value and what the mode reads besides (each light's
    grid interpolated at the sample; the gradient's three components),
    against the float64 model's sum over the same points (the grids as the
    kernels computed them, interpolated by reference.interp_grid; the
    gradient by reference.Field.gradient), one sample at a time, in spans
    and in lanes (fetch_lanes built with READS) alike, on an image whose
    width and height are odd (the lanes' edge blocks)."""
    from miniapp.ceilings import fetch_march, fetch_reads
    from miniapp.kernels import f4
    vol = blob_volume()
    sc = scene_for(mode, lights=TWO_LIGHTS, resolution=(9, 8, 10), width=37, height=23)
    r = OneBlock(device, sc, whole_block(vol), (0.0, 1.0), skip_empty=False)
    field, pts = _model_samples(sc, vol)
    want = field.value(pts)[0]
    if mode == "shadow":
        r.shadow_local()
        args = [r.shadow.grid, r.shadow.grid_t, np.int32(r.shadow.lights.count)]
        for grid in r.read_shadows():
            want = want + ref.interp_grid(grid, field.lo, field.hi, pts)
    else:
        args = [f4(r.db.block.spacing)]
        want = want + field.gradient(pts).sum(axis=-1)
    n, _ = fetch_march(device, r.db, sc, runs=1)
    for shape in ("ray", "spans", "lanes"):
        got = _reads_sum(device, r.db, sc, mode, args, shape)
        assert got[1] == n, (shape, got[1], n)
        np.testing.assert_allclose(got[0], want.sum(), rtol=2e-4, err_msg=shape)
        samples, secs = fetch_reads(device, r.db, sc, mode, args, shape, runs=1)
        assert samples == n and secs > 0


def _reads_sum(device, db, sc, mode, args, shape) -> tuple[float, int]:
    """A reads ceiling's sum over every pixel (float64) and its samples:
    fetch_reads_<mode> (shape ray or spans) or fetch_lanes with READS."""
    import pyopencl as cl
    from miniapp.ceilings import READS_CODES
    from miniapp.kernels import LANES_W, camera_struct, lanes_defines, lanes_items
    from miniapp.render.camera import camera_frame, screen_rect
    frame = camera_frame(sc.camera)
    x, y, w, h = rect = screen_rect(frame, *db.block.bounds())
    cam = camera_struct(frame, rect, sc.render.step, db.ratio(sc.render.step), 0.2)
    if shape == "lanes":
        name, items = "fetch_lanes", lanes_items(w, h, LANES_W)
        defines = {**lanes_defines(LANES_W), "READS": READS_CODES[mode]}
    else:
        name, items, defines = f"fetch_reads_{mode}", (w, h), {"READ_SPANS": int(shape == "spans")}
    k = device.kernel("bench.cl", name, defines)
    out = device.empty(8 * w * h)
    device.launch(k, items, device.local_size(k, name, 2), db.vol, db.volume, cam, *args, out)
    a = np.empty((h * w, 2), np.float32)
    cl.enqueue_copy(device.queue, a, out)
    device.queue.finish()
    return float(a[:, 0].astype(np.float64).sum()), int(a[:, 1].astype(np.int64).sum())


@pytest.mark.parametrize("lanes", [4, 8])
def test_fetch_lanes_and_spans_fetch_what_the_one_ray_march_fetches(device, lanes):
    """fetch_lanes' (at both widths) and fetch_spans' per-pixel sums and
    counts against fetch_march's, on an image whose width and height are
    odd (the blocks of lanes at its right and bottom edges repeat a pixel
    and write nothing)."""
    import pyopencl as cl
    from miniapp.kernels import camera_struct, lanes_defines, lanes_items
    from miniapp.render.camera import camera_frame, screen_rect
    vol = blob_volume()
    sc = scene_for("none", width=37, height=23)
    r = OneBlock(device, sc, whole_block(vol), (0.0, 1.0), skip_empty=False)
    frame = camera_frame(sc.camera)
    rect = screen_rect(frame, *r.db.block.bounds())
    x, y, w, h = rect
    cam = camera_struct(frame, rect, sc.render.step, r.db.ratio(sc.render.step), 0.2)
    got = {}
    for name, items, defines in (("fetch_march", (w, h), None),
                                 ("fetch_lanes", lanes_items(w, h, lanes), lanes_defines(lanes)),
                                 ("fetch_spans", (w, h), None)):
        k = device.kernel("bench.cl", name, defines)
        out = device.empty(8 * w * h)
        device.launch(k, items, device.local_size(k, name, 2), r.db.vol, r.db.volume, cam, out)
        a = np.empty((h, w, 2), np.float32)
        cl.enqueue_copy(device.queue, a, out)
        device.queue.finish()
        got[name] = a
    one = got["fetch_march"]
    for other in (got["fetch_lanes"], got["fetch_spans"]):
        np.testing.assert_array_equal(other[..., 1], one[..., 1])
        np.testing.assert_allclose(other[..., 0], one[..., 0], rtol=1e-5, atol=1e-5)
    assert one[..., 1].sum() > 1000


def test_remembered_group_shape_is_used_and_changes_nothing(device, tmp_path, monkeypatch):
    """tuning.remember stores a shape per device; the next renderer launches
    with it (cut to what the device allows), and the image is the same to
    the bit as with the default shape."""
    from miniapp import tuning
    vol = blob_volume()
    sc = scene_for("shadow")
    r0 = OneBlock(device, sc, whole_block(vol), (0.0, 1.0))
    r0.shadow_local()
    want = r0.render()[1]
    name = r0.renderer.kernel_name          # render, or render_lanes (render.kernel = auto)
    assert r0.renderer.local == tuning.DEFAULTS[name][:2]
    monkeypatch.setenv("MINIAPP_TUNING", str(tmp_path / "wg.json"))
    tuning.remember(device, {name: (16, 2, 1), "shadow_local": (2, 2, 2)})
    r1 = OneBlock(device, sc, whole_block(vol), (0.0, 1.0))
    assert r1.renderer.local == (16, 2) and r1.shadow.local.local == (2, 2, 2)
    r1.shadow_local()
    got = r1.render()[1]
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))


def test_remembered_kernel_choice_is_taken_by_auto_and_changes_nothing(device, tmp_path,
                                                                       monkeypatch):
    """tuning.remember's kernel choice per shading mode: render.kernel =
    auto then takes it where it is built (spans for none), and not where it
    is not (lanes for exact: one ray), the timings' render_kernel column
    says the same, and the image is the one-ray kernel's to the bit either
    way."""
    import dataclasses
    from miniapp import tuning
    from miniapp.pipeline import run_columns
    from miniapp.decomposition import decompose
    vol = blob_volume()
    images = {}
    for tuned in (False, True):
        if tuned:
            monkeypatch.setenv("MINIAPP_TUNING", str(tmp_path / "wg.json"))
            tuning.remember(device, {}, {"none": "spans", "exact": "lanes"})
            assert tuning.remembered_kernel(device, "none") == "spans"
            assert tuning.remembered_kernel(device, "shadow") is None
        for mode in ("none", "exact"):
            sc = scene_for(mode)
            r = OneBlock(device, sc, whole_block(vol), (0.0, 1.0))
            cpu = device.device.type & 2            # CL_DEVICE_TYPE_CPU: the lanes
            default = "render_lanes" if cpu and mode == "none" else "render"
            want = "render_spans" if tuned and mode == "none" else default
            assert r.renderer.kernel_name == want, (tuned, mode)
            d = decompose(vol.shape[::-1], 1, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), None, ghost=1)
            kind = run_columns(sc, 1, d, device.device, "blob")["render_kernel"]
            assert "render_" + kind == want or (kind == "ray" and want == "render")
            images[(tuned, mode)] = r.render()[1]
    ray = OneBlock(device, dataclasses.replace(
        scene_for("none"), render=dataclasses.replace(scene_for("none").render, kernel="ray")),
        whole_block(vol), (0.0, 1.0)).render()[1]
    for mode in ("none", "exact"):
        assert np.array_equal(images[(True, mode)].view(np.uint32),
                              images[(False, mode)].view(np.uint32))
    assert np.array_equal(images[(True, "none")].view(np.uint32), ray.view(np.uint32))


def test_tune_remembers_one_candidate_per_kernel(tmp_path, monkeypatch, capsys):
    """miniapp-bench --tune times every candidate shape of render,
    shadow_local and the sweep's kernel on the scene and writes the fastest of each for this
    device; the next local_size reads it back.  (Which is fastest is not
    asserted: that is a measurement.)"""
    from pathlib import Path
    import json
    from miniapp import tuning
    from miniapp.device import open_device
    from miniapp.drivers import bench
    path = tmp_path / "workgroups.json"
    monkeypatch.setenv("MINIAPP_TUNING", str(path))
    scene = Path(__file__).resolve().parents[1] / "inputs" / "default.toml"
    assert bench.main([str(scene), "--tune", "--set", "camera.width=48",
                       "--set", "camera.height=48", "--set", "shadow.resolution=[8,8,8]"]) == 0
    out = capsys.readouterr().out
    saved = json.loads(path.read_text())
    (entry,) = saved.values()
    # the render kernel render.kernel = auto picks: render, or the lanes or spans on a CPU
    (name,) = [k for k in entry if k.startswith("render")]
    assert f"{name}:" in out and "shadow_local:" in out
    assert tuple(entry[name])[:2] in {c[:2] for c in tuning.CANDIDATES[name]}
    assert tuple(entry["shadow_local"]) in {tuple(c) for c in tuning.CANDIDATES["shadow_local"]}
    # the sweep's kernel: sweep_lanes on a CPU, sweep_level elsewhere
    (sweep,) = [k for k in entry if k.startswith("sweep")]
    assert f"{sweep}:" in out
    assert tuple(entry[sweep]) in {tuple(c) for c in tuning.CANDIDATES[sweep]}
    # render.kernel = auto's choice per mode, among the kernels built for it
    kinds = entry[tuning.AUTO_KERNELS]
    assert kinds["none"] in {"ray", "lanes", "spans"} and kinds["shadow"] in {"ray", "lanes", "spans"}
    assert kinds["phong"] in {"ray", "lanes", "spans"}
    for mode in ("none", "shadow", "phong"):
        assert f"render.kernel = auto, {mode}: ray " in out
    dev = open_device()
    k = dev.kernel("render.cl", name, {"SHADING": 1, "TF_TABLE": 1})   # builds every render kernel
    assert dev.local_size(k, name, 2) == tuple(entry[name])[:2]


def test_warm_up_keeps_the_device_busy_at_least_that_long(device):
    """ceilings.warm_up launches cl/bench.cl spin until its seconds have
    passed (one launch at least, even for 0 s), and spin writes nothing: its
    chain of multiply-adds stays positive, so the buffer keeps its bytes."""
    import time
    import pyopencl as cl
    from miniapp import ceilings
    t = time.perf_counter()
    assert ceilings.warm_up(device, 0.0) == 1
    n = ceilings.warm_up(device, 0.05)
    assert n >= 1 and time.perf_counter() - t >= 0.05
    k = device.kernel("bench.cl", "spin")
    out = device.buffer(np.full(4, 7.0, np.float32))
    device.launch(k, (256,), (64,), out, np.int32(ceilings.SPIN_STEPS))
    got = np.empty(4, np.float32)
    cl.enqueue_copy(device.queue, got, out)
    device.queue.finish()
    assert np.array_equal(got, np.full(4, 7.0, np.float32))


def test_bench_warms_up_before_every_run(monkeypatch, capsys):
    """miniapp-bench --warm-up S: ceilings.warm_up(S) on the run's device
    before each of the --runs runs of every mode and variant, and the
    report says so; a negative S is refused."""
    from pathlib import Path
    from miniapp import ceilings
    from miniapp.drivers import bench
    calls = []
    real = ceilings.warm_up

    def counting(dev, seconds):
        calls.append(seconds)
        return real(dev, seconds)

    monkeypatch.setattr(ceilings, "warm_up", counting)
    scene = str(Path(__file__).resolve().parents[1] / "inputs" / "default.toml")
    small = ["--set", "camera.width=32", "--set", "camera.height=32",
             "--set", "shadow.resolution=[8,8,8]"]
    assert bench.main([scene, *small, "--modes", "none", "shadow", "--runs", "2",
                       "--vs", "shadow.method=sweep", "--no-ceilings",
                       "--warm-up", "0.01"]) == 0
    out = capsys.readouterr().out
    assert calls == [0.01] * (2 * 2 * 2)          # modes x runs x variants
    assert "each run after 0.01 s of --warm-up" in out
    with pytest.raises(SystemExit):
        bench.main([scene, "--warm-up", "-1"])


def test_a_frames_total_is_its_wall_time_waits_included():
    """miniapp-bench's first and later frame are the slowest rank's wall
    time: a frame's total record holds its waits apart (wait_seconds), and
    on P ranks the slowest rank's own seconds were short of the frame's
    elapsed time (0.665 against 0.979 s in the review's case).  The phases'
    own columns stay their work."""
    from miniapp.drivers.bench import _slowest
    rows = [dict(rank=0, frame=0, phase="total", seconds=0.665, wait_seconds=0.314),
            dict(rank=1, frame=0, phase="total", seconds=0.35, wait_seconds=0.629),
            dict(rank=0, frame=1, phase="total", seconds=0.2, wait_seconds=0.1),
            dict(rank=1, frame=1, phase="total", seconds=0.25, wait_seconds=0.0),
            dict(rank=0, frame=1, phase="render", seconds=0.15, wait_seconds=0.05),
            dict(rank=1, frame=0, phase="shadow.local", seconds=0.3, wait_seconds=0.2)]
    got = _slowest(rows, first_run=False)
    assert got["first frame"] == pytest.approx(0.979)
    assert got["later frame"] == pytest.approx(0.3)
    assert got["render"] == pytest.approx(0.15) and got["shadow.local"] == pytest.approx(0.3)
