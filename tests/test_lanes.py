"""render_lanes (cl/render.cl: eight rays per work item in float8 lanes) and
render_spans (one ray per work item, its samples in spans vectorised along
the ray; with the view table and with the exact transfer function) against
render (one ray per work item): the same image to the bit on this device,
and for the lanes the same number of samples (the spans take the same ones
where no macrocell is skipped), in every case where they could part from the
one-ray loop: a row width that is not a multiple of four,
lanes that end or terminate before the others, empty-space jumps taken by
some lanes and not others, rays lying in block planes on the faces between
blocks, NaN and Inf data, NaN (not computed) shadow-grid vertices, several
lights.  The lanes and spans images are also held against the float64
model (tests/reference.py, MODEL.md), within the table's own error and the
exact path's."""

from __future__ import annotations

import contextlib
import dataclasses

import numpy as np
import pytest

import reference as ref
from miniapp.kernels import lanes_defines
from blocks import OneBlock, blocks_of, whole_block
from test_render import POINTS, SPARSE_POINTS, blob_volume, scene_for


def _variant(sc, kernel, table=256, **render):
    return dataclasses.replace(
        sc, transfer_function=dataclasses.replace(sc.transfer_function, table=table),
        render=dataclasses.replace(sc.render, kernel=kernel.rstrip("4"), **render))


# (kernel, transfer_function.table): the lanes (eight rays a work item,
# kernels.LANES_W, and four: lanes4) and the spans, each with the table and
# with the exact function
KINDS = [("lanes", 256), ("lanes", 0), ("lanes4", 256), ("lanes4", 0), ("spans", 256),
         ("spans", 0)]
KIND_IDS = ["lanes-table", "lanes-exact", "lanes4-table", "lanes4-exact", "spans-table",
            "spans-exact"]
# (kind, shading): the lanes and the spans are built for none, shadow and phong
MODES = [pytest.param(k, m, id=f"{i}-{m}") for k, i in zip(KINDS, KIND_IDS)
         for m in ("none", "shadow", "phong")]
NAMES = {"ray": "render", "lanes": "render_lanes", "lanes4": "render_lanes", "spans": "render_spans"}


@contextlib.contextmanager
def _lanes_width(kernel):
    """render_lanes built and launched four rays a work item for `lanes4`."""
    import miniapp.render as render
    saved = render.LANES
    render.LANES = 4 if kernel == "lanes4" else saved
    try:
        yield
    finally:
        render.LANES = saved


def _both(device, sc, block, kind, rng=(0.0, 1.0), skip_empty=True, shadow=None):
    """(image, samples) of the ray kernel and of kind's on one block."""
    kernel, table = kind
    out = {}
    for k in ("ray", kernel):
        s = _variant(sc, k, table=table)
        if shadow is not None:
            s = dataclasses.replace(s, shadow=dataclasses.replace(s.shadow, **shadow))
        with _lanes_width(k):
            r = OneBlock(device, s, block, rng, skip_empty=skip_empty)
            assert r.renderer.kernel_name == NAMES[k]
            if k.startswith("lanes"):
                assert r.renderer.defines["LANES_W"] == (4 if k == "lanes4" else 8)
            if s.render.shading == "shadow":
                r.shadow_local()
            out[k] = (r.render()[1], r.renderer.count_samples())
    return out


def _assert_same(out, same_samples=None):
    """The same bits; the same samples for the lanes (always) and the spans
    where asked (no macrocell skipping: they check at other samples)."""
    kernel = next(k for k in out if k != "ray")
    (a, na), (b, nb) = out["ray"], out[kernel]
    assert a.shape == b.shape and a.size > 0
    assert na > 0 and nb > 0, (na, nb)
    if same_samples if same_samples is not None else kernel.startswith("lanes"):
        assert na == nb, (na, nb)
    assert np.array_equal(a.view(np.uint32), b.view(np.uint32)), \
        f"{np.count_nonzero(a != b)} values differ, largest {np.abs(a - b).max():.3g}"


