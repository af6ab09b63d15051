"""Global shadow volume generation (paper 3.2.3, cl/shadow_global.cl): every
vertex of a rank's grid multiplies in the exit-face transmittance of each
other domain its light ray crosses, found by the scene's traversal
(all-domains, the paper's; block-walk, through the block grid)."""

from __future__ import annotations

import numpy as np

from ..decomposition import Decomposition
from ..device import Device
from ..kernels import i4
from .exchange import ExchangeResult

TRAVERSAL_CODES = {"all-domains": 0, "block-walk": 1}     # cl/shadow_global.cl TRAVERSAL


def block_grid_tables(decomp: Decomposition) -> tuple[np.ndarray, np.ndarray]:
    """rank_of[bx + BX (by + BY bz)] and the block planes (x planes, y planes, z planes)."""
    B = decomp.blocks_per_axis
    rank_of = np.zeros(B[0] * B[1] * B[2], dtype=np.int32)
    for b in decomp.blocks:
        i, j, k = b.index
        rank_of[i + B[0] * (j + B[1] * k)] = b.rank
    o, s = np.asarray(decomp.origin), np.asarray(decomp.spacing)
    planes = []
    for a in range(3):
        edges = sorted({b.lo[a] for b in decomp.blocks} | {decomp.dims[a] - 1})
        planes.append(o[a] + np.asarray(edges, dtype=np.float64) * s[a])
    return rank_of, np.concatenate(planes).astype(np.float32)


class GlobalTraversal:
    """The global phase's kernel for one traversal, and the block-grid tables."""

    def __init__(self, dev: Device, traversal: str, decomp: Decomposition):
        self.dev, self.decomp = dev, decomp
        self.kernel = dev.kernel("shadow_global.cl", "shadow_global",
                                 {"TRAVERSAL": TRAVERSAL_CODES[traversal]})
        self.local = dev.local_size(self.kernel, "shadow_global", 3)
        rank_of, planes = block_grid_tables(decomp)
        self.rank_of, self.planes = dev.buffer(rank_of), dev.buffer(planes)

    def warm(self, grid, grid_t, lights, me: int) -> None:
        """Compile for the launch shape now (build): a grid of no vertices."""
        from .local import empty_grid
        d, dev = self.decomp, self.dev
        one = dev.buffer(np.zeros(6, np.float32))
        dev.warm(self.kernel, self.local, grid, empty_grid(grid_t), *lights.args,
                 np.int32(me), np.int32(1), one,
                 dev.buffer(np.full(6 * lights.count, -1, np.int32)), one,
                 i4(d.blocks_per_axis), i4(d.blocks[me].index), self.rank_of, self.planes)

    def run(self, grid, grid_t, lights, me: int, ex: ExchangeResult) -> None:
        """Multiply the other domains' factors into rank `me`'s grids, every
        light's (`lights`: DeviceLights) in one launch."""
        d, dev = self.decomp, self.dev
        res = tuple(int(r) for r in grid_t["res"].item()[:3])
        dev.launch(self.kernel, res, self.local, grid, grid_t, *lights.args,
                    np.int32(me), np.int32(ex.bounds.shape[0]),
                    dev.buffer(ex.bounds.astype(np.float32).ravel()),
                    dev.buffer(ex.face_off.astype(np.int32).ravel()),
                    dev.buffer(ex.faces.astype(np.float32).ravel()),
                    i4(d.blocks_per_axis), i4(d.blocks[me].index), self.rank_of, self.planes)
        dev.queue.finish()
