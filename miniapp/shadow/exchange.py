"""Face exchange (paper 3.2.2).

A rank's shadow grid is numpy (H, W, L), x fastest.  Its six faces, in the
order f = 2 axis + side (x-lo, x-hi, y-lo, y-hi, z-lo, z-hi), hold
N = 2 (LW + WH + HL) values (paper equation 2).  Three ways to share them:

- ``allreduce`` (the paper): every rank fills its slot of a P x N array of
  values and a P x N x 3 array of vertex positions, zeros elsewhere, and an
  MPI_Allreduce sums them;
- ``allgather`` (the paper's reviewer): each rank's N values and its bounds,
  gathered, no zero padding, no positions;
- ``exit-faces``: only the faces through which light leaves a domain towards
  the rest (the light strictly on the inner side of the face's plane, or on
  the plane of a lower face, whose samples the domain owns, MODEL.md 3; and
  the face not on the volume's bound), no positions (they follow from the
  bounds and the resolution): every rank can tell every other rank's faces
  from the decomposition and the light, so only values travel (Allgatherv).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..decomposition import Decomposition


def face_slices(grid: np.ndarray) -> list[np.ndarray]:
    """The six faces of an (H, W, L) grid, each flattened in the kernel's order."""
    return [grid[:, :, 0], grid[:, :, -1], grid[:, 0, :], grid[:, -1, :], grid[0], grid[-1]]


def face_sizes(res) -> list[int]:
    L, W, H = res
    return [W * H, W * H, L * H, L * H, L * W, L * W]


def exit_faces(decomp: Decomposition, rank: int, light) -> list[int]:
    """Faces of `rank`'s domain through which light can leave towards another domain.

    A lower face whose plane holds the light is one too: light rays in that
    plane run along the face, their samples are this domain's (lower faces
    belong to the block), and the domain on the other side reads them there."""
    lo, hi = decomp.bounds(rank)
    b = decomp.blocks[rank]
    out = []
    for a in range(3):
        if b.lo[a] > 0 and light[a] >= lo[a]:
            out.append(2 * a)
        if b.hi[a] < decomp.dims[a] - 1 and light[a] < hi[a]:
            out.append(2 * a + 1)
    return out


@dataclass
class ExchangeResult:
    bounds: np.ndarray       # (P, 6) float32
    face_off: np.ndarray     # (P, 6) int32, -1 where a face was not sent
    faces: np.ndarray        # flat float32
    bytes_sent: int
    bytes_recv: int
    seconds: float           # packing and the collective
    wait_seconds: float      # waiting for the other ranks before it


def _bounds_table(decomp: Decomposition) -> np.ndarray:
    return np.array([np.concatenate(decomp.bounds(r)) for r in range(decomp.nblocks)],
                    dtype=np.float32)


def _vertex_positions(lo, hi, res) -> list[np.ndarray]:
    """World positions of the face vertices, (n, 3) per face, as the paper sends."""
    L, W, H = res
    xs, ys, zs = (np.linspace(lo[a], hi[a], n, dtype=np.float32) for a, n in enumerate((L, W, H)))
    Z, Y, X = np.meshgrid(zs, ys, xs, indexing="ij")
    P = np.stack([X, Y, Z], axis=-1)
    return [f.reshape(-1, 3) for f in face_slices(P)]


def face_exchange(comm, decomp: Decomposition, grid: np.ndarray, res, light, mode: str) -> ExchangeResult:
    """Share this rank's faces with every rank (paper 3.2.2)."""
    from mpi4py import MPI

    P, me = comm.size, comm.rank
    sizes = face_sizes(res)
    N = sum(sizes)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    t0 = time.perf_counter()
    faces_own = np.concatenate([f.ravel() for f in face_slices(grid)]).astype(np.float32)
    if mode == "allreduce":
        vals = np.zeros((P, N), dtype=np.float32)
        pos = np.zeros((P, N, 3), dtype=np.float32)
        bnd = np.zeros((P, 6), dtype=np.float32)
        vals[me] = faces_own
        lo, hi = decomp.bounds(me)
        pos[me] = np.concatenate(_vertex_positions(lo, hi, res))
        bnd[me] = np.concatenate([lo, hi])
        t_pack = time.perf_counter() - t0
        tw = time.perf_counter()
        comm.Barrier()
        wait = time.perf_counter() - tw
        t1 = time.perf_counter()
        for buf in (vals, pos, bnd):
            comm.Allreduce(MPI.IN_PLACE, buf, op=MPI.SUM)
        seconds = t_pack + time.perf_counter() - t1
        nbytes = vals.nbytes + pos.nbytes + bnd.nbytes
        face_off = (np.arange(P, dtype=np.int64)[:, None] * N + starts[None, :]).astype(np.int32)
        return ExchangeResult(bnd, face_off, vals.ravel(), nbytes, nbytes, seconds, wait)
    if mode == "allgather":
        lo, hi = decomp.bounds(me)
        send = np.concatenate([np.concatenate([lo, hi]).astype(np.float32), faces_own])
        recv = np.empty((P, N + 6), dtype=np.float32)
        t_pack = time.perf_counter() - t0
        tw = time.perf_counter()
        comm.Barrier()
        wait = time.perf_counter() - tw
        t1 = time.perf_counter()
        comm.Allgather(send, recv)
        seconds = t_pack + time.perf_counter() - t1
        face_off = (np.arange(P, dtype=np.int64)[:, None] * (N + 6) + 6 + starts[None, :]).astype(np.int32)
        return ExchangeResult(recv[:, :6].copy(), face_off, recv.ravel(), send.nbytes,
                              send.nbytes * (P - 1), seconds, wait)
    if mode == "exit-faces":
        chosen = [exit_faces(decomp, r, light) for r in range(P)]
        counts = np.array([sum(sizes[f] for f in c) for c in chosen], dtype=np.int64)
        displs = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        own = face_slices(grid)
        send = (np.concatenate([own[f].ravel() for f in chosen[me]]).astype(np.float32)
                if chosen[me] else np.zeros(0, dtype=np.float32))
        recv = np.empty(max(int(counts.sum()), 1), dtype=np.float32)
        face_off = np.full((P, 6), -1, dtype=np.int32)
        for r, c in enumerate(chosen):
            o = int(displs[r])
            for f in c:
                face_off[r, f] = o
                o += sizes[f]
        t_pack = time.perf_counter() - t0
        tw = time.perf_counter()
        comm.Barrier()
        wait = time.perf_counter() - tw
        t1 = time.perf_counter()
        comm.Allgatherv(send, [recv, (counts, displs), MPI.FLOAT])
        seconds = t_pack + time.perf_counter() - t1
        return ExchangeResult(_bounds_table(decomp), face_off, recv, send.nbytes,
                              int(counts.sum() - counts[me]) * 4, seconds, wait)
    raise ValueError(f"unknown exchange mode {mode!r}")
