"""Face exchange (paper 3.2.2).

A rank's shadow grids are numpy (nlights, H, W, L), x fastest, one per light.
Each grid's six faces, in the order f = 2 axis + side (x-lo, x-hi, y-lo,
y-hi, z-lo, z-hi), hold N = 2 (LW + WH + HL) values (paper equation 2).
Every light's faces travel in the same collective (one per exchange, not one
per light); the result's face_off is (nlights, P, 6).  Three ways to share
them:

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
from ..kernels import index_inward


def face_slices(grid: np.ndarray) -> list[np.ndarray]:
    """The six faces of an (H, W, L) grid, each flattened in the kernel's order."""
    return [grid[:, :, 0], grid[:, :, -1], grid[:, 0, :], grid[:, -1, :], grid[0], grid[-1]]


def face_sizes(res) -> list[int]:
    L, W, H = res
    return [W * H, W * H, L * H, L * H, L * W, L * W]


# Below this |d[a]|, a sample that float32 rounds onto a block plane lies
# further than the global phase's t slack (1e-5 of the ray's length) before
# the vertex on that plane: past a tie.  Steeper lights send exit faces only.
GRAZING = 1e-2


def exit_faces(decomp: Decomposition, rank: int, light) -> list[int]:
    """Faces of `rank`'s domain through which `light` (a scene Light) can
    leave towards another domain, none on the volume's own bound.

    Point light: the light strictly on the inner side of the face's plane;
    a lower face whose plane holds the light is one too: light rays in that
    plane run along the face, their samples are this domain's (lower faces
    belong to the block), and the domain on the other side reads them there.
    Directional light d: the upper face where d[a] > 0, the lower face where
    d[a] <= 0 (rays in its plane, d[a] == 0, likewise).

    A point light is placed as the global phase sees it: its float32
    position (kernels.light_struct's) against the float32 bounds, each
    plane widened by the kernel's own slack (shadow_global.cl
    domain_factor), so that a light on a block plane in float32 but off it
    in float64 (0.3 against 3 * 0.1 = 0.30000000000000004) sends the face
    the other domain reads; it was not sent, and that domain's attenuation
    was dropped (an image off by 0.43).  A face sent in a near tie costs
    bytes only."""
    lo, hi = decomp.bounds(rank)
    b = decomp.blocks[rank]
    if not light.directional:
        p = index_inward(light.position, *b.volume_bounds(), b.spacing)
        lo, hi = np.asarray(lo).astype(np.float32), np.asarray(hi).astype(np.float32)
        slack = np.float32(1e-6) * (np.maximum(np.abs(lo), np.abs(hi)) + (hi - lo))
    out = []
    for a in range(3):
        if light.directional:
            down, up = light.direction[a] <= 0, light.direction[a] > 0
            # A light grazing the plane (0 < |d[a]| < GRAZING) enters the
            # block there too: float32 puts the last samples of a ray that
            # ends on the plane, 1e-7 short of it, on the face, and they are
            # this block's (MODEL.md 3); the other block's vertices on the
            # plane read them on this face (shadow_global.cl domain_factor).
            if 0 < abs(light.direction[a]) < GRAZING:
                down = up = True
        else:
            down, up = p[a] >= lo[a] - slack[a], p[a] < hi[a] + slack[a]
        if b.lo[a] > 0 and down:
            out.append(2 * a)
        if b.hi[a] < decomp.dims[a] - 1 and up:
            out.append(2 * a + 1)
    return out


@dataclass
class ExchangeResult:
    bounds: np.ndarray       # (P, 6) float32
    face_off: np.ndarray     # (nlights, P, 6) int32, -1 where a face was not sent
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


class _Collective:
    """Times one exchange: packing, the wait for the other ranks (a barrier
    before the collective), the collective itself."""

    def __init__(self, comm):
        self.comm, self.t0 = comm, time.perf_counter()

    def run(self, *calls):
        t_pack = time.perf_counter() - self.t0
        tw = time.perf_counter()
        self.comm.Barrier()
        self.wait = time.perf_counter() - tw
        t1 = time.perf_counter()
        for call in calls:
            call()
        self.seconds = t_pack + time.perf_counter() - t1


