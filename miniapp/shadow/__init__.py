"""The shadow volume (paper 3.2, MODEL.md 6): one per light, over each rank's
domain, in three sub-phases that each report to the rank's timer:

    local      LOCAL_METHODS[shadow.method]   shadow/local.py      (paper 3.2.1)
    exchange   face_exchange                  shadow/exchange.py   (paper 3.2.2)
    global     GlobalTraversal                shadow/traversal.py  (paper 3.2.3)

On one rank the local phase is the whole volume: exchange and global are 0.
"""

from __future__ import annotations

import numpy as np
import pyopencl as cl

from ..decomposition import Decomposition
from ..device import Device
from ..device_block import DeviceBlock, DeviceLights
from ..kernels import grid_struct, scene_defines
from .exchange import ExchangeResult, exit_faces, face_exchange, face_sizes, face_slices
from .local import LOCAL_METHODS
from .traversal import GlobalTraversal, block_grid_tables

__all__ = ["ShadowVolume", "ExchangeResult", "exit_faces", "face_exchange", "face_sizes",
           "face_slices", "block_grid_tables", "LOCAL_METHODS"]


class ShadowVolume:
    """Every light's shadow grid over this rank's domain, on the device: one
    buffer, grid l at l L W H (MODEL.md 6: one shadow volume per light)."""

    def __init__(self, dev: Device, db: DeviceBlock, scene, decomp: Decomposition, comm,
                 lights: DeviceLights | None = None):
        self.dev, self.scene, self.decomp, self.comm, self.db = dev, scene, decomp, comm, db
        self.lights = lights or DeviceLights.upload(dev, scene.lights, db)
        res = scene.shadow.resolution
        lo, hi = db.block.bounds()
        self.grid = dev.empty(4 * int(np.prod(res)) * self.lights.count)
        self.grid_t = grid_struct(res, lo, hi, (*db.block.volume_bounds(), db.block.spacing))
        self.local = LOCAL_METHODS[scene.shadow.method](dev, db, self.lights,
                                                        scene_defines(scene, dev.device),
                                                        scene.shadow, exchanged=comm.size > 1)
        self.traversal = (GlobalTraversal(dev, scene.shadow.traversal, decomp)
                          if comm.size > 1 else None)
        # Every kernel compiled for its launch shape here, in build (PoCL
        # compiles per group shape at the first launch).
        self.local.warm(self.grid, self.grid_t)
        if self.traversal is not None:
            self.traversal.warm(self.grid, self.grid_t, self.lights, comm.rank)

    def compute(self, timer, guard: bool = False) -> None:
        """Local, face exchange, global: the grid then holds T (MODEL.md 6).
        `guard`: the local phase, the grids' read for the exchange and the
        global phase in pipeline.agree (InSitu)."""
        from ..collective import agree

        def local():
            if self.db.transparent:        # no light sample has opacity: T = 1, exactly
                n = 4 * int(np.prod(self.scene.shadow.resolution)) * self.lights.count
                cl.enqueue_fill_buffer(self.dev.queue, self.grid, np.float32(1.0), 0, n)
                self.dev.queue.finish()
            else:
                self.local.run(self.grid, self.grid_t)

        with timer.phase("shadow.local"):
            if guard:
                agree(self.comm, local)
            else:
                local()
        if self.traversal is None:
            timer.add("shadow.exchange", 0.0)
            timer.add("shadow.global", 0.0)
            return
        s = self.scene.shadow
        # The grids' read in agree too: a device error in one rank's read
        # left the others in the exchange's collectives forever.
        local_grids = agree(self.comm, self.read) if guard else self.read()
        ex = face_exchange(self.comm, self.decomp, local_grids, s.resolution,
                           self.scene.lights, s.exchange)
        timer.add("shadow.exchange", ex.seconds, wait_seconds=ex.wait_seconds,
                  bytes_sent=ex.bytes_sent, bytes_recv=ex.bytes_recv)
        with timer.phase("shadow.global"):
            if guard:
                agree(self.comm, self.traversal.run, self.grid, self.grid_t, self.lights,
                      self.comm.rank, ex)
            else:
                self.traversal.run(self.grid, self.grid_t, self.lights, self.comm.rank, ex)

    def read(self) -> np.ndarray:
        """The shadow grids as numpy (nlights, H, W, L), x fastest."""
        L, W, H = self.scene.shadow.resolution
        out = np.empty((self.lights.count, H, W, L), dtype=np.float32)
        cl.enqueue_copy(self.dev.queue, out, self.grid)
        return out
