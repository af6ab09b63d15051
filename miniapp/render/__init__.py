"""Ray casting of one block into its partial image (paper 3.3.1, cl/render.cl).

One renderer class per shading mode (MODEL.md 5), chosen by name from
RENDERERS.  The kernel is built once per mode with SHADING fixed, and each
mode passes only the arguments its kernel reads (`mode_args`): the block's
common arguments (DeviceBlock.args), the camera struct, the mode's own, the
output.  Nothing here talks MPI.
"""

from __future__ import annotations

import numpy as np
import pyopencl as cl

from ..device import Device
from ..device_block import DeviceBlock, tf_table
from ..errors import DeviceError
from ..kernels import (LANES_W, camera_struct, lanes_defines, lanes_items, phong_defines,
                       phong_struct, scene_defines, tf_points_define)
from ..registry import LANES_SHADING, SPANS_SHADING
from ..tuning import remembered_kernel
from ..scene import Camera, Scene
from .camera import CameraFrame, camera_frame, orbit_cameras, screen_rect

__all__ = ["RENDERERS", "make_renderer", "Renderer", "CameraFrame", "camera_frame",
           "orbit_cameras", "screen_rect", "render_kernel", "built_kernels"]

SHADING_CODES = {"none": 0, "shadow": 1, "exact": 2, "phong": 3}   # cl/render.cl SHADING
LANES = LANES_W             # rays per work item of render_lanes (floatL lanes)


SPANS_MAX_VERTICES = 1 << 31   # render_spans' 32-bit cell indices (cl/common.h "one span")


def built_kernels(scene: Scene, held_vertices: int = 0) -> dict[str, bool]:
    """Which render kernels cl/render.cl builds for the scene's shading
    (and a block of `held_vertices`): ray always; lanes for none, shadow and
    phong; spans for those below 2^31 held vertices."""
    s = scene.render
    return {"ray": True, "lanes": s.shading in LANES_SHADING,
            "spans": s.shading in SPANS_SHADING and held_vertices < SPANS_MAX_VERTICES}


def render_kernel(scene: Scene, device: cl.Device, held_vertices: int = 0,
                  remembered: str | None = None) -> str:
    """render.kernel, resolved: `ray` (render, one ray per work item),
    `lanes` (render_lanes, LANES_W rays a work item in lanes), `spans`
    (render_spans, one ray per work item whose samples are computed in spans
    vectorised along the ray: blocks of fewer than 2^31 held vertices), both
    for shading none, shadow and phong, or `auto`: on a CPU device the lanes
    where they are built (on the AMD EPYC 1.05-1.3x the spans, which are
    about 2x the one-ray kernel), else the spans where they are built, else
    ray; on other devices ray (a GPU runs one ray per work item;
    docs/performance.md 2); but `remembered`, the kernel miniapp-bench
    --tune measured fastest for this shading on this device
    (tuning.remembered_kernel), where it is built for the scene.  All give
    the same image, to the bit on one device."""
    s = scene.render
    built = built_kernels(scene, held_vertices)
    if s.kernel == "lanes" and not built["lanes"]:
        raise DeviceError(f"render.kernel = lanes is built for shading "
                          f"{' or '.join(LANES_SHADING)} (have {s.shading})")
    if s.kernel == "spans" and not built["spans"]:
        raise DeviceError(f"render.kernel = spans is built for shading "
                          f"{', '.join(SPANS_SHADING)} and blocks of fewer than 2^31 "
                          f"held vertices (have {s.shading}, {held_vertices} vertices)")
    if s.kernel == "auto":
        if built.get(remembered):
            return remembered
        if device.type & cl.device_type.CPU:
            return next((k for k in ("lanes", "spans") if built[k]), "ray")
        return "ray"
    return s.kernel


KERNEL_NAMES = {"ray": "render", "lanes": "render_lanes", "spans": "render_spans"}
RENDER_KERNEL = {"render": 1, "render_lanes": 2, "render_spans": 3}   # cl/render.cl RENDER_KERNEL