@pytest.mark.parametrize("kind,shading", MODES)
@pytest.mark.parametrize("skip_empty", [True, False])
def test_lanes_equal_one_ray_to_the_bit(device, kind, shading, skip_empty):
    """A width of 39 (the last work item has seven lanes, three at width 4) on a sparse
    transfer function, where neighbouring lanes jump over different
    macrocells and end at different samples."""
    vol = blob_volume((34, 30, 36), seed=7)
    c = [0.5 * (n - 1) for n in vol.shape[::-1]]
    sc = scene_for(shading, points=SPARSE_POINTS, look_at=c, width=39, height=33,
                   position=(c[0] + 60, c[1] + 40, c[2] + 70), light=(c[0] - 40, c[1] + 50, c[2]),
                   resolution=(10, 10, 10))
    out = _both(device, sc, whole_block(vol), kind, skip_empty=skip_empty)
    _assert_same(out, same_samples=True if not skip_empty else None)
    img = out[kind[0]][0]
    assert img[..., 3].max() > 0.3


@pytest.mark.parametrize("table", [0, 256], ids=["exact", "table"])
@pytest.mark.parametrize("width", ["lanes", "lanes4"])
@pytest.mark.parametrize("shading", ["none", "phong"])
def test_lanes_step_at_the_transparent_start(device, width, shading, table):
    """The lanes skip the transfer function's lookup where every active
    lane's u is below its transparent start (cl/common.h lanes_tf_clear);
    here the function steps from opacity 0 to 0.6 at that very u, and
    plateaus of the volume hold exactly that value, so a skip at u equal to
    the start would drop them: the lanes give the one-ray kernel's bits
    (with the exact function's test `<` as `<=`, or the table's start one
    entry too far, they do not; with the exact function's start one point
    too far, test_lanes_equal_one_ray_to_the_bit's exact cases fail)."""
    vol = blob_volume((34, 30, 36), seed=7)
    vol = np.where(vol > 0.3, 0.5, vol)               # plateaus at 0.5 (exact in float32)
    points = ((0.0, 0.0, 0.0, 0.0, 0.0), (0.5, 0.9, 0.5, 0.1, 0.0),
              (0.5, 0.2, 0.8, 0.4, 0.6), (1.0, 1.0, 1.0, 1.0, 0.9))
    c = [0.5 * (n - 1) for n in vol.shape[::-1]]
    sc = scene_for(shading, points=points, look_at=c, width=39, height=33,
                   position=(c[0] + 60, c[1] + 40, c[2] + 70), light=(c[0] - 40, c[1] + 50, c[2]))
    out = _both(device, sc, whole_block(vol), (width, table))
    _assert_same(out)
    assert out[width][0][..., 3].max() > 0.3, "the plateaus must show"


@pytest.mark.parametrize("points,n,want", [
    (SPARSE_POINTS, 256, 114),           # opacity 0 up to u = 0.45: entry 115 (0.451) the first
    (((0.0, 0, 0, 0, 0.0), (0.5, 0, 0, 0, 0.0), (0.5, 0, 0, 0, 0.6), (1.0, 0, 0, 0, 0.9)),
     256, 127),                          # a jump at 0.5: entry 128 (0.502) the first
    (((0.0, 0, 0, 0, 0.1), (1.0, 0, 0, 0, 0.9)), 64, -1),    # opaque from the start
    (((0.0, 0, 0, 0, 0.0), (1.0, 0, 0, 0, 0.9)), 64, 0),     # opaque from entry 1: x < 0, none
    (((0.0, 0, 0, 0, 0.0), (0.2, 0, 0, 0, 0.0), (1.0, 0, 0, 0, 0.9)), 11, 2),   # entry 3 (0.3)
], ids=["sparse", "jump", "opaque", "ramp", "coarse"])
def test_table_transparent_start(points, n, want):
    """kernels.table_clear: m - 1 for the first entry m of opacity above 0
    (a lookup at x < m - 1 reads two transparent entries), -1 where there is
    nothing to skip; for the view table's opacities and the light table's
    depths alike (both 0 exactly where the opacity is)."""
    from miniapp.device_block import tf_table
    from miniapp.kernels import table_clear, tf_struct
    assert table_clear(tf_table(points, n)) == want
    assert table_clear(tf_table(points, n, 0.5)) == want
    assert tf_struct(n, (0.0, 1.0), tf_table(points, n))["table_clear"] == want
    assert tf_struct(len(points), (0.0, 1.0))["table_clear"] == -1.0


