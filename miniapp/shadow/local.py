"""Local shadow volume generation (paper 3.2.1): a rank's light
transmittance at its shadow-grid vertices, through its own domain only.

LOCAL_METHODS maps shadow.method to a class with `run(grid, grid_t)`; each
fills the grid buffer (x fastest) with the local T of the owned cells.
"""

from __future__ import annotations

from ..device import Device
from ..device_block import DeviceBlock
from ..kernels import light_struct


def empty_grid(grid_t):
    """grid_t with no vertices: every work item returns at its bounds check."""
    g = grid_t.copy()
    g["res"] = (0, 0, 0, 0)
    return g


class MarchLocal:
    """"march", the paper's: a light ray marched to every vertex (cl/shadow_local.cl)."""
    method = "march"

    def __init__(self, dev: Device, db: DeviceBlock, light, defines: dict | None = None):
        """`defines`: build defines shared by the local methods (ERT_TAU,
        render.termination: the light rays stop there too)."""
        self.dev, self.db = dev, db
        self.light_t = light_struct(light.position, light.step, db.ratio(light.step))
        self.kernel = dev.kernel("shadow_local.cl", "shadow_local", defines)
        self.local = dev.local_size(self.kernel, "shadow_local", 3)

    def warm(self, grid, grid_t) -> None:
        """Compile for the launch shape now (build): a grid of no vertices."""
        self.dev.warm(self.kernel, self.local, *self.db.args, self.light_t, empty_grid(grid_t),
                      grid)

    def run(self, grid, grid_t) -> None:
        res = tuple(int(r) for r in grid_t["res"].item()[:3])
        self.dev.launch(self.kernel, res, self.local, *self.db.args, self.light_t, grid_t, grid)
        self.dev.queue.finish()


LOCAL_METHODS = {cls.method: cls for cls in (MarchLocal,)}