class Renderer:
    """`none`: the transfer function's colour (MODEL.md 5)."""
    shading = "none"

    def __init__(self, dev: Device, db: DeviceBlock, scene: Scene, *, lights=None, **_needs):
        self.dev, self.db, self.scene, self.lights = dev, db, scene, lights
        self.lo, self.hi = db.block.bounds()
        self.volume = (*db.block.volume_bounds(), db.block.spacing)   # camera_struct's
        # render.termination (ERT_TAU), transfer_function.table (TF_TABLE),
        # on a CPU the light marches in spans (kernels.span_defines).
        self.defines = {"SHADING": SHADING_CODES[self.shading],
                        **scene_defines(scene, dev.device), **self.mode_defines(scene)}
        self.kind = render_kernel(scene, dev.device, int(np.prod(db.block.held)),
                                  remembered_kernel(dev, self.shading))
        self.lanes = self.kind == "lanes"
        self.kernel_name = KERNEL_NAMES[self.kind]
        if self.kind in ("spans", "lanes"):   # on any device, not only where span_defines applies
            self.defines.update(tf_points_define(scene))
        if self.lanes:                  # the kernel's width is the launch's
            self.defines.update(lanes_defines(LANES))
        # The program holds this kernel alone: a build compiles them all.
        self.defines["RENDER_KERNEL"] = RENDER_KERNEL[self.kernel_name]
        self.kernel = dev.kernel("render.cl", self.kernel_name, self.defines)
        self.local = dev.local_size(self.kernel, self.kernel_name, 2)
        self._out: tuple[cl.Buffer, int] | None = None     # reused across frames
        # transfer_function.table: the view table, opacity folded in for the
        # scene's step (cl/common.h view_sample).
        n_table = scene.transfer_function.table
        self.view_table = (dev.constant(tf_table(scene.transfer_function.points, n_table,
                                                 float(db.ratio(scene.render.step))),
                                        f"transfer_function.table = {n_table} (the view table)")
                           if n_table else None)

    def mode_defines(self, scene: Scene) -> dict:
        """The build defines of this mode's own options (none here)."""
        return {}

    def _args(self, camera, out) -> list:
        """The kernel's arguments: the block's, the camera, the view table
        (with transfer_function.table), this mode's, the output."""
        view = [self.view_table] if self.view_table is not None else []
        return [*self.db.args, camera, *view, *self.mode_args(), out]

    def warm(self) -> None:
        """Compile the kernel for its launch shape now (build), not in the
        first frame's render: one group over an empty rectangle."""
        s = self.scene
        camera = camera_struct(camera_frame(s.camera), (0, 0, 0, 0), s.render.step,
                               self.db.ratio(s.render.step), s.render.ambient, self.volume)
        if self._out is None:
            self._out = (self.dev.empty(16), 16)
        self.dev.warm(self.kernel, self.local, *self._args(camera, self._out[0]))

    def mode_args(self) -> list:
        """The arguments after the camera that this mode's kernel takes."""
        return []

    def _launch(self, kernel, w: int, h: int, camera, out) -> None:
        """One work item per pixel of the w x h rectangle (render), or per
        block of LANES pixels (render_lanes, kernels.lanes_items)."""
        items = lanes_items(w, h, LANES) if self.lanes else (w, h)
        self.dev.launch(kernel, items, self.local, *self._args(camera, out))

    def render(self, cam: Camera | None = None) -> tuple[tuple[int, int, int, int], np.ndarray]:
        """The owned block's screen rectangle and the partial image there,
        float32 (h, w, 4) premultiplied RGBA."""
        s = self.scene
        frame = camera_frame(cam or s.camera)
        rect = screen_rect(frame, self.lo, self.hi)
        if self.db.transparent:             # nothing to see: no pixel, no tile to send
            rect = (0, 0, 0, 0)
        x, y, w, h = rect
        img = np.zeros((h, w, 4), dtype=np.float32)
        if w == 0 or h == 0:
            return rect, img
        if self._out is None or self._out[1] < img.nbytes:
            self._out = (self.dev.empty(img.nbytes), img.nbytes)
        camera = camera_struct(frame, rect, s.render.step, self.db.ratio(s.render.step),
                               s.render.ambient, self.volume)
        self._launch(self.kernel, w, h, camera, self._out[0])
        cl.enqueue_copy(self.dev.queue, img, self._out[0])
        self.dev.queue.finish()
        return rect, img

    def count_samples(self, cam: Camera | None = None) -> int:
        """The samples this mode's kernel takes for the frame (after empty
        space skipping and early termination): the same kernel built with
        COUNT_SAMPLES, for miniapp-bench's rates."""
        k = self.dev.kernel("render.cl", self.kernel_name, {**self.defines, "COUNT_SAMPLES": 1})
        s = self.scene
        frame = camera_frame(cam or s.camera)
        rect = screen_rect(frame, self.lo, self.hi)
        x, y, w, h = rect
        if w == 0 or h == 0:
            return 0
        img = np.zeros((h, w, 4), dtype=np.float32)
        out = self.dev.empty(img.nbytes)
        camera = camera_struct(frame, rect, s.render.step, self.db.ratio(s.render.step),
                               s.render.ambient, self.volume)
        self._launch(k, w, h, camera, out)
        cl.enqueue_copy(self.dev.queue, img, out)
        self.dev.queue.finish()
        return int(img[..., 3].astype(np.int64).sum())