@pytest.mark.parametrize("width", ["lanes", "lanes4"])
@pytest.mark.parametrize("shading", ["none", "shadow", "phong"])
def test_lanes_loads_by_value_equal_one_ray(device, monkeypatch, width, shading):
    """render_lanes built with PAIRS=0 (each cell corner by its own load and
    insert, as before cells_pair and cells_row_ends; the A/B build of
    docs/performance.md 2 and the path of a compiler other than clang): the
    one-ray kernel's bits, as the default build's."""
    import miniapp.render as render
    monkeypatch.setattr(render, "lanes_defines", lambda w: {**lanes_defines(w), "PAIRS": 0})
    vol = blob_volume((34, 30, 36), seed=7)
    c = [0.5 * (n - 1) for n in vol.shape[::-1]]
    sc = scene_for(shading, look_at=c, width=39, height=33,
                   position=(c[0] + 60, c[1] + 40, c[2] + 70), light=(c[0] - 40, c[1] + 50, c[2]),
                   resolution=(10, 10, 10))
    out = _both(device, sc, whole_block(vol), (width, 0))
    _assert_same(out)
    assert out[width][0][..., 3].max() > 0.3


@pytest.mark.parametrize("kind", [k for k in KINDS if k[0].startswith("lanes")],
                         ids=[i for k, i in zip(KINDS, KIND_IDS) if k[0].startswith("lanes")])
def test_lanes_in_one_shadow_cell_equal_one_ray(device, kind):
    """A 4 x 4 x 4 shadow grid: a work item's rays mostly sample one grid
    cell at a time, where shadow_lookup_lanes reads its corners once for all
    lanes (and elsewhere lane by lane); the one-ray kernel's bits."""
    vol = blob_volume((34, 30, 36), seed=5)
    c = [0.5 * (n - 1) for n in vol.shape[::-1]]
    sc = scene_for("shadow", look_at=c, width=45, height=31,
                   position=(c[0] + 60, c[1] + 40, c[2] + 70), light=(c[0] - 40, c[1] + 50, c[2]),
                   resolution=(4, 4, 4))
    _assert_same(_both(device, sc, whole_block(vol), kind))


@pytest.mark.parametrize("kind,shading", MODES)
def test_lanes_equal_one_ray_cut_to_the_occupied_box(device, kind, shading):
    """Rays cut to the occupied box (cl/common.h occupied_run), which lies
    inside the volume on every axis: each kernel cuts its own rays (the
    lanes lane by lane), and all give the one-ray kernel's bits."""
    from test_render import _ball_volume
    vol = _ball_volume()
    sc = scene_for(shading, points=SPARSE_POINTS, look_at=(22.0, 18.0, 24.0),
                   position=(70.0, 62.0, 81.0), width=41, height=35, fov=40.0,
                   resolution=(11, 9, 10))
    _assert_same(_both(device, sc, whole_block(vol), kind))


@pytest.mark.parametrize("kind", KINDS, ids=KIND_IDS)
def test_lanes_terminate_early_and_eye_inside(device, kind):
    """Opaque data and termination at 0.05: lanes stop at different
    samples; then the eye inside the volume (every ray starts at k = 0)."""
    vol = blob_volume((20, 18, 22), seed=3)
    dense = ((0.0, 0.2, 0.3, 0.4, 0.6), (1.0, 1.0, 0.9, 0.8, 1.0))
    for position in ((52.0, 35.0, 60.0), (10.0, 9.0, 11.0)):
        sc = scene_for("none", points=dense, position=position, width=37, height=30)
        sc = dataclasses.replace(sc, render=dataclasses.replace(sc.render, termination=0.05))
        _assert_same(_both(device, sc, whole_block(vol), kind))


