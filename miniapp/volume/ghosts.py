"""A simulation's own blocks as the pipeline's Blocks (in situ, no file).

A simulation hands each rank the vertices it owns (``Block.lo .. Block.hi``);
the pipeline holds one ghost vertex layer more where a block has a
neighbour (``Block.ghost_lo .. ghost_hi``, miniapp.decomposition).
``exchange_ghosts`` fills that layer from the neighbours, point to point:
axis by axis (x, then y, then z), each block sends its neighbour the vertex
plane next to their shared plane; a plane sent along y carries the x ghosts
already received, and one along z the x and y ghosts, so edge and corner
ghosts arrive without diagonal messages (six messages a block at most).

``gather_whole`` gives every rank the whole volume (``exact`` shading on P
ranks marches light rays through all of it).
"""

from __future__ import annotations

import numpy as np

from ..decomposition import Block, Decomposition
from ..errors import DecompositionError

__all__ = ["check_owned", "exchange_ghosts", "gather_whole"]


def check_owned(block: Block, values) -> np.ndarray:
    """The owned vertices as float32 (nz, ny, nx); their shape must match the block."""
    v = np.asarray(values)
    want = tuple(block.hi[a] - block.lo[a] + 1 for a in (2, 1, 0))
    if v.shape != want or v.dtype.kind not in "iuf":
        e = (block.lo[0], block.hi[0], block.lo[1], block.hi[1], block.lo[2], block.hi[2])
        raise DecompositionError(
            f"rank {block.rank}: values must be a real array of shape (nz, ny, nx) = {want} "
            f"for its extent {e}, got {v.dtype} {v.shape}")
    return np.ascontiguousarray(v, dtype=np.float32)


def _neighbours(decomp: Decomposition) -> dict[tuple[int, int, int], int]:
    return {b.index: b.rank for b in decomp.blocks}


def exchange_ghosts(comm, decomp: Decomposition, owned: np.ndarray) -> tuple[Block, int, int]:
    """This rank's Block holding its ghost extent; `owned` is check_owned's
    array.  Returns the block and the bytes sent and received."""
    b = decomp.blocks[comm.rank]
    held = np.empty(b.read_shape, dtype=np.float32)
    g = b.ghost_lo
    held[b.lo[2] - g[2]:b.hi[2] - g[2] + 1, b.lo[1] - g[1]:b.hi[1] - g[1] + 1,
         b.lo[0] - g[0]:b.hi[0] - g[0] + 1] = owned
    rank_of = _neighbours(decomp)
    sent = recv = 0
    for a in range(3):
        # Index ranges (held-array offsets) on every axis: the axes done so
        # far with their ghosts, the others owned only.
        rng = [(0, b.held[c]) if c < a else (b.lo[c] - g[c], b.hi[c] - g[c] + 1) for c in range(3)]
        reqs, incoming = [], []
        for side, step in ((0, -1), (1, 1)):
            idx = list(b.index)
            idx[a] += step
            other = rank_of.get(tuple(idx))
            if other is None:
                continue
            # To the lower neighbour the plane above our lowest; to the upper
            # one the plane below our highest.  From them: our ghost planes.
            out_plane = (b.lo[a] + 1 if side == 0 else b.hi[a] - 1) - g[a]
            in_plane = (b.lo[a] - 1 if side == 0 else b.hi[a] + 1) - g[a]
            send = np.ascontiguousarray(_plane(held, rng, a, out_plane))
            buf = np.empty_like(send)
            tag_out, tag_in = 2 * a + (1 - side), 2 * a + side
            reqs.append(comm.Isend(send, dest=other, tag=tag_out))
            reqs.append(comm.Irecv(buf, source=other, tag=tag_in))
            incoming.append((in_plane, buf, send))
            sent += send.nbytes
            recv += buf.nbytes
        _waitall(reqs)
        for in_plane, buf, _ in incoming:
            _plane(held, rng, a, in_plane)[...] = buf
    return b.with_values(held), sent, recv


def _plane(held: np.ndarray, rng, axis: int, at: int) -> np.ndarray:
    """The view of `held` (nz, ny, nx) at index `at` on `axis` (x y z), over
    the ranges `rng` on the other axes."""
    sl = [slice(*rng[c]) for c in range(3)]
    sl[axis] = slice(at, at + 1)
    return held[sl[2], sl[1], sl[0]]


def _waitall(reqs) -> None:
    """The planes' sends and receives: time spent waiting for the
    neighbours (timing.waiting), not this rank's work."""
    from mpi4py import MPI
    from ..timing import waiting
    with waiting():
        MPI.Request.Waitall(reqs)


def gather_whole(comm, decomp: Decomposition, block: Block) -> Block:
    """The whole volume on every rank, assembled from every rank's owned vertices."""
    whole = np.empty(decomp.dims[::-1], dtype=np.float32)
    for lo, hi, v in comm.allgather((block.lo, block.hi, np.ascontiguousarray(block.owned_values()))):
        whole[lo[2]:hi[2] + 1, lo[1]:hi[1] + 1, lo[0]:hi[0] + 1] = v
    return Block.whole(decomp.dims, decomp.origin, decomp.spacing, whole)
