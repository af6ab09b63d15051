"""Blocks and one-block pipelines for the kernel tests, built from the
library's own parts (decomposition.Block, DeviceBlock, ShadowVolume, the
renderer registry) on one process, no MPI job."""

from __future__ import annotations

import numpy as np
from mpi4py import MPI

from miniapp.decomposition import Block, decompose
from miniapp.device_block import DeviceBlock, DeviceLights
from miniapp.render import make_renderer
from miniapp.shadow import ShadowVolume

F32 = np.float32


def whole_block(vol, origin=(0.0, 0.0, 0.0), spacing=(1.0, 1.0, 1.0)) -> Block:
    """The whole volume (numpy (nz, ny, nx)) as one block."""
    return Block.whole(vol.shape[::-1], origin, spacing, np.ascontiguousarray(vol, F32))


def blocks_of(vol, blocks, origin=(0.0, 0.0, 0.0), spacing=(1.0, 1.0, 1.0)):
    """(Decomposition, [Block]) as the pipeline builds them (one ghost layer)."""
    nz, ny, nx = vol.shape
    dec = decompose((nx, ny, nz), int(np.prod(blocks)), origin, spacing, blocks=blocks)
    return dec, [whole_block(vol, origin, spacing).cut(b) for b in dec.blocks]


class OneBlock:
    """One block on one device: the local shadow volume and the renderer."""

    def __init__(self, dev, scene, block: Block, tf_range, skip_empty: bool = True):
        self.db = DeviceBlock.upload(dev, block, scene.transfer_function, tf_range, skip_empty)
        lights = DeviceLights.upload(dev, scene.lights, self.db)
        self.shadow = (ShadowVolume(dev, self.db, scene, None, MPI.COMM_SELF, lights)
                       if scene.render.shading == "shadow" else None)
        self.renderer = make_renderer(dev, self.db, scene, shadow=self.shadow, lights=lights)

    @property
    def empty_fraction(self) -> float:
        return self.db.empty_fraction

    def shadow_local(self) -> None:
        self.shadow.local.run(self.shadow.grid, self.shadow.grid_t)

    def read_shadow(self) -> np.ndarray:
        """The first light's grid (H, W, L); read_shadows() has every light's."""
        return self.shadow.read()[0]

    def read_shadows(self) -> np.ndarray:
        return self.shadow.read()

    def render(self, cam=None):
        return self.renderer.render(cam)