@pytest.mark.parametrize("kind,shading", [m for m in MODES if m.values[1] != "none"])
def test_lanes_nan_inf_data_and_hidden_grid_vertices(device, kind, shading):
    """NaN voxels (transparent), +-Inf voxels (the range's ends), and a
    shadow grid with NaN at the vertices skip_hidden leaves: an inactive
    lane's NaN must never reach an active lane's colour; with phong, the
    NaN and Inf gradients they make (gradient_at's corner-by-corner rule)
    and a third light inside the volume."""
    vol = blob_volume((24, 22, 26), seed=5).astype(np.float32)
    rng = np.random.default_rng(11)
    idx = rng.integers(0, vol.size, 60)
    vol.flat[idx[:30]] = np.nan
    vol.flat[idx[30:45]] = np.inf
    vol.flat[idx[45:]] = -np.inf
    c = [0.5 * (n - 1) for n in vol.shape[::-1]]
    lights = [dict(position=(c[0] - 40, c[1] + 50, c[2]), intensity=0.7),
              dict(direction=(0.3, -1.0, 0.2), intensity=0.4)]
    if shading == "phong":
        lights.append(dict(position=tuple(c), intensity=0.3))
    sc = scene_for(shading, points=SPARSE_POINTS, look_at=c, width=41, height=34,
                   position=(c[0] + 50, c[1] + 35, c[2] + 60), lights=lights,
                   resolution=(9, 9, 9))
    out = _both(device, sc, whole_block(vol), kind, shadow={"skip_hidden": True})
    _assert_same(out)
    assert np.isfinite(out[kind[0]][0]).all()


@pytest.mark.parametrize("kind,shading", MODES)
def test_lanes_on_blocks_with_rays_in_block_planes(device, kind, shading):
    """2 x 2 x 2 blocks, the camera on the line through the middle planes:
    the central rays lie in block planes (d == 0 on two axes), where
    ownership decides which block takes a sample on a face."""
    vol = blob_volume((21, 19, 23), seed=2)
    n = vol.shape[::-1]
    mid = [0.5 * (k - 1) for k in n]
    # An odd width and height: pixel column 18 and row 18 have xn = yn = 0
    # exactly, so their rays have d.x == 0 or d.y == 0 and run in the
    # planes x = mid[0], y = mid[1], which are the blocks' faces.
    sc = scene_for(shading, position=(mid[0], mid[1], mid[2] + 60.0), look_at=mid,
                   width=37, height=37, resolution=(6, 6, 6))
    dec, blocks = blocks_of(vol, (2, 2, 2))
    assert mid[0] in {float(b.lo[0]) for b in blocks} - {0.0}     # an inner face
    assert mid[1] in {float(b.lo[1]) for b in blocks} - {0.0}
    seen = 0
    for b in blocks:
        out = _both(device, sc, b, kind)
        if out["ray"][0].size and out["ray"][1]:
            _assert_same(out)
            seen += 1
    assert seen == 8


@pytest.mark.parametrize("kernel,table,bound", [("lanes", 1024, 1e-4), ("lanes", 0, 2e-6),
                                                ("spans", 1024, 1e-4), ("spans", 0, 2e-6)])
