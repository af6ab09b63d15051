"""The kernels against the float64 reference (tests/reference.py, written from
MODEL.md) and against closed forms, on one rank."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import reference as ref
from blocks import OneBlock, whole_block

POINTS = ((0.0, 0.0, 0.0, 0.0, 0.0),
          (0.3, 0.9, 0.5, 0.1, 0.05),
          (0.6, 0.2, 0.8, 0.4, 0.35),
          (1.0, 1.0, 1.0, 1.0, 0.8))


def blob_volume(n=(20, 18, 22), seed=3):
    """A smooth field of a few Gaussian blobs, numpy shape (nz, ny, nx)."""
    rng = np.random.default_rng(seed)
    z, y, x = np.meshgrid(*(np.arange(k, dtype=np.float64) for k in n[::-1]), indexing="ij")
    v = np.zeros_like(x)
    for _ in range(5):
        c = rng.uniform(0.2, 0.8, 3) * np.asarray(n)
        r = rng.uniform(2.0, 5.0)
        v += np.exp(-((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) / (2 * r * r))
    return v / v.max()


def kernel_render(device, scene, vol, origin=(0.0, 0.0, 0.0), spacing=(1.0, 1.0, 1.0)):
    """One-rank image from the OpenCL kernels (shadow volume first if asked)."""
    b = whole_block(vol, origin, spacing)
    rng = scene.transfer_function.range or ref.finite_range(vol)
    r = OneBlock(device, scene, b, rng)
    if scene.render.shading == "shadow":
        r.shadow_local()
    (x, y, w, h), part = r.render()
    img = np.zeros((scene.camera.height, scene.camera.width, 4), dtype=np.float32)
    img[y:y + h, x:x + w] = part
    return img, r


def scene_for(shading, **kw):
    args = dict(points=POINTS, position=(52.0, 35.0, 60.0), look_at=(9.5, 8.5, 10.5),
                width=40, height=36, fov=32.0, shading=shading, step=0.5,
                light=(-15.0, 40.0, 5.0), light_step=0.7, resolution=(12, 12, 12),
                origin=(0.0, 0.0, 0.0), spacing=(1.0, 1.0, 1.0))
    args.update(kw)
    return ref.make_scene(**args)


# Tolerances: float32 kernels against the float64 model (measured: PSNR about
# 143 dB, largest difference 1.3e-6).  A sample within float rounding of the
# volume's bounds could be taken by one and not the other; these scenes have
# none, so the bounds are tight: a wrong sample, weight or shading term fails.
PSNR_MIN = 100.0
MAX_ABS = 2e-5


# the library's calls stop the vectoriser: clang warns of it in the build log
@pytest.mark.filterwarnings("ignore::pyopencl.CompilerWarning")
@pytest.mark.parametrize("kernel", ["ray", "auto"])
@pytest.mark.parametrize("shading", ["none", "exact", "shadow", "phong"])
def test_library_math_build_matches_reference(device, monkeypatch, shading, kernel):
    """Every kernel built with LIBRARY_MATH=1: OpenCL's own exp, expm1 and
    log1p, as on a GPU, where cl/common.h's exp_neg and expm1_neg are the
    library's exp and expm1 (the one-ray kernel is a GPU's; auto is the
    lanes here).  The float64 model's image, as the default build's."""
    build = device.kernel
    monkeypatch.setattr(device, "kernel", lambda source, name, defines=None:
                        build(source, name, {**(defines or {}), "LIBRARY_MATH": 1}))
    vol = blob_volume()
    sc = scene_for(shading)
    sc = dataclasses.replace(sc, render=dataclasses.replace(sc.render, kernel=kernel))
    img, r = kernel_render(device, sc, vol)
    assert any(("LIBRARY_MATH", 1) in opts and src == "render.cl"
               for src, opts, _ in device._programs)      # the library's build rendered
    want = ref.render(sc, vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    m = ref.metrics(img, want)
    assert want[..., 3].max() > 0.3, "the scene must show something"
    assert m["psnr"] >= PSNR_MIN, m
    assert np.abs(img - want).max() <= MAX_ABS, m


@pytest.mark.parametrize("shading", ["none", "exact", "shadow", "phong"])
def test_modes_match_reference(device, shading):
    vol = blob_volume()
    sc = scene_for(shading)
    img, _ = kernel_render(device, sc, vol)
    want = ref.render(sc, vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    m = ref.metrics(img, want)
    assert want[..., 3].max() > 0.3, "the scene must show something"
    assert m["psnr"] >= PSNR_MIN, m
    assert np.abs(img - want).max() <= MAX_ABS, m
    assert np.isfinite(img).all()


@pytest.mark.parametrize("kernel", ["ray", "auto"])
def test_phong_with_the_camera_inside_the_volume(device, kernel):
    """Each view ray's first sample lies on the camera itself, where MODEL.md
    5's v ("to the camera") has no direction; v is -d there, its limit along
    the ray, as at every other sample (docs/model.md).  Before the model
    said so, it took v = 0 there (h = l): 73 dB, 2.2e-3 off."""
    vol = blob_volume()
    sc = scene_for("phong", position=(9.3, 8.1, 10.2), look_at=(0.0, 0.0, 0.0), fov=80.0)
    sc = dataclasses.replace(sc, render=dataclasses.replace(sc.render, kernel=kernel))
    img, _ = kernel_render(device, sc, vol)
    want = ref.render(sc, vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    assert want[..., 3].max() > 0.3
    assert ref.metrics(img, want)["psnr"] >= PSNR_MIN
    assert np.abs(img - want).max() <= MAX_ABS


@pytest.mark.parametrize("kernel", ["ray", "auto"])
@pytest.mark.parametrize("shininess", [0.0, 1.0, 7.0, 20.0, 128.0, 129.0, 12.5])
def test_phong_specular_power_matches_reference(device, kernel, shininess):
    """phong.shininess an integer of at most 128: the specular power by
    repeated squaring (kernels.phong_defines, built with SPECULAR_POWER);
    above 128 or not an integer: by exp and log.  Each the float64 model's
    image, with a strong specular term so that the power shows."""
    from miniapp.kernels import phong_defines
    vol = blob_volume()
    sc = scene_for("phong", shininess=shininess, specular=0.9, diffuse=0.3)
    sc = dataclasses.replace(sc, render=dataclasses.replace(sc.render, kernel=kernel))
    img, r = kernel_render(device, sc, vol)
    squaring = float(shininess).is_integer() and shininess <= 128
    assert phong_defines(shininess) == ({"SPECULAR_POWER": int(shininess)} if squaring else {})
    assert (r.renderer.defines.get("SPECULAR_POWER") == int(shininess)) == squaring
    want = ref.render(sc, vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    m = ref.metrics(img, want)
    assert want[..., 3].max() > 0.3, "the scene must show something"
    assert m["psnr"] >= PSNR_MIN, m
    assert np.abs(img - want).max() <= MAX_ABS, m


@pytest.mark.parametrize("shading", ["none", "shadow", "phong"])
def test_modes_match_reference_anisotropic_spacing(device, shading):
    """Non-unit origin and spacing, unit distance defaulting to min(spacing)."""
    vol = blob_volume((16, 20, 14), seed=5)
    o, s = (-3.0, 2.0, 1.0), (1.2, 0.8, 1.5)
    c = [o[a] + 0.5 * (vol.shape[2 - a] - 1) * s[a] for a in range(3)]
    sc = scene_for(shading, look_at=c, position=(c[0] + 40, c[1] + 25, c[2] + 45),
                   origin=o, spacing=s, light=(c[0] - 30, c[1] + 30, c[2]))
    img, _ = kernel_render(device, sc, vol, o, s)
    want = ref.render(sc, vol, o, s)
    m = ref.metrics(img, want)
    assert m["psnr"] >= PSNR_MIN, m
    assert np.abs(img - want).max() <= MAX_ABS, m


def _count_samples(t0, t1, step):
    """Integers k >= 0 with t0 <= k step <= t1 (float64), and whether that is
    robust (no k step within 1e-4 step of a bound)."""
    a, b = max(t0, 0.0) / step, t1 / step
    robust = min(abs(a - round(a)), abs(b - round(b))) > 1e-4
    return max(0, math.floor(b) - math.ceil(a) + 1), robust


def test_homogeneous_cube_head_on_closed_form(device):
    """alpha = 1 - (1 - a')^n, n the samples inside the cube (MODEL.md 2, 3)."""
    n = 11
    vol = np.full((n, n, n), 0.5)
    a, step = 0.3, 0.37
    pts = ((0.0, 1.0, 1.0, 1.0, a), (1.0, 1.0, 1.0, 1.0, a))
    sc = scene_for("none", points=pts, position=(5.0, 5.0, 40.0), look_at=(5.0, 5.0, 0.0),
                   fov=10.0, width=25, height=25, step=step)
    img, _ = kernel_render(device, sc, vol)
    eye, dirs = ref.camera_rays(sc.camera)
    ap = 1.0 - (1.0 - a) ** step
    checked = 0
    for j in range(25):
        for i in range(25):
            d = dirs[j, i]
            lo, hi = np.zeros(3), np.full(3, n - 1.0)
            with np.errstate(divide="ignore"):
                ta, tb = (lo - eye) / d, (hi - eye) / d
            t0, t1 = np.minimum(ta, tb).max(), np.maximum(ta, tb).min()
            if t1 < t0:
                assert img[j, i, 3] == 0.0
                continue
            k, robust = _count_samples(t0, t1, step)
            if not robust:
                continue
            want = 1.0 - (1.0 - ap) ** k
            assert img[j, i, 3] == pytest.approx(want, abs=2e-6), (i, j, k)
            assert img[j, i, :3] == pytest.approx([want] * 3, abs=2e-6)
            checked += 1
    assert checked > 300


def test_light_through_homogeneous_slab_closed_form(device):
    """Shadow-grid vertices behind a slab: T = (1 - a')^m (MODEL.md 4)."""
    nx, ny, nz = 9, 6, 6
    vol = np.full((nz, ny, nx), 0.5)
    a, lstep = 0.2, 0.45
    pts = ((0.0, 1.0, 1.0, 1.0, a), (1.0, 1.0, 1.0, 1.0, a))
    light = np.array([-3.3, 2.2, 2.6])
    res = (9, 6, 6)
    sc = scene_for("shadow", points=pts, light=tuple(light), light_step=lstep, resolution=res)
    _, r = kernel_render(device, sc, vol)
    grid = r.read_shadow()
    ap = 1.0 - (1.0 - a) ** lstep
    checked = 0
    for k in range(res[2]):
        for j in range(res[1]):
            for i in range(res[0]):
                x = np.array([i * (nx - 1) / (res[0] - 1), j * (ny - 1) / (res[1] - 1),
                              k * (nz - 1) / (res[2] - 1)])
                dvec = x - light
                dist = np.linalg.norm(dvec)
                d = dvec / dist
                lo, hi = np.zeros(3), np.array([nx - 1.0, ny - 1.0, nz - 1.0])
                with np.errstate(divide="ignore", invalid="ignore"):
                    ta, tb = (lo - light) / d, (hi - light) / d
                t0 = np.nanmax(np.minimum(ta, tb))
                # Samples inside the box before the vertex: s_k < dist.
                m, robust = _count_samples(t0, dist - 1e-9, lstep)
                if not robust or abs(dist / lstep - round(dist / lstep)) < 1e-4:
                    continue
                assert grid[k, j, i] == pytest.approx((1.0 - ap) ** m, rel=1e-5, abs=1e-7), (i, j, k, m)
                checked += 1
    assert checked > 100


@pytest.mark.parametrize("shading", ["none", "exact", "shadow", "phong"])
def test_transparent_volume_is_all_zero(device, shading):
    vol = blob_volume()
    pts = ((0.0, 1.0, 0.5, 0.2, 0.0), (1.0, 0.3, 0.5, 1.0, 0.0))
    img, _ = kernel_render(device, scene_for(shading, points=pts), vol)
    assert not img.any()


def test_shadow_converges_to_exact(device):
    """Error against exact falls monotonically over shadow resolutions 4..32."""
    vol = blob_volume((24, 24, 24), seed=11)
    pts = ((0.0, 0.0, 0.0, 0.0, 0.0), (0.25, 0.8, 0.8, 0.8, 0.0),
           (0.5, 0.9, 0.7, 0.4, 0.6), (1.0, 1.0, 1.0, 1.0, 0.9))
    base = dict(points=pts, position=(60.0, 40.0, 70.0), look_at=(11.5, 11.5, 11.5),
                light=(11.5, 60.0, 11.5), width=48, height=48)
    exact, _ = kernel_render(device, scene_for("exact", **base), vol)
    errs = []
    for r in (4, 8, 16, 32):
        img, _ = kernel_render(device, scene_for("shadow", resolution=(r, r, r), **base), vol)
        errs.append(ref.metrics(img, exact)["rmse"])
    assert all(b < a for a, b in zip(errs, errs[1:])), errs
    assert errs[-1] < 0.25 * errs[0], errs


SPARSE_POINTS = ((0.0, 0.0, 0.0, 0.0, 0.0), (0.45, 0.9, 0.5, 0.1, 0.0),
                 (0.7, 0.2, 0.8, 0.4, 0.5), (1.0, 1.0, 1.0, 1.0, 0.9))


@pytest.mark.parametrize("shading", ["none", "exact", "shadow", "phong"])
def test_empty_space_skipping_changes_nothing(device, shading):
    """Macrocells where the transfer function is transparent are jumped over
    (no work for transparent space): the image is bit-identical to the plain
    march, and matches the reference."""
    vol = blob_volume((34, 30, 36), seed=7)
    c = [0.5 * (n - 1) for n in vol.shape[::-1]]
    sc = scene_for(shading, points=SPARSE_POINTS, look_at=c,
                   position=(c[0] + 60, c[1] + 40, c[2] + 70), light=(c[0] - 40, c[1] + 50, c[2]),
                   resolution=(10, 10, 10))
    b = whole_block(vol)
    images = []
    for skip in (True, False):
        r = OneBlock(device, sc, b, (0.0, 1.0), skip_empty=skip)
        if skip:
            assert r.empty_fraction > 0.3, "the scene must have empty macrocells to skip"
        if shading == "shadow":
            r.shadow_local()
        images.append(r.render()[1])
    np.testing.assert_array_equal(images[0], images[1])
    img, _ = kernel_render(device, sc, vol)
    want = ref.render(sc, vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    assert want[..., 3].max() > 0.3
    assert np.abs(img - want).max() <= MAX_ABS


# Opacity 0 up to u = 0.5; with a table of 16 entries the last transparent
# entry is at 7/15, so values in (7/15, 0.5) have a little opacity there.
BAND_POINTS = ((0.0, 0.9, 0.5, 0.1, 0.0), (0.5, 0.9, 0.5, 0.1, 0.0), (1.0, 0.2, 0.8, 0.4, 0.8))


def _skip_on_and_off(device, sc, vol, rng):
    """The images with render.skip_empty on and off, and the first's block."""
    images = []
    for skip in (True, False):
        r = OneBlock(device, sc, whole_block(vol), rng, skip_empty=skip)
        if skip:
            db = r.db
        if sc.render.shading == "shadow":
            r.shadow.compute(_NullTimer())
        images.append(r.render()[1])
    return db, images


@pytest.mark.parametrize("shading,skip_hidden", [("none", False), ("shadow", False), ("shadow", True)])
def test_empty_space_skipping_with_the_table_changes_nothing(device, shading, skip_hidden):
    """With transfer_function.table, skipping (and shadow.skip_hidden) asks
    whether the table is transparent, not the exact function: values just
    below the function's transparent start, between the table's last
    transparent entry and the next, have opacity through the table's
    interpolation.  Skipped or not, the image is the same to the bit, and it
    shows them; the macrocells below the band are still skipped."""
    vol = blob_volume((34, 30, 36), seed=7) * 0.49
    c = [0.5 * (n - 1) for n in vol.shape[::-1]]
    sc = scene_for(shading, points=BAND_POINTS, look_at=c, position=(c[0] + 60, c[1] + 40, c[2] + 70),
                   light=(c[0] - 40, c[1] + 50, c[2]), resolution=(10, 10, 10))
    sc = dataclasses.replace(
        sc, transfer_function=dataclasses.replace(sc.transfer_function, table=16),
        shadow=dataclasses.replace(sc.shadow, skip_hidden=skip_hidden))
    db, (skipped, plain) = _skip_on_and_off(device, sc, vol, (0.0, 1.0))
    assert not db.transparent and db.empty_fraction > 0.3
    assert plain[..., 3].max() > 1e-3, "the band must show through the table"
    np.testing.assert_array_equal(skipped, plain)
    exact = OneBlock(device, dataclasses.replace(sc, transfer_function=dataclasses.replace(
        sc.transfer_function, table=None)), whole_block(vol), (0.0, 1.0))
    assert exact.db.transparent             # the exact function has no opacity there


@pytest.mark.parametrize("shading", ["none", "shadow"])
def test_empty_space_skipping_at_a_jump_within_float32_rounding(device, shading):
    """Values on a jump of the opacity (from 0 to 0.5 at u = 7/255, the
    range [0, 255]), at 7: the kernels' float32 u, 7/255 rounded, is the
    jump's float32 point, so they take the opacity after it (MODEL.md 2: the
    later point applies), though the float64 u lies below that point
    (f32(7/255) > 7/255).  Skipping must not call those macrocells
    transparent: on and off, the same image to the bit, and it shows them;
    the half of the volume at 3 is still skipped."""
    jump = ((0.0, 0.9, 0.5, 0.1, 0.0), (7 / 255, 0.9, 0.5, 0.1, 0.0),
            (7 / 255, 0.2, 0.8, 0.4, 0.5), (1.0, 0.2, 0.8, 0.4, 0.5))
    assert float(np.float32(7 / 255)) > 7 / 255
    vol = np.full((20, 18, 22), 3.0, np.float32)
    vol[:, :, 9:] = 7.0
    sc = scene_for(shading, points=jump, range=(0.0, 255.0), look_at=(10.5, 8.5, 9.5),
                   position=(60.0, 40.0, 55.0), resolution=(8, 8, 8))
    db, (skipped, plain) = _skip_on_and_off(device, sc, vol, (0.0, 255.0))
    assert not db.transparent and db.empty_fraction > 0.2
    assert plain[..., 3].max() > 0.3
    np.testing.assert_array_equal(skipped, plain)


def _ball_volume(n=(40, 36, 44), c=(22.0, 18.0, 24.0), r=3.0):
    """numpy (nz, ny, nx): one Gaussian ball, small enough that the
    macrocells it makes occupied lie inside the volume's on every axis."""
    z, y, x = np.meshgrid(*(np.arange(k, dtype=np.float64) for k in n[::-1]), indexing="ij")
    return np.exp(-((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) / (2 * r * r))


def test_occupied_box_bounds_the_occupied_macrocells():
    """device_block.occupied_box: every occupied macrocell lies inside it,
    and each of its six faces holds one (it is the bounding box); none
    occupied gives an empty box (first > last on every axis)."""
    from miniapp.device_block import occupied_box
    rng = np.random.default_rng(4)
    for _ in range(20):
        occ = (rng.random((5, 7, 6)) < 0.08).astype(np.uint8)
        occ[tuple(rng.integers(0, k) for k in occ.shape)] = 1
        b = occupied_box(occ)
        first, last = b[:3], b[3:]
        zz, yy, xx = np.nonzero(occ)
        pts = np.stack([xx, yy, zz], axis=1)
        assert (pts >= first).all() and (pts <= last).all()
        for a in range(3):
            assert (pts[:, a] == first[a]).any() and (pts[:, a] == last[a]).any()
    empty = occupied_box(np.zeros((3, 4, 5), np.uint8))
    assert (empty[:3] > empty[3:]).all()


@pytest.mark.parametrize("shading", ["none", "exact", "shadow", "phong"])
def test_occupied_box_cut_changes_nothing(device, shading):
    """View and light rays are cut to the occupied box (cl/common.h
    occupied_run), which here is well inside the volume on every axis,
    most rays missing it or grazing its faces: the image and the shadow grid
    are bit-identical to the plain march's, and the image matches the
    reference."""
    from miniapp.device_block import OCC_BOX, occupancy, occupied_box, opacity_points
    vol = _ball_volume()
    c = [0.5 * (n - 1) for n in vol.shape[::-1]]
    sc = scene_for(shading, points=SPARSE_POINTS, look_at=(22.0, 18.0, 24.0),
                   position=(c[0] + 50, c[1] + 45, c[2] + 60), light=(c[0] - 40, c[1] + 50, c[2]),
                   resolution=(11, 9, 10), width=48, height=40, fov=40.0)
    box = occupied_box(occupancy(vol, opacity_points(SPARSE_POINTS), (0.0, 1.0)))
    mdim = np.array([-(-(n - 1) // 8) for n in vol.shape[::-1]])
    assert (box[:3] > 0).all() and (box[3:] < mdim - 1).all(), box
    out = []
    for skip in (True, False):
        r = OneBlock(device, sc, whole_block(vol), (0.0, 1.0), skip_empty=skip)
        if skip:
            assert int(r.db.mdim["w"]) & OCC_BOX, "the rays must be cut to the box"
        if shading == "shadow":
            r.shadow_local()
        out.append((r.render()[1], r.read_shadow() if shading == "shadow" else None))
    np.testing.assert_array_equal(out[0][0], out[1][0])
    if shading == "shadow":
        np.testing.assert_array_equal(out[0][1], out[1][1])
    img, _ = kernel_render(device, sc, vol)
    want = ref.render(sc, vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    assert want[..., 3].max() > 0.3
    assert np.abs(img - want).max() <= MAX_ABS


# ---------------------------------------------------------------------------
# Several lights, directional lights (MODEL.md 4, 5, 6)

LIGHTS = [dict(position=(-15.0, 40.0, 5.0), intensity=0.6, step=0.7),
          dict(direction=(0.4, -1.0, -0.3), intensity=0.5, step=0.6),
          dict(position=(30.0, 5.0, 35.0), intensity=0.3)]


@pytest.mark.parametrize("shading", ["exact", "shadow", "phong"])
def test_several_lights_match_reference(device, shading):
    """S = sum_l intensity_l T_l (exact, shadow) and the Blinn-Phong sum over
    the lights (phong), two point lights and a directional one, against the
    float64 model."""
    vol = blob_volume()
    sc = scene_for(shading, lights=LIGHTS)
    assert len(sc.lights) == 3 and sc.lights[1].directional
    img, r = kernel_render(device, sc, vol)
    want = ref.render(sc, vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    m = ref.metrics(img, want)
    assert want[..., 3].max() > 0.3
    assert m["psnr"] >= PSNR_MIN, m
    assert np.abs(img - want).max() <= MAX_ABS, m
    # and not what one light alone gives: every light counts
    one = ref.render(scene_for(shading, lights=LIGHTS[:1]), vol, (0, 0, 0), (1, 1, 1))
    assert np.abs(one - want).max() > 100 * MAX_ABS
    if shading == "shadow":
        grids = r.read_shadows()
        assert grids.shape == (3, 12, 12, 12)
        field = ref.Field(vol)
        for light, grid in zip(sc.lights, grids):
            V = ref.grid_vertices(sc.shadow.resolution, field.lo, field.hi)
            T = ref.light_transmittance(field, sc.transfer_function, light, V)
            assert np.abs(grid - T).max() <= 3e-6


@pytest.mark.parametrize("shading", ["exact", "shadow", "phong"])
def test_two_half_lights_at_one_place_equal_one_light(device, shading):
    """Two lights of intensity 0.5 at one place are one light of intensity 1:
    0.5 T + 0.5 T = T in float arithmetic too, so to the bit."""
    vol = blob_volume()
    one = scene_for(shading, lights=[dict(position=(-15.0, 40.0, 5.0))])
    two = scene_for(shading, lights=[dict(position=(-15.0, 40.0, 5.0), intensity=0.5)] * 2)
    a, _ = kernel_render(device, one, vol)
    b, _ = kernel_render(device, two, vol)
    assert a[..., 3].max() > 0.3
    np.testing.assert_array_equal(a, b)


def test_directional_light_is_the_far_point_light_limit(device):
    """MODEL.md 4: a point light R away along -d from the first corner, R a
    whole number of light steps, tends to the directional light as R grows:
    the mean |T_point - T_dir| over random points falls about tenfold per
    decade of R (float64 model; measured 5.1e-3, 5.6e-4, 6.6e-5, 3.2e-6 for
    R = 2e3 .. 2e6 steps).  The maximum does not: points whose D sits within
    |x_perp|^2 / 2R of a sample keep a whole sample's difference, a set that
    shrinks with R.  The kernels' directional light matches the model."""
    vol = blob_volume()
    d = np.array([0.3, -1.0, 0.2])
    d /= np.linalg.norm(d)
    step = 0.5
    field = ref.Field(vol)
    tf = scene_for("exact").transfer_function
    X = np.random.default_rng(0).uniform(field.lo, field.hi, (2000, 3))
    T_dir = ref.transmittance_directional(field, tf, d, step, X)
    c = ref.first_corner(field, d)
    means = [np.abs(ref.transmittance(field, tf, c - n * step * d, step, X) - T_dir).mean()
             for n in (2e3, 2e4, 2e5, 2e6)]
    assert all(a > 5 * b for a, b in zip(means, means[1:])) and means[-1] < 1e-5, means
    sun = scene_for("exact", lights=[dict(direction=tuple(d), step=step)])
    img, _ = kernel_render(device, sun, vol)
    want = ref.render(sun, vol, (0, 0, 0), (1, 1, 1))
    assert want[..., 3].max() > 0.3
    assert np.abs(img - want).max() <= MAX_ABS


AXES = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]


@pytest.mark.parametrize("method", ["march", "exact"])
@pytest.mark.parametrize("d", AXES, ids=["+x", "-x", "+y", "-y", "+z", "-z"])
def test_light_along_an_axis_keeps_the_face_sample(device, d, method):
    """MODEL.md 4: a light along an axis starts every ray on the volume's
    face, where its s_0 lies: inside the bounds, so it counts.  On a
    constant volume (opaque at the faces) whose origin and spacing are not
    exact in float32, x - D d can round s_0 an ulp off that face (in world
    or in index space), and the sample was lost: T off by up to 0.24 for
    every vertex (the -z face here), 0.14 for a fifth of them (+x)
    (common.h light_ray, kernels.start_corner).  The shadow grid's T at
    every vertex and the exact image, against the float64 model (the
    exact image's light step 0.37, not 0.5: with 0.5 one view sample's D
    is a multiple of the step within float rounding, a tie of
    docs/numerics.md 5)."""
    vol = np.full((22, 20, 24), 0.6)
    origin, spacing = (0.3, -1.7, 2.9), (1.0, 1.25, 0.8)
    field = ref.Field(vol, origin, spacing)
    look = tuple((field.lo + field.hi) / 2)
    sc = scene_for("shadow" if method == "march" else "exact", look_at=look,
                   position=tuple(np.array(look) + (30.0, 22.0, 35.0)),
                   lights=[dict(direction=tuple(map(float, d)), step=0.5 if method == "march" else 0.37)],
                   resolution=(10, 10, 10),
                   origin=origin, spacing=spacing, points=[[0.0, 0.0, 0.0, 0.0, 0.0],
                                                           [1.0, 0.8, 0.6, 0.4, 0.5]])
    img, r = kernel_render(device, sc, vol, origin, spacing)
    if method == "march":
        V = ref.grid_vertices((10, 10, 10), field.lo, field.hi)
        want = ref.light_transmittance(field, sc.transfer_function, sc.lights[0], V)
        got = r.read_shadow()
        assert float(want.min()) < 0.01                 # the face sample's factor shows
        assert float(np.abs(got - want).max()) <= 3e-6
    else:
        want = ref.render(sc, vol, origin, spacing)
        assert want[..., 3].max() > 0.3
        assert float(np.abs(img - want).max()) <= MAX_ABS


def test_transparent_block_does_no_work(device):
    """A block the transfer function makes transparent everywhere (every owned
    value below the first opaque point): with render.skip_empty it renders no
    pixel (an empty rectangle: nothing to send) and its local shadow grid is
    1 without a light march; with skip_empty off the kernels run and give the
    same: a transparent image and T = 1 exactly (MODEL.md 2, 4)."""
    vol = np.full((10, 9, 8), 0.1)
    sc = scene_for("shadow", look_at=(3.5, 4.0, 4.5), position=(30.0, 20.0, 35.0),
                   resolution=(6, 6, 6), points=SPARSE_POINTS)      # opacity 0 up to u = 0.45
    skip = OneBlock(device, sc, whole_block(vol), (0.0, 1.0))
    plain = OneBlock(device, dataclasses.replace(sc, render=dataclasses.replace(
        sc.render, skip_empty=False)), whole_block(vol), (0.0, 1.0), skip_empty=False)
    assert skip.db.transparent and not plain.db.transparent
    rect, img = skip.render()
    assert rect == (0, 0, 0, 0) and img.size == 0
    prect, pimg = plain.render()
    assert prect[2] > 0 and prect[3] > 0 and not pimg.any()
    for r in (skip, plain):
        r.shadow.compute(_NullTimer())
        assert np.array_equal(r.read_shadow(), np.ones((6, 6, 6), np.float32))


class _NullTimer:
    from contextlib import nullcontext

    def phase(self, *a, **k):
        return self.nullcontext()

    def add(self, *a, **k):
        pass


# A label field whose label sits on a jump of the transfer function (MODEL.md
# 2: at a repeated u the later point applies).  (label, range, jump u): 10 in
# [0, 25] at u = 0.4; 41 = smax in [0, 41] at u = 1.
LABEL_JUMPS = [(10.0, (0.0, 25.0), 0.4), (41.0, (0.0, 41.0), 1.0)]


@pytest.mark.parametrize("label,srange,u", LABEL_JUMPS, ids=["inside", "at-smax"])
@pytest.mark.parametrize("shading,kernel", [("none", "ray"), ("none", "lanes"), ("none", "spans"),
                                            ("exact", "ray"), ("shadow", "auto"),
                                            ("phong", "auto")])
def test_a_label_on_a_transfer_function_jump_takes_the_later_point(device, label, srange, u,
                                                                   shading, kernel):
    """u = (s - smin) / (smax - smin) rounded as the division is: the
    kernels' product by a rounded reciprocal put the label's u an ulp below
    the jump's point (10 * f32(1/25) = 0.39999998, 41 * f32(1/41) =
    0.99999994), so the earlier, transparent side applied and the cube
    vanished (in 27 % of the labels s of [0, N], N <= 1000).  Every kernel
    shows it as the float64 model does."""
    points = ((0.0, 0.0, 0.0, 0.0, 0.0), (u, 0.0, 0.0, 0.0, 0.0),
              (u, 1.0, 0.5, 0.1, 0.6), (1.0, 1.0, 0.5, 0.1, 0.6))
    vol = np.zeros((16, 16, 16), np.float32)
    vol[3:13, 3:13, 3:13] = label
    sc = scene_for(shading, points=points, range=srange, position=(40.0, 30.0, 45.0),
                   look_at=(7.5, 7.5, 7.5), width=32, height=32, resolution=(8, 8, 8))
    sc = dataclasses.replace(sc, render=dataclasses.replace(sc.render, kernel=kernel))
    img, _ = kernel_render(device, sc, vol)
    want = ref.render(sc, vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    assert want[..., 3].max() > 0.9, "the model shows the cube"
    m = ref.metrics(img, want)
    assert m["psnr"] >= PSNR_MIN and np.abs(img - want).max() <= MAX_ABS, m


@pytest.mark.parametrize("label,srange,u", LABEL_JUMPS, ids=["inside", "at-smax"])
def test_a_label_on_a_jump_through_the_fma_correction(device, monkeypatch, label, srange, u):
    """The other devices' u (cl/common.h TF_U without TF_U_DIVIDE: the
    product by the reciprocal and Markstein's fma correction), built here on
    the CPU: the label on its jump shows as the float64 model has it."""
    from miniapp.device import Device
    monkeypatch.setattr(Device, "build_options", property(lambda self: []))
    points = ((0.0, 0.0, 0.0, 0.0, 0.0), (u, 0.0, 0.0, 0.0, 0.0),
              (u, 1.0, 0.5, 0.1, 0.6), (1.0, 1.0, 0.5, 0.1, 0.6))
    vol = np.zeros((16, 16, 16), np.float32)
    vol[3:13, 3:13, 3:13] = label
    sc = scene_for("none", points=points, range=srange, position=(40.0, 30.0, 45.0),
                   look_at=(7.5, 7.5, 7.5), width=32, height=32, resolution=(8, 8, 8))
    sc = dataclasses.replace(sc, render=dataclasses.replace(sc.render, kernel="ray"))
    img, _ = kernel_render(device, sc, vol)
    assert any(k[0] == "render.cl" and k[2] == () for k in device._programs)   # no TF_U_DIVIDE
    want = ref.render(sc, vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    assert want[..., 3].max() > 0.9
    m = ref.metrics(img, want)
    assert m["psnr"] >= PSNR_MIN and np.abs(img - want).max() <= MAX_ABS, m


@pytest.mark.parametrize("shading", ["shadow", "exact"])
@pytest.mark.parametrize("light_y", [12.1, 11 * 1.1], ids=["typed", "on-the-face"])
def test_point_light_on_an_upper_face_keeps_its_samples(device, shading, light_y):
    """A point light on the volume's upper y face (spacing 1.1, 12 vertices:
    the face at 11 * 1.1 = 12.100000000000001, and 12.1 typed just inside
    it): float32 put the light an ulp past n - 1 in index space, so its own
    sample s_0 and the rays in the face plane were dropped (the grid's T off
    by 0.32, the image by 0.105).  kernels.light_struct puts it on the face
    in index space; the grid and the image are the float64 model's."""
    sp = (1.0, 1.1, 1.0)
    vol = np.full((12, 12, 12), 0.8)
    pts = ((0.0, 0.0, 0.0, 0.0, 0.0), (1.0, 1.0, 1.0, 1.0, 0.5))
    light = (5.5, light_y, 5.5)
    sc = scene_for(shading, points=pts, position=(30.0, 25.0, 35.0), look_at=(5.5, 6.05, 5.5),
                   width=24, height=24, spacing=sp, light=light, light_step=0.5,
                   resolution=(12, 12, 12))
    img, r = kernel_render(device, sc, vol, spacing=sp)
    want = ref.render(sc, vol, (0.0, 0.0, 0.0), sp)
    m = ref.metrics(img, want)
    assert m["psnr"] >= PSNR_MIN and np.abs(img - want).max() <= MAX_ABS, m
    if shading == "shadow":
        field = ref.Field(vol, (0.0, 0.0, 0.0), sp)
        grid = ref.shadow_grid(field, sc.transfer_function, light, 0.5, (12, 12, 12),
                               field.lo, field.hi)
        assert np.abs(r.read_shadow() - grid).max() < 1e-5


def test_view_rays_in_an_upper_face_keep_their_samples(device):
    """A camera in the plane of the volume's upper y face (spacing 0.7, 8
    vertices: the face at 4.8999999999999995 maps to 7.0000005 in float32),
    looking along it: the middle row's rays lie in the face, where MODEL.md
    3 keeps the samples (a point on the bounds is inside); they had none
    (alpha 0 where the model has 0.99).  kernels.camera_struct puts the eye
    on the face in index space."""
    sp = (1.0, 0.7, 1.0)
    vol = np.full((12, 8, 12), 0.8)
    top = 7 * 0.7
    pts = ((0.0, 0.0, 0.0, 0.0, 0.0), (1.0, 1.0, 1.0, 1.0, 0.5))
    sc = scene_for("none", points=pts, position=(5.5, top, 40.0), look_at=(5.5, top, 5.5),
                   width=9, height=9, fov=20.0, spacing=sp)
    img, _ = kernel_render(device, sc, vol, spacing=sp)
    want = ref.render(sc, vol, (0.0, 0.0, 0.0), sp)
    assert want[4, :, 3].min() > 0.9, "the model sees the face"
    m = ref.metrics(img, want)
    assert m["psnr"] >= PSNR_MIN and np.abs(img - want).max() <= MAX_ABS, m


def test_auto_range_leaves_infinities_out_as_the_model_does():
    """transfer_function.range = "auto" with a +Inf and a -Inf vertex: the
    finite values' min and max (docs/model.md), in the app's pipeline
    (InSitu on one rank: field_stats) and in the float64 model alike; the
    model took the Inf in (nanmin / nanmax) and rendered nothing."""
    from mpi4py import MPI
    import miniapp
    vol = blob_volume().astype(np.float32)
    vol[5, 6, 7], vol[12, 3, 4] = np.inf, -np.inf
    sc = scene_for("none", range=None)
    table = {"transfer_function": {"range": "auto", "points": [list(p) for p in POINTS]},
             "camera": {"position": [52.0, 35.0, 60.0], "look_at": [9.5, 8.5, 10.5],
                        "up": [0.0, 1.0, 0.0], "fov": 32.0, "width": 40, "height": 36},
             "render": {"shading": "none", "step": 0.5},
             "light": {"position": [-15.0, 40.0, 5.0]}, "shadow": {"resolution": [12, 12, 12]}}
    viz = miniapp.InSitu(MPI.COMM_WORLD, table)
    img = viz.render(vol)
    assert ref.finite_range(vol) == (float(np.nanmin(np.where(np.isfinite(vol), vol, np.nan))),
                                     float(np.nanmax(np.where(np.isfinite(vol), vol, np.nan))))
    want = ref.render(sc, vol, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    assert want[..., 3].max() > 0.3 and viz.nonfinite == 2
    m = ref.metrics(img, want)
    assert m["psnr"] >= PSNR_MIN and np.abs(img - want).max() <= MAX_ABS, m


@pytest.mark.parametrize("srange", [(-3e38, 3e38), (0.0, 1e-39)], ids=["too-wide", "too-narrow"])
def test_a_range_outside_float32s_normal_widths_is_refused(srange):
    """u = (s - smin) / (smax - smin) in float32 has no quotient to give for
    a width beyond 3.4e38 (s - smin overflows: the clamp made s = 0 of
    [-3e38, 3e38] u = 0.88, not 0.5) or below 1.2e-38 (1 / width overflows:
    the other devices' fma form gave NaN): refused with the range."""
    from miniapp.errors import MiniappError
    from miniapp.kernels import tf_struct
    with pytest.raises(MiniappError, match="transfer_function.range .*float32's normal"):
        tf_struct(2, srange)
    t = tf_struct(2, (-1e38, 1e38))                   # the widest a float32 holds: taken
    assert t["srange"] == np.float32(2e38) and t["inv_srange"] > 0


@pytest.mark.parametrize("shading", ["none", "shadow", "exact", "phong"])
def test_a_volume_far_from_the_origin_renders_as_at_the_origin(tmp_path, shading):
    """The device's world is the volume's frame (pipeline.RenderState): a
    volume at 1e7 with its camera and light moved with it renders the image
    it renders at 0 (float32 world coordinates lost whole cells there: 28
    dB against the float64 model)."""
    import h5py
    from miniapp.pipeline import RunOptions, run
    from miniapp.scene import load_scene
    vol = blob_volume((16, 15, 17))
    with h5py.File(tmp_path / "v.h5", "w") as f:
        f["/data"] = vol
    from pathlib import Path
    base = Path(__file__).resolve().parents[1] / "inputs" / "default.toml"
    common = ['volume.file="v.h5"', "camera.width=24", "camera.height=24",
              f'render.shading="{shading}"', "shadow.resolution=[8, 8, 8]"]
    images = []
    for o in (0.0, 1e7):
        sc = load_scene(base, common + [f"volume.origin=[{o}, {o}, {o}]",
                                        f"camera.position=[{o + 40}, {o + 30}, {o + 45}]",
                                        f"camera.look_at=[{o + 7.5}, {o + 7}, {o + 8}]",
                                        f"light.position=[{o - 20}, {o + 40}, {o + 5}]"])
        sc = dataclasses.replace(sc, volume=dataclasses.replace(sc.volume, file=tmp_path / "v.h5"))
        images.append(run(sc).image)
    assert images[0][..., 3].max() > 0.3
    assert float(np.abs(images[1] - images[0]).max()) <= 1e-6
