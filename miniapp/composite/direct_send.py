"""Direct-send compositing (paper 3.3.2; Eilemann & Pajarola).

The image is cut into P horizontal tiles; every rank sends the part of its
partial image that falls in tile t to rank t, which composites the pieces
front to back in the blocks' visibility order (exact for a grid of boxes, see
Decomposition.visibility_order) and the tiles are gathered at the root.
Premultiplied "over": C = C_front + (1 - A_front) C_back.
"""

from __future__ import annotations

import time

import numpy as np

from .image import CompositeResult, over, tile_rows


def direct_send(comm, rect, partial: np.ndarray, order: list[int], width: int, height: int,
                root: int = 0) -> CompositeResult:
    """Composite every rank's partial image over its screen rectangle `rect`
    (x, y, w, h) into the full image at `root`."""
    P, me = comm.size, comm.rank
    t0 = time.perf_counter()
    tiles = tile_rows(height, P)
    # The first collective of the phase: here a rank waits for the slowest
    # renderer, so its time counts as waiting, not as compositing work.
    tw = time.perf_counter()
    rects = comm.allgather(tuple(int(v) for v in rect))
    wait = time.perf_counter() - tw
    sent = recv_bytes = 0
    x, y, w, h = rect
    # Post receives for my tile from every rank whose rectangle meets it.
    ty0, ty1 = tiles[me]
    pieces, reqs = {}, []
    for r, (rx, ry, rw, rh) in enumerate(rects):
        y0, y1 = max(ry, ty0), min(ry + rh, ty1)
        if rw == 0 or y1 <= y0:
            continue
        if r == me:
            pieces[r] = partial[y0 - y:y1 - y]
            continue
        buf = np.empty((y1 - y0, rw, 4), dtype=np.float32)
        pieces[r] = buf
        reqs.append(comm.Irecv(buf, source=r, tag=7))
        recv_bytes += buf.nbytes
    for t, (a, b) in enumerate(tiles):
        y0, y1 = max(y, a), min(y + h, b)
        if t == me or w == 0 or y1 <= y0:
            continue
        part = np.ascontiguousarray(partial[y0 - y:y1 - y])
        reqs.append(comm.Isend(part, dest=t, tag=7))
        sent += part.nbytes
    from mpi4py import MPI
    tw = time.perf_counter()
    MPI.Request.Waitall(reqs)
    wait += time.perf_counter() - tw
    tile = np.zeros((ty1 - ty0, width, 4), dtype=np.float32)
    for r in reversed(order):       # back to front: each piece goes over the tile
        if r not in pieces:
            continue
        rx, ry, rw, _ = rects[r]
        p = pieces[r]
        y0 = max(ry, ty0) - ty0
        view = tile[y0:y0 + p.shape[0], rx:rx + rw]
        view[:] = over(p.copy(), view)
    # Gather the tiles at the root.
    counts = [(b - a) * width * 4 for a, b in tiles]
    image = np.empty((height, width, 4), dtype=np.float32) if me == root else None
    comm.Gatherv(tile, [image, counts] if me == root else None, root=root)
    seconds = time.perf_counter() - t0 - wait
    if me == root:
        recv_bytes += sum(counts[r] * 4 for r in range(P) if r != root)
    else:
        sent += tile.nbytes
    return CompositeResult(image, seconds, wait, sent, recv_bytes)
