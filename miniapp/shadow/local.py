"""Local shadow volume generation (paper 3.2.1): a rank's light
transmittance at its shadow-grid vertices, through its own domain only.

LOCAL_METHODS maps shadow.method to a class with `run(grid, grid_t)`; each
fills the grid buffer (x fastest, one grid per light) with the local T of
the owned cells.
"""

from __future__ import annotations

from ..device import Device
from ..device_block import DeviceBlock, DeviceLights


class MarchLocal:
    """"march", the paper's: a light ray marched to every vertex, every light
    in one launch (cl/shadow_local.cl)."""
    method = "march"

    def __init__(self, dev: Device, db: DeviceBlock, lights: DeviceLights):
        self.dev, self.db, self.lights = dev, db, lights
        self.kernel = dev.kernel("shadow_local.cl", "shadow_local")

    def run(self, grid, grid_t) -> None:
        res = tuple(int(r) for r in grid_t["res"].item()[:3])
        self.kernel(self.dev.queue, res, None, *self.db.args, *self.lights.args, grid_t, grid)
        self.dev.queue.finish()


LOCAL_METHODS = {cls.method: cls for cls in (MarchLocal,)}
