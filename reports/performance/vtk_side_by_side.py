"""The miniapp and VTK on the same scene, alternately in one process (issue 8).

    pip install vtk                      # VTK from PyPI (offscreen: EGL or OSMesa)
    apt-get install -y libosmesa6        # where there is no EGL/GPU driver
    python reports/performance/vtk_side_by_side.py reports/performance/perlin-256.toml --runs 3

Same volume, transfer function (colour and opacity, the opacity's unit
distance), camera (position, focal point, up, view angle, image size), light
position, sample distance.  VTK's renderers:

    vtk-gpu-shadow   vtkGPUVolumeRayCastMapper, shaded, a positional light,
                     volumetric shadows (VolumetricScatteringBlending 2,
                     GlobalIlluminationReach 1)           vs miniapp `shadow`
    vtk-fp           vtkFixedPointVolumeRayCastMapper      vs miniapp `none`
    vtk-fp-shaded    the same, shaded (the scene's phong)  vs miniapp `phong`

Each miniapp mode runs with the scene's options as they are (the defaults:
the exact transfer function, `march`) and with the fast options (FAST:
transfer_function.table = 1024, and shadow.method = "sweep" for `shadow`),
each image's error stated against `exact`.

Timed: the first frame (a new mapper on the data already in memory, in a
window whose GL context is made before the timing, as the miniapp's device
is opened before its own; the
miniapp's build, shadow volume, render and composite: its file read and any
image write excluded) and, for the miniapp, the later frames.  Each image's
error is against the miniapp's `exact` (RMSE and PSNR of premultiplied RGB
over black, MODEL.md 7); VTK's 8-bit RGBA is read back over a black
background.  Outside the test suite; prints a table.  A different renderer
is not the same model (VTK's opacity correction, gradient shading and
shadow estimate differ), so its error says how far its picture is from
this model's exact, not how accurate VTK is.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np


def miniapp_frame(scene, comm, opened):
    from miniapp.pipeline import RunOptions, run
    res = run(scene, comm, RunOptions(opened=opened))
    slow: dict[str, float] = {}
    for r in res.records:
        if r["frame"] in (None, "", 0) or r["phase"] in ("build", "load") or r["phase"].startswith("shadow"):
            slow[r["phase"]] = max(slow.get(r["phase"], 0.0), r["seconds"])
    first = sum(slow.get(p, 0.0) for p in ("build", "shadow.local", "shadow.exchange",
                                          "shadow.global", "render", "composite"))
    return res.image, first, slow.get("render", 0.0), res.opened


def load_volume(scene):
    from miniapp.decomposition import Block
    from miniapp.volume import load_block, open_source
    src = open_source(scene.volume)
    info = src.info
    origin = scene.volume.origin or info.origin
    spacing = scene.volume.spacing or info.spacing
    b = load_block(src, Block.whole(info.dims, origin, spacing))
    return b.values, origin, spacing


def vtk_frame(kind, scene, values, origin, spacing):
    """One first frame of VTK `kind`; returns (premultiplied RGBA float, seconds)."""
    import vtk
    from vtk.util import numpy_support
    cam_s, tf = scene.camera, scene.transfer_function
    # The window and its GL context before the timing, as the miniapp's
    # device is opened before its own (0.12-0.17 s of an empty window's
    # first render, here); the volume, mapper, shaders and render after.
    rw = vtk.vtkRenderWindow()
    rw.SetOffScreenRendering(1)
    rw.SetSize(cam_s.width, cam_s.height)
    rw.SetAlphaBitPlanes(1)
    blank = vtk.vtkRenderer()
    rw.AddRenderer(blank)
    rw.Render()
    rw.RemoveRenderer(blank)
    t0 = time.perf_counter()
    img = vtk.vtkImageData()
    nz, ny, nx = values.shape
    img.SetDimensions(nx, ny, nz)
    img.SetOrigin(*origin)
    img.SetSpacing(*spacing)
    arr = numpy_support.numpy_to_vtk(np.ascontiguousarray(values).ravel(), deep=0)
    arr.SetName("scalars")
    img.GetPointData().SetScalars(arr)
    smin, smax = tf.range if tf.range else (float(np.nanmin(values)), float(np.nanmax(values)))
    ctf, otf = vtk.vtkColorTransferFunction(), vtk.vtkPiecewiseFunction()
    for u, r, g, b, a in tf.points:
        s = smin + u * (smax - smin)
        ctf.AddRGBPoint(s, r, g, b)
        otf.AddPoint(s, a)
    prop = vtk.vtkVolumeProperty()
    prop.SetColor(ctf)
    prop.SetScalarOpacity(otf)
    prop.SetScalarOpacityUnitDistance(tf.unit_distance or min(spacing))
    prop.SetInterpolationTypeToLinear()
    ph = scene.phong
    if kind in ("vtk-fp-shaded", "vtk-gpu-shadow"):
        prop.ShadeOn()
        prop.SetAmbient(scene.render.ambient)
        prop.SetDiffuse(ph.diffuse)
        prop.SetSpecular(ph.specular)
        prop.SetSpecularPower(ph.shininess)
    if kind == "vtk-gpu-shadow":
        mapper = vtk.vtkGPUVolumeRayCastMapper()
        mapper.SetVolumetricScatteringBlending(2.0)
        mapper.SetGlobalIlluminationReach(1.0)
    else:
        mapper = vtk.vtkFixedPointVolumeRayCastMapper()
    mapper.SetAutoAdjustSampleDistances(0)
    mapper.SetSampleDistance(scene.render.step)
    mapper.SetInputData(img)
    vol = vtk.vtkVolume()
    vol.SetMapper(mapper)
    vol.SetProperty(prop)
    ren = vtk.vtkRenderer()
    ren.SetBackground(0, 0, 0)
    ren.AddVolume(vol)
    light = vtk.vtkLight()
    light.SetPositional(True)
    light.SetLightTypeToSceneLight()
    light.SetPosition(*scene.lights[0].position)
    light.SetFocalPoint(*cam_s.look_at)
    light.SetConeAngle(180.0)
    # MODEL.md 5's ambient term is tf_colour * ambient: VTK takes it from
    # the light's ambient colour, black by default (the images lacked it).
    light.SetAmbientColor(1.0, 1.0, 1.0)
    ren.AutomaticLightCreationOff()
    ren.AddLight(light)
    cam = ren.GetActiveCamera()
    cam.SetPosition(*cam_s.position)
    cam.SetFocalPoint(*cam_s.look_at)
    cam.SetViewUp(*cam_s.up)
    cam.SetViewAngle(cam_s.fov)
    ren.ResetCameraClippingRange()
    rw.AddRenderer(ren)
    rw.Render()
    px = vtk.vtkUnsignedCharArray()
    rw.GetRGBACharPixelData(0, 0, cam_s.width - 1, cam_s.height - 1, 0, px)
    seconds = time.perf_counter() - t0
    rgba = numpy_support.vtk_to_numpy(px).reshape(cam_s.height, cam_s.width, 4)[::-1]
    out = rgba.astype(np.float32) / 255.0
    rw.Finalize()
    return out, seconds


def metrics(img, ref):
    mse = float(np.mean((img[..., :3].astype(np.float64) - ref[..., :3]) ** 2))
    return (mse ** 0.5, float("inf") if mse == 0 else 10 * np.log10(1.0 / mse))


FAST = ["transfer_function.table=1024"]
# (miniapp name, shading, extra overrides, the VTK renderer it is set against)
PAIRS = [("miniapp shadow (march)", "shadow", [], "vtk-gpu-shadow"),
         ("miniapp shadow (sweep, table)", "shadow", FAST + ['shadow.method="sweep"'],
          "vtk-gpu-shadow"),
         ("miniapp shadow (sweep)", "shadow", ['shadow.method="sweep"'], "vtk-gpu-shadow"),
         ("miniapp none", "none", [], "vtk-fp"),
         ("miniapp none (one ray, no spans)", "none", ['render.kernel="ray"'], "vtk-fp"),
         ("miniapp none (table)", "none", FAST, "vtk-fp"),
         ("miniapp phong", "phong", [], "vtk-fp-shaded"),
         ("miniapp phong (table)", "phong", FAST, "vtk-fp-shaded")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--no-exact", action="store_true", help="skip the errors (exact is slow)")
    args = ap.parse_args(argv)
    from mpi4py import MPI
    import vtk
    from miniapp.accuracy import exact_image
    from miniapp.scene import load_scene
    comm = MPI.COMM_SELF
    scene = load_scene(args.scene, args.overrides)
    values, origin, spacing = load_volume(scene)
    exact = None
    if not args.no_exact:       # the accuracy tool's cache (~/.cache/miniapp/exact)
        exact = exact_image(scene, comm).image
    opened = None
    times: dict[str, list[float]] = {}
    images = {}
    for _ in range(args.runs):
        vtk_done = set()
        for name, mode, extra, vk in PAIRS:
            sc = load_scene(args.scene, args.overrides + extra + [f'render.shading="{mode}"'])
            img, first, _, opened = miniapp_frame(sc, comm, opened)
            times.setdefault(name, []).append(first)
            images[name] = img
            if vk not in vtk_done:
                vimg, secs = vtk_frame(vk, scene, values, origin, spacing)
                times.setdefault(vk, []).append(secs)
                images[vk] = vimg
                vtk_done.add(vk)
    print(f"scene: {scene.path} ({scene.camera.width}x{scene.camera.height}, "
          f"{'x'.join(map(str, values.shape[::-1]))}, step {scene.render.step}, "
          f"shadow grid {scene.shadow.resolution}); VTK {vtk.vtkVersion.GetVTKVersion()}; "
          f"first frames, median of {args.runs}, alternating; seconds")
    print("(first run: the miniapp's programs built in it, PoCL's on-disk kernel cache as it "
          "is; median: of all runs, later ones reuse the built programs; VTK: a new mapper and "
          "shaders every run, in a window made before the timing; VTK's light with MODEL.md "
          "5's ambient)")
    print(f"{'renderer':<32}{'first run s':>12}{'median s':>10}{'RMSE vs exact':>15}{'PSNR dB':>9}")
    for name, ts in times.items():
        err = metrics(images[name], exact) if exact is not None else (float("nan"),) * 2
        print(f"{name:<32}{ts[0]:>12.3f}{statistics.median(ts):>10.3f}{err[0]:>15.4f}{err[1]:>9.2f}")
    print("ratios (VTK seconds / miniapp seconds, medians):")
    for name, _, _, vk in PAIRS:
        print(f"  {vk:<16} / {name:<32} {statistics.median(times[vk]) / statistics.median(times[name]):7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
