"""Compositing in rounds over the visibility order: what direct send, binary
swap and radix-k share (each module gives only its schedule).

1. Every rank crops its partial image to the pixels that are not
   transparent (image.opaque_bounds) and the rectangles are allgathered (the
   phase's one collective: its time is the wait for the slowest renderer).
   A rank whose rectangle is empty (its block is outside the view, or
   transparent under the transfer function) takes no further part.
2. The others are *positions* 0 .. n-1 in the blocks' front-to-back
   visibility order (position i is rank active[i]).  Every group below is a
   contiguous range of positions, and "over" of contiguous ranges is
   associative, so a group's result is exactly the composite of the blocks
   it covers (Decomposition.visibility_order is exact for a grid of boxes).
3. Fold: where the schedule takes m < n positions, the first n - m pairs
   (2i, 2i + 1) are merged first, 2i + 1 sending its whole image to 2i (the
   remainder fold of IceT and miniGraphics); m participants remain, in order.
4. Rounds with factors f_0, f_1, ... (product m): in round s the groups are
   the participants that differ only in mixed-radix digit s; they all hold
   the same region, cut it into f_s strips (image.split), member d keeps
   strip d and gets it from the f_s - 1 others, composites the pieces back
   to front (member f_s - 1 first, the premultiplied "over" of image.py) and
   holds the bounding rectangle of what it got.  Direct send is one round
   of all m = n; binary swap rounds of 2; radix-k rounds of up to k.
5. Every participant sends its final strip to the root, which places them.

Every message is sparse (image.encode: only the sender's rectangle within
the receiver's strip, and within it the pixels that are not transparent);
every rank works out every participant's rectangles from the allgathered
ones, so a receiver knows which messages come and no empty one is sent.
Pixel arithmetic: each round composites back to front from zero, as direct
send does; with one round the image is bit for bit direct send's.  With
more rounds "over" is associated differently (((a over b) over (c over d))
for a over (b over (c over d))): the same value to float rounding, see
docs/numerics.md.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from .image import (CompositeResult, Rect, bounding, crop, decode, encode, intersect,
                    is_empty, opaque_bounds, over, split)

# (n positions) -> (m participants after the fold, factors with product m)
Schedule = Callable[[int], tuple[int, list[int]]]

_FOLD, _GATHER, _ROUND = 90, 91, 100


class _Traffic:
    """This rank's messages: sparse sends and receives, their bytes and waits."""

    def __init__(self, comm):
        from mpi4py import MPI
        self.MPI, self.comm = MPI, comm
        self.bytes_sent = self.bytes_recv = self.messages = 0
        self.wait = 0.0
        self._reqs, self._bufs = [], []

    def send(self, data: np.ndarray, dest: int, tag: int) -> None:
        msg = encode(data)
        self._bufs.append(msg)
        self._reqs.append(self.comm.Isend(msg, dest=dest, tag=tag))
        self.bytes_sent += msg.nbytes
        self.messages += 1

    def recv(self, source: int, tag: int, rect: Rect) -> np.ndarray:
        status = self.MPI.Status()
        tw = time.perf_counter()
        self.comm.Probe(source=source, tag=tag, status=status)
        self.wait += time.perf_counter() - tw
        buf = np.empty(status.Get_count(self.MPI.FLOAT), dtype=np.float32)
        self.comm.Recv(buf, source=source, tag=tag)
        self.bytes_recv += buf.nbytes
        return decode(buf, rect[3], rect[2])

    def finish(self) -> None:
        tw = time.perf_counter()
        self.MPI.Request.Waitall(self._reqs)
        self.wait += time.perf_counter() - tw
        self._reqs, self._bufs = [], []


def _composite(target: Rect, pieces: list[tuple[Rect, np.ndarray]]) -> np.ndarray:
    """The pieces (front to back) over a transparent image of `target`."""
    out = np.zeros((target[3], target[2], 4), dtype=np.float32)
    for r, p in reversed(pieces):       # back to front: each piece goes over
        view = crop(out, target, r)
        view[:] = over(p.copy(), view)
    return out