def test_lanes_image_matches_the_model(device, kernel, table, bound):
    """The lanes and the spans on one block: within the 1024-entry table's
    error of the float64 model, and without the table within the exact
    path's."""
    vol = blob_volume((20, 18, 22), seed=3)
    sc = _variant(scene_for("none", points=POINTS, width=39), kernel, table=table)
    r = OneBlock(device, sc, whole_block(vol), (0.0, 1.0))
    assert r.renderer.kernel_name == "render_" + kernel
    (x, y, w, h), part = r.render()
    img = np.zeros((sc.camera.height, sc.camera.width, 4), np.float32)
    img[y:y + h, x:x + w] = part
    want = ref.render(dataclasses.replace(sc, transfer_function=dataclasses.replace(
        sc.transfer_function, table=0)), vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    assert want[..., 3].max() > 0.3
    assert np.abs(img - want).max() <= bound


@pytest.mark.parametrize("points", [
    ((0.2, 0.3, 0.6, 0.9, 0.4),),                                    # one point: constant
    ((0.25, 0.0, 0.2, 0.4, 0.0), (0.8, 1.0, 0.6, 0.2, 0.7)),          # ends held beyond
    ((0.0, 0.0, 0.0, 0.0, 0.0), (0.4, 0.9, 0.5, 0.1, 0.0), (0.4, 0.2, 0.8, 0.4, 0.6),
     (0.55, 0.3, 0.3, 0.9, 0.6), (0.55, 1.0, 0.1, 0.1, 0.2), (0.7, 0.5, 0.5, 0.5, 1.0),
     (1.0, 1.0, 1.0, 1.0, 1.0)),                                      # steps, and a' = 1
], ids=["one-point", "two-points", "seven-with-steps"])
def test_spans_exact_function_of_any_point_count(device, points):
    """render_spans unrolls the exact function's points at build time
    (TF_POINTS): one point, two with the ends held below the first and
    above the last, seven with repeated u (the later point applies) and an
    opacity of 1 (infinite depth): the one-ray image to the bit."""
    vol = blob_volume((20, 18, 22), seed=4)
    sc = scene_for("none", points=points, width=37, height=31)
    out = _both(device, sc, whole_block(vol), ("spans", 0), skip_empty=False)
    _assert_same(out, same_samples=True)
    assert out["spans"][0][..., 3].max() > 0.1


@pytest.mark.parametrize("method", ["march", "sweep"])
@pytest.mark.parametrize("table", [0, 256], ids=["exact", "table"])
def test_light_marches_in_spans_equal_one_sample_at_a_time(device, method, table):
    """cl/common.h ray_depth built with SPAN_DEPTH (kernels.span_defines, a
    CPU device's build) against the one-sample loop: the local shadow grids
    of a point and a directional light to the bit (march, and the sweep's
    direct marches near the light), on data with NaN and Inf voxels and
    empty space to skip, with termination at 0.05 (rays stopping inside a
    span); and the exact mode's render, whose every visible sample marches."""
    from miniapp.kernels import SPAN_DEPTH, scene_defines
    from miniapp.shadow.local import LOCAL_METHODS
    vol = blob_volume((22, 20, 24), seed=9).astype(np.float32)
    idx = np.random.default_rng(3).integers(0, vol.size, 40)
    vol.flat[idx[:20]] = np.nan
    vol.flat[idx[20:30]] = np.inf
    vol.flat[idx[30:]] = -np.inf
    c = [0.5 * (n - 1) for n in vol.shape[::-1]]
    sc = scene_for("shadow", points=SPARSE_POINTS, look_at=c, width=23, height=21,
                   position=(c[0] + 50, c[1] + 35, c[2] + 60),
                   lights=[dict(position=(c[0] - 30, c[1] + 40, c[2] + 3), intensity=0.7),
                           dict(direction=(0.3, -1.0, 0.2), intensity=0.4)],
                   resolution=(11, 10, 12))
    sc = _variant(sc, "auto", table=table, termination=0.05)
    sc = dataclasses.replace(sc, shadow=dataclasses.replace(sc.shadow, method=method))
    spans = {"SPAN_DEPTH": SPAN_DEPTH, **({} if table else {"TF_POINTS": len(SPARSE_POINTS)})}
    r = OneBlock(device, sc, whole_block(vol), (0.0, 1.0))
    grids = {}
    for name, extra in (("one", {}), ("spans", spans)):
        r.shadow.local = LOCAL_METHODS[method](device, r.db, r.shadow.lights,
                                               {**scene_defines(sc), **extra}, sc.shadow)
        r.shadow_local()
        grids[name] = r.read_shadows()
    a, b = grids["one"], grids["spans"]
    assert np.array_equal(a.view(np.uint32), b.view(np.uint32)), \
        f"{np.count_nonzero(a != b)} vertices differ, largest {np.nanmax(np.abs(a - b)):.3g}"
    assert np.isfinite(a).all() and abs(a.max() - 1.0) < 1e-6 and (a < 0.05).any()   # some stopped
    if method == "sweep":
        return
    ex = _variant(dataclasses.replace(sc, render=dataclasses.replace(sc.render, shading="exact")),
                  "ray", table=table, termination=0.05)
    r = OneBlock(device, ex, whole_block(vol), (0.0, 1.0))
    rr = r.renderer
    images = {}
    for name, extra in (("one", {}), ("spans", spans)):
        rr.kernel = device.kernel("render.cl", "render",
                                  {"SHADING": 2, **scene_defines(ex), **extra})
        images[name] = rr.render()[1]
    a, b = images["one"], images["spans"]
    assert np.array_equal(a.view(np.uint32), b.view(np.uint32))
    assert a[..., 3].max() > 0.2


SWEEP_LIGHTS = {
    # inside the volume, between grid planes: the sweep goes outward from it
    "inside": [dict(position=(9.3, 7.9, 12.2), intensity=1.0)],
    # on grid vertex planes on all three axes and on the blocks' inner faces
    # (x = 10.5, y = 9.5 are both; z between planes): in-plane rays, face
    # vertices whose rays lie in the light's planes, light on a block face
    "on_planes": [dict(position=(10.5, 9.5, 12.2), intensity=1.0)],
    # on the volume's lower x face, and far beyond a corner
    "on_face_and_corner": [dict(position=(0.0, 6.3, 9.1), intensity=0.6),
                           dict(position=(-60.0, 75.0, -40.0), intensity=0.4)],
    # directional along an axis (two zero components) and oblique
    "directional": [dict(direction=(0.0, -1.0, 0.0), intensity=0.5),
                    dict(direction=(0.3, -1.0, 0.2), intensity=0.5)],
}


@pytest.mark.parametrize("blocks", [(1, 1, 1), (2, 2, 1)], ids=["one", "2x2x1"])
@pytest.mark.parametrize("lights", sorted(SWEEP_LIGHTS))
def test_sweep_lanes_equal_sweep_level(device, lights, blocks):
    """cl/shadow_sweep.cl sweep_lanes (a CPU device's sweep: 16 vertices per
    work item, the common case set up in vectorised loops, the others by
    sweep_setup alone, the segments side by side) against sweep_level (one
    vertex per work item, one sample at a time): every block's local grid to
    the bit, for lights inside the volume, on grid planes and block faces,
    on the volume's face, beyond a corner, and directional along an axis, on
    data with NaN and Inf voxels and empty space."""
    from miniapp.kernels import scene_defines
    from miniapp.shadow.local import LOCAL_METHODS
    vol = blob_volume((22, 20, 24), seed=9).astype(np.float32)
    idx = np.random.default_rng(5).integers(0, vol.size, 30)
    vol.flat[idx[:15]] = np.nan
    vol.flat[idx[15:]] = np.inf
    c = [0.5 * (n - 1) for n in vol.shape[::-1]]
    sc = scene_for("shadow", points=SPARSE_POINTS, look_at=c, width=9, height=9,
                   position=(c[0] + 50, c[1] + 35, c[2] + 60), lights=SWEEP_LIGHTS[lights],
                   resolution=(11, 10, 12))
    sc = dataclasses.replace(sc, shadow=dataclasses.replace(sc.shadow, method="sweep"))
    _, bl = blocks_of(vol, blocks)
    kernels = set()
    for b in bl:
        r = OneBlock(device, sc, b, (0.0, 1.0))
        grids = {}
        for name, defines in (("level", scene_defines(sc)), ("lanes", scene_defines(sc, device.device))):
            r.shadow.local = LOCAL_METHODS["sweep"](device, r.db, r.shadow.lights, defines,
                                                   sc.shadow)
            kernels.add(r.shadow.local.kernel.function_name)
            r.shadow_local()
            grids[name] = r.read_shadows()
        a, z = grids["level"], grids["lanes"]
        assert np.array_equal(a.view(np.uint32), z.view(np.uint32)), \
            f"{np.count_nonzero(a != z)} vertices differ, largest {np.nanmax(np.abs(a - z)):.3g}"
        assert np.isfinite(a).all() and (a < 0.9).any()
    assert kernels == {"sweep_level", "sweep_lanes"}


def test_render_kernel_choice_and_span_defines():
    """render.kernel resolved (render/__init__.py render_kernel) for a CPU
    and a GPU device type: auto takes the lanes on a CPU for none, shadow
    and phong and one ray otherwise (exact; a GPU); a block of 2^31 held
    vertices or more (past the spans' 32-bit cell indices) keeps the lanes
    (64-bit cell offsets), and is refused when spans are asked for by name; the light marches' span
    defines are a CPU's only, TF_POINTS without the table."""
    import types
    import pyopencl as cl
    from miniapp.errors import DeviceError
    from miniapp.kernels import SPAN_DEPTH, span_defines
    from miniapp.render import render_kernel
    cpu = types.SimpleNamespace(type=cl.device_type.CPU)
    gpu = types.SimpleNamespace(type=cl.device_type.GPU)
    big = 1 << 31
    for shading in ("none", "shadow", "exact", "phong"):
        sc = _variant(scene_for(shading), "auto", table=0)
        want = "ray" if shading == "exact" else "lanes"
        assert render_kernel(sc, cpu, 1000) == want, shading
        assert render_kernel(sc, gpu, 1000) == "ray"
        assert render_kernel(sc, cpu, big) == want
    sc = _variant(scene_for("none"), "spans", table=0)
    assert render_kernel(sc, gpu, 1000) == "spans"          # asked for by name
    with pytest.raises(DeviceError, match="2\\^31"):
        render_kernel(sc, cpu, big)
    exact_tf = scene_for("none")
    assert span_defines(exact_tf, cpu) == {"SPAN_DEPTH": SPAN_DEPTH, "TF_POINTS": len(POINTS)}
    assert span_defines(_variant(exact_tf, "auto", table=256), cpu) == {"SPAN_DEPTH": SPAN_DEPTH}
    assert span_defines(exact_tf, gpu) == {}


@pytest.mark.parametrize("lights", ["point", "directional"])
def test_sweep_skips_segments_outside_the_occupied_box(device, lights):
    """The sweep takes no sample of a segment outside the occupied box
    (cl/shadow_sweep.cl segment_clear), which here lies inside the volume on
    every axis: sweep_level's and sweep_lanes' grids are the bits of the
    sweep with skip_empty off, which samples every segment."""
    from miniapp.device_block import OCC_BOX
    from miniapp.kernels import scene_defines
    from miniapp.shadow.local import LOCAL_METHODS
    from test_render import _ball_volume
    vol = _ball_volume()
    light = ([dict(position=(-20.0, 60.0, 10.0))] if lights == "point"
             else [dict(direction=(0.5, -1.0, 0.3))])
    sc = scene_for("shadow", points=SPARSE_POINTS, look_at=(22.0, 18.0, 24.0), width=9, height=9,
                   position=(70.0, 62.0, 81.0), lights=light, resolution=(11, 9, 10))
    sc = dataclasses.replace(sc, shadow=dataclasses.replace(sc.shadow, method="sweep"))
    grids = {}
    for skip in (True, False):
        r = OneBlock(device, sc, whole_block(vol), (0.0, 1.0), skip_empty=skip)
        assert bool(int(r.db.mdim["w"]) & OCC_BOX) == skip
        for name, defines in (("level", scene_defines(sc)), ("lanes", scene_defines(sc, device.device))):
            r.shadow.local = LOCAL_METHODS["sweep"](device, r.db, r.shadow.lights, defines,
                                                   sc.shadow)
            r.shadow_local()
            grids[name, skip] = r.read_shadows()
    want = grids["level", False]
    assert (want < 0.9).any() and (want == 1.0).any()
    for key, g in grids.items():
        assert np.array_equal(g.view(np.uint32), want.view(np.uint32)), (key, np.abs(g - want).max())