class ShadowRenderer(Renderer):
    """`shadow`: T read from this rank's shadow volume (MODEL.md 5 and 6)."""
    shading = "shadow"

    def __init__(self, dev, db, scene, *, shadow, **needs):
        super().__init__(dev, db, scene, lights=shadow.lights)
        self.shadow = shadow

    def mode_args(self) -> list:
        return [self.shadow.grid, self.shadow.grid_t, *self.lights.args]


class ExactRenderer(Renderer):
    """`exact`: T by a light march per sample through the whole volume, the
    reference the shadow volume approximates (MODEL.md 5)."""
    shading = "exact"

    def __init__(self, dev, db, scene, *, lights, whole: DeviceBlock | None = None, **needs):
        super().__init__(dev, db, scene, lights=lights)
        self.whole = whole or db
        if self.whole.block.held != self.whole.block.dims:
            raise DeviceError("exact shading needs the whole volume on every rank")

    def mode_args(self) -> list:
        w = self.whole
        return [w.vol, w.volume, w.occ, w.mdim, *self.lights.args]


class PhongRenderer(Renderer):
    """`phong`: VTK's two-sided Blinn-Phong on the trilinear gradient (MODEL.md 5)."""
    shading = "phong"

    def __init__(self, dev, db, scene, *, lights, **needs):
        super().__init__(dev, db, scene, lights=lights)
        # The gradient is taken from the volume where a sample needs it
        # (cl/common.h gradient_at): no gradient volume to build or hold.
        ph = scene.phong
        self.phong_t = phong_struct(ph.diffuse, ph.specular, ph.shininess, db.block.spacing)

    def mode_defines(self, scene: Scene) -> dict:
        """phong.shininess, an integer: SPECULAR_POWER (kernels.phong_defines)."""
        return phong_defines(scene.phong.shininess)

    def mode_args(self) -> list:
        return [*self.lights.args, self.phong_t]


RENDERERS = {cls.shading: cls for cls in (Renderer, ShadowRenderer, ExactRenderer, PhongRenderer)}


def make_renderer(dev: Device, db: DeviceBlock, scene: Scene, **needs) -> Renderer:
    """The renderer of the scene's shading mode; `needs` holds what a mode
    reads beyond the block (shadow: the ShadowVolume; exact and phong: the
    DeviceLights; exact on P ranks: the whole volume).  Its kernel is
    compiled for its launch shape here (warm), in build."""
    r = RENDERERS[scene.render.shading](dev, db, scene, **needs)
    r.warm()
    return r