def composite_in_rounds(comm, rect, partial: np.ndarray, order: list[int], width: int,
                        height: int, schedule: Schedule, root: int = 0) -> CompositeResult:
    """Composite every rank's partial image over its screen rectangle `rect`
    (x, y, w, h) in the blocks' visibility `order` into the full image at
    `root`, in the rounds that `schedule` gives (see the module's doc)."""
    me = comm.rank
    t0 = time.perf_counter()
    rect = tuple(int(v) for v in rect)
    own = opaque_bounds(rect, partial)
    traffic = _Traffic(comm)
    tw = time.perf_counter()
    rects = [tuple(r) for r in comm.allgather(own)]
    traffic.wait += time.perf_counter() - tw

    active = [r for r in order if not is_empty(rects[r])]
    n = len(active)
    m, factors = schedule(n) if n else (0, [])
    # Every participant's rank, rectangle and region (the same on every rank);
    # `data` only for this rank's own.
    data = crop(partial, rect, own) if not is_empty(own) else None
    fold = n - m
    ranks = [active[2 * i] for i in range(fold)] + active[2 * fold:]
    held = [rects[active[2 * i]] for i in range(fold)] + [rects[r] for r in active[2 * fold:]]
    for i in range(fold):
        a, b = active[2 * i], active[2 * i + 1]
        both = bounding((rects[a], rects[b]))
        if me == b:
            traffic.send(data, a, _FOLD)
            data = None
        elif me == a:
            data = _composite(both, [(rects[a], data),
                                     (rects[b], traffic.recv(b, _FOLD, rects[b]))])
        held[i] = both
    traffic.finish()
    region = [bounding(held)] * m
    mine = ranks.index(me) if me in ranks else None

    stride = 1
    for s, f in enumerate(factors):
        new_held, new_region = list(held), list(region)
        for j in range(m):
            d = (j // stride) % f
            members = [j + (e - d) * stride for e in range(f)]
            strip = split(region[j], f)[d]
            new_region[j] = strip
            new_held[j] = bounding(intersect(held[q], strip) for q in members)
        if mine is not None:
            d = (mine // stride) % f
            members = [mine + (e - d) * stride for e in range(f)]
            strips = split(region[mine], f)
            for e, q in enumerate(members):        # my piece of every other strip
                sub = intersect(held[mine], strips[e])
                if q != mine and not is_empty(sub):
                    traffic.send(crop(data, held[mine], sub), ranks[q], _ROUND + s)
            pieces = []
            for e, q in enumerate(members):        # front to back
                sub = intersect(held[q], strips[d])
                if is_empty(sub):
                    continue
                pieces.append((sub, crop(data, held[mine], sub) if q == mine
                               else traffic.recv(ranks[q], _ROUND + s, sub)))
            data = _composite(new_held[mine], pieces) if pieces else None
            traffic.finish()
        held, region = new_held, new_region
        stride *= f

    image = _gather_strips(traffic, me, root, mine, ranks, held, data, width, height)
    seconds = time.perf_counter() - t0 - traffic.wait
    return CompositeResult(image, seconds, traffic.wait, traffic.bytes_sent, traffic.bytes_recv,
                           traffic.messages)


def _gather_strips(traffic, me, root, mine, ranks, held, data, width, height):
    """The final strips to the root; the image there, None elsewhere."""
    image = None
    if mine is not None and me != root and not is_empty(held[mine]):
        traffic.send(data, root, _GATHER)
    if me == root:
        image = np.zeros((height, width, 4), dtype=np.float32)
        for j in range(len(ranks)):
            if is_empty(held[j]):
                continue
            piece = data if ranks[j] == me else traffic.recv(ranks[j], _GATHER, held[j])
            crop(image, (0, 0, width, height), held[j])[:] = piece
    traffic.finish()
    return image


__all__ = ["Schedule", "composite_in_rounds"]