def face_exchange(comm, decomp: Decomposition, grids: np.ndarray, res, lights,
                  mode: str) -> ExchangeResult:
    """Share this rank's faces, every light's, with every rank (paper 3.2.2).
    `grids` is (nlights, H, W, L); `lights` the scene's Lights."""
    if mode not in _MODES:
        raise ValueError(f"unknown exchange mode {mode!r}")
    sizes = face_sizes(res)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    return _MODES[mode](comm, decomp, grids, res, lights, sizes, starts)


def _own_faces(grids) -> np.ndarray:
    """(nlights, N): every light's six faces, flattened in the kernel's order."""
    return np.stack([np.concatenate([f.ravel() for f in face_slices(g)]) for g in grids]
                    ).astype(np.float32)


def _allreduce(comm, decomp, grids, res, lights, sizes, starts) -> ExchangeResult:
    """The paper's: every rank fills its slot of P x (nlights N) values and of
    P x N x 3 positions, zeros elsewhere; MPI_Allreduce sums them."""
    from mpi4py import MPI
    P, me, nl, N = comm.size, comm.rank, len(grids), sum(sizes)
    c = _Collective(comm)
    vals = np.zeros((P, nl * N), dtype=np.float32)
    pos = np.zeros((P, N, 3), dtype=np.float32)
    bnd = np.zeros((P, 6), dtype=np.float32)
    vals[me] = _own_faces(grids).ravel()
    lo, hi = decomp.bounds(me)
    pos[me] = np.concatenate(_vertex_positions(lo, hi, res))
    bnd[me] = np.concatenate([lo, hi])
    c.run(*(lambda b=b: comm.Allreduce(MPI.IN_PLACE, b, op=MPI.SUM) for b in (vals, pos, bnd)))
    nbytes = vals.nbytes + pos.nbytes + bnd.nbytes
    face_off = (np.arange(P)[None, :, None] * (nl * N) + np.arange(nl)[:, None, None] * N
                + starts[None, None, :]).astype(np.int32)
    return ExchangeResult(bnd, face_off, vals.ravel(), nbytes, nbytes, c.seconds, c.wait)


def _allgather(comm, decomp, grids, res, lights, sizes, starts) -> ExchangeResult:
    """The paper's reviewer's: each rank's bounds and faces, gathered, no padding."""
    P, me, nl, N = comm.size, comm.rank, len(grids), sum(sizes)
    c = _Collective(comm)
    lo, hi = decomp.bounds(me)
    send = np.concatenate([np.concatenate([lo, hi]).astype(np.float32), _own_faces(grids).ravel()])
    recv = np.empty((P, 6 + nl * N), dtype=np.float32)
    c.run(lambda: comm.Allgather(send, recv))
    face_off = (np.arange(P)[None, :, None] * (6 + nl * N) + 6 + np.arange(nl)[:, None, None] * N
                + starts[None, None, :]).astype(np.int32)
    return ExchangeResult(recv[:, :6].copy(), face_off, recv.ravel(), send.nbytes,
                          send.nbytes * (P - 1), c.seconds, c.wait)


def _exit_faces(comm, decomp, grids, res, lights, sizes, starts) -> ExchangeResult:
    """Ours: only the faces through which each light leaves a domain; every rank
    knows every rank's from the decomposition and the lights (Allgatherv)."""
    from mpi4py import MPI
    P, me, nl = comm.size, comm.rank, len(grids)
    c = _Collective(comm)
    chosen = [[exit_faces(decomp, r, light) for light in lights] for r in range(P)]
    counts = np.array([sum(sizes[f] for per_light in chosen[r] for f in per_light)
                       for r in range(P)], dtype=np.int64)
    displs = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    own = [face_slices(g) for g in grids]
    parts = [own[l][f].ravel() for l in range(nl) for f in chosen[me][l]]
    send = np.concatenate(parts).astype(np.float32) if parts else np.zeros(0, np.float32)
    recv = np.empty(max(int(counts.sum()), 1), dtype=np.float32)
    face_off = np.full((nl, P, 6), -1, dtype=np.int32)
    for r in range(P):
        o = int(displs[r])
        for l in range(nl):
            for f in chosen[r][l]:
                face_off[l, r, f] = o
                o += sizes[f]
    c.run(lambda: comm.Allgatherv(send, [recv, (counts, displs), MPI.FLOAT]))
    return ExchangeResult(_bounds_table(decomp), face_off, recv, send.nbytes,
                          int(counts.sum() - counts[me]) * 4, c.seconds, c.wait)


_MODES = {"allreduce": _allreduce, "allgather": _allgather, "exit-faces": _exit_faces}
