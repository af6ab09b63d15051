"""Block decomposition of the global vertex grid (paper section 3.2).

The volume's cells are split into a BX x BY x BZ grid of axis-aligned blocks.
A block that owns cells [c0, c1) along an axis holds the vertices c0..c1
(inclusive), so neighbouring blocks share one vertex plane and trilinear
sampling inside a block needs nothing beyond it; central differences (phong)
need one ghost vertex more on each side that is not a global bound.

`decompose` splits a volume into a block count; `from_extents` takes the
blocks a simulation already has (in situ: VTK-style extents, one per rank).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace

import numpy as np

from .errors import DecompositionError


def split_axis(n_vertices: int, nblocks: int) -> list[tuple[int, int]]:
    """Cells [0, n_vertices-1) split into nblocks near-equal runs (c0, c1)."""
    ncells = n_vertices - 1
    if nblocks < 1:
        raise DecompositionError(f"need at least 1 block per axis, got {nblocks}")
    if nblocks > ncells:
        raise DecompositionError(
            f"{nblocks} blocks along an axis of {n_vertices} vertices ({ncells} cells): "
            "each block needs at least one cell")
    edges = [(ncells * i) // nblocks for i in range(nblocks + 1)]
    return [(edges[i], edges[i + 1]) for i in range(nblocks)]


def factor_blocks(nranks: int, dims: tuple[int, int, int]) -> tuple[int, int, int]:
    """Near-cubic blocks: the factorisation bx*by*bz = nranks whose blocks are
    closest to cubes (smallest largest-to-smallest cell-count ratio), that fits."""
    if nranks < 1:
        raise DecompositionError(f"need at least one rank, got {nranks}")
    cells = [d - 1 for d in dims]
    best = None
    for bx in range(1, nranks + 1):
        if nranks % bx:
            continue
        for by in range(1, nranks // bx + 1):
            if (nranks // bx) % by:
                continue
            bz = nranks // (bx * by)
            b = (bx, by, bz)
            if any(n > c for n, c in zip(b, cells)):
                continue
            sizes = [c / n for c, n in zip(cells, b)]
            # Ties: the lexicographically smallest tuple, so the choice is stable.
            score = (round(max(sizes) / min(sizes), 9), b)
            if best is None or score < best[0]:
                best = (score, b)
    if best is None:
        raise DecompositionError(
            f"{nranks} ranks cannot be arranged as blocks of at least one cell "
            f"in a {dims[0]}x{dims[1]}x{dims[2]} volume")
    return best[1]


@dataclass(frozen=True)
class Block:
    """One rank's part of the volume: the vertices it owns, the vertices it
    holds (one ghost layer more where it has a neighbour), the global grid's
    geometry, and, once a volume source has read them, the held values."""
    rank: int
    index: tuple[int, int, int]          # position in the block grid
    lo: tuple[int, int, int]             # first owned vertex (x, y, z)
    hi: tuple[int, int, int]             # last owned vertex, inclusive
    ghost_lo: tuple[int, int, int]       # first vertex held (with the ghost layer)
    ghost_hi: tuple[int, int, int]       # last vertex held, inclusive
    dims: tuple[int, int, int]           # the global grid's vertices (x, y, z)
    origin: tuple[float, float, float]
    spacing: tuple[float, float, float]
    values: np.ndarray | None = field(default=None, compare=False, repr=False)

    @classmethod
    def whole(cls, dims, origin, spacing, values=None) -> "Block":
        """The whole volume as one block (one rank, or `exact`'s light marches)."""
        last = tuple(int(d) - 1 for d in dims)
        b = cls(0, (0, 0, 0), (0, 0, 0), last, (0, 0, 0), last, tuple(int(d) for d in dims),
                tuple(map(float, origin)), tuple(map(float, spacing)))
        return b if values is None else b.with_values(values)

    @property
    def read_shape(self) -> tuple[int, int, int]:
        """numpy shape (nz, ny, nx) of the vertices held, ghosts included."""
        return tuple(self.ghost_hi[a] - self.ghost_lo[a] + 1 for a in (2, 1, 0))

    @property
    def held(self) -> tuple[int, int, int]:
        """Vertices held per axis (x, y, z)."""
        return self.read_shape[::-1]

    def with_values(self, values: np.ndarray) -> "Block":
        v = np.ascontiguousarray(values, dtype=np.float32)
        if v.shape != self.read_shape:
            raise DecompositionError(f"block {self.index}: values of shape {v.shape}, "
                                     f"but it holds {self.read_shape} (nz, ny, nx)")
        return replace(self, values=v)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space box [lo, hi] of the owned domain."""
        o, s = np.asarray(self.origin), np.asarray(self.spacing)
        return o + np.asarray(self.lo) * s, o + np.asarray(self.hi) * s

    def volume_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space box of the whole volume (every block's, the same)."""
        o, s = np.asarray(self.origin), np.asarray(self.spacing)
        return o, o + (np.asarray(self.dims) - 1) * s

    def closed(self) -> tuple[int, int, int]:
        """1 where the upper face is a global bound (samples on it are kept)."""
        return tuple(int(self.hi[a] == self.dims[a] - 1) for a in range(3))

    def owned_values(self) -> np.ndarray:
        """A view of the owned vertices of the held values."""
        g = self.ghost_lo
        return self.values[self.lo[2] - g[2]:self.hi[2] - g[2] + 1,
                           self.lo[1] - g[1]:self.hi[1] - g[1] + 1,
                           self.lo[0] - g[0]:self.hi[0] - g[0] + 1]

    def cut(self, block: "Block") -> "Block":
        """`block` with its held values sliced from this block's (which holds them)."""
        g, o = block.ghost_lo, self.ghost_lo
        return block.with_values(self.values[g[2] - o[2]:block.ghost_hi[2] - o[2] + 1,
                                             g[1] - o[1]:block.ghost_hi[1] - o[1] + 1,
                                             g[0] - o[0]:block.ghost_hi[0] - o[0] + 1])


@dataclass(frozen=True)
class Decomposition:
    dims: tuple[int, int, int]
    blocks_per_axis: tuple[int, int, int]
    blocks: tuple[Block, ...]            # indexed by rank
    origin: tuple[float, float, float]
    spacing: tuple[float, float, float]

    @property
    def nblocks(self) -> int:
        return len(self.blocks)

    def bounds(self, rank: int) -> tuple[np.ndarray, np.ndarray]:
        """World-space box [lo, hi] of a rank's domain."""
        return self.blocks[rank].bounds()

    def visibility_order(self, eye) -> list[int]:
        """Front-to-back order of the blocks for a camera at `eye`.

        Exact for a grid of boxes, camera inside or outside: along any ray the
        block index on each axis moves monotonically away from the camera's
        slab, so the sum over axes of |block index - camera slab| strictly
        grows along the ray; sorting by it never puts an occluder behind.
        """
        # The camera in global vertex-index units, with the kernels' own float32
        # arithmetic (cl/common.h world_to_index and owns(): lower faces belong
        # to the block): a camera on a block face then puts first the block
        # that holds the sample at the eye (t = 0), which every ray starts with.
        # Either block would be a valid order for the boxes themselves; only
        # the owner of that sample keeps the image equal to one rank's.
        eye = np.asarray(eye, dtype=np.float64).astype(np.float32)
        o = np.asarray(self.origin, dtype=np.float32)
        inv = (1.0 / np.asarray(self.spacing, dtype=np.float64)).astype(np.float32)
        g = (eye - o) * inv
        slab = []
        for a in range(3):
            starts = np.array(sorted({b.lo[a] for b in self.blocks}), dtype=np.float32)
            slab.append(int(np.searchsorted(starts, g[a], side="right")) - 1)
        # Ties: by block index (z, y, x), which is rank order for `decompose`'s
        # blocks; so the order, and the image's rounding, do not depend on
        # which rank holds which block (from_extents takes any mapping).
        def key(r):
            idx = self.blocks[r].index
            return (sum(abs(idx[a] - min(max(slab[a], 0), self.blocks_per_axis[a] - 1))
                        for a in range(3)), idx[::-1])
        return sorted(range(self.nblocks), key=key)


def decompose(dims, nranks: int, origin, spacing, blocks=None, ghost: int = 1) -> Decomposition:
    """Split a volume of `dims` (nx, ny, nz) vertices among `nranks` ranks."""
    dims = tuple(int(d) for d in dims)
    origin, spacing = tuple(map(float, origin)), tuple(map(float, spacing))
    if blocks is None:
        blocks = factor_blocks(nranks, dims)
    blocks = tuple(int(b) for b in blocks)
    if int(np.prod(blocks)) != nranks:
        raise DecompositionError(
            f"--blocks {blocks[0]} {blocks[1]} {blocks[2]} makes {int(np.prod(blocks))} blocks "
            f"for {nranks} ranks")
    runs = []
    for a in range(3):
        try:
            runs.append(split_axis(dims[a], blocks[a]))
        except DecompositionError as e:
            raise DecompositionError(f"axis {'xyz'[a]}: {e}") from None
    out = []
    for rank, (k, j, i) in enumerate(itertools.product(*(range(b) for b in blocks[::-1]))):
        idx = (i, j, k)
        lo = tuple(runs[a][idx[a]][0] for a in range(3))
        hi = tuple(runs[a][idx[a]][1] for a in range(3))
        glo = tuple(max(lo[a] - ghost, 0) for a in range(3))
        ghi = tuple(min(hi[a] + ghost, dims[a] - 1) for a in range(3))
        out.append(Block(rank, idx, lo, hi, glo, ghi, dims, origin, spacing))
    return Decomposition(dims, blocks, tuple(out), origin, spacing)


def _show_extent(e) -> str:
    return f"x {e[0]}..{e[1]}, y {e[2]}..{e[3]}, z {e[4]}..{e[5]}"


def from_extents(extents, origin, spacing, ghost: int = 1) -> Decomposition:
    """The decomposition that a simulation's blocks already form (in situ).

    ``extents[r]`` is rank r's block, ``(x0, x1, y0, y1, z0, z1)``: global
    vertex indices, inclusive (VTK's convention), neighbouring blocks
    sharing their boundary plane.  The blocks must tile a box as a grid of
    boxes: no gap, no overlap, every block between neighbouring planes of
    the grid on every axis.  A whole extent that does not start at vertex 0
    is moved there, and ``origin`` with it (world positions are kept:
    vertex i of the simulation's grid lies at origin + i * spacing)."""
    origin, spacing = tuple(map(float, origin)), tuple(map(float, spacing))
    ext = _check_extents(extents)
    lo, hi = ext[:, 0::2], ext[:, 1::2]                     # (P, 3) each, x y z
    _check_no_overlap(ext, lo, hi)
    start, end = lo.min(axis=0), hi.max(axis=0)
    cells = np.prod(hi - lo, axis=1, dtype=np.int64)
    box = int(np.prod(end - start, dtype=np.int64))
    if int(cells.sum()) != box:
        raise DecompositionError(
            f"extents: the {len(ext)} blocks leave a gap: they hold {int(cells.sum())} of the "
            f"{box} cells of x {start[0]}..{end[0]}, y {start[1]}..{end[1]}, "
            f"z {start[2]}..{end[2]}{_first_gap(lo, hi)} "
            "(neighbouring blocks share their boundary plane)")
    planes = [np.unique(np.concatenate([lo[:, a], hi[:, a]])) for a in range(3)]
    index = np.zeros_like(lo)
    for r in range(len(ext)):
        for a in range(3):
            i = int(np.searchsorted(planes[a], lo[r, a]))
            if planes[a][i + 1] != hi[r, a]:
                raise DecompositionError(
                    f"extents: the blocks do not form a grid of boxes: rank {r}'s block "
                    f"({_show_extent(ext[r])}) spans the plane {'xyz'[a]} = "
                    f"{int(planes[a][i + 1])}, where other blocks end")
            index[r, a] = i
    # The grid's first vertex is vertex 0 of the decomposition.
    origin = tuple(o + int(s0) * s for o, s0, s in zip(origin, start, spacing))
    lo, hi, dims = lo - start, hi - start, tuple(int(n) for n in end - start + 1)
    out = []
    for r in range(len(ext)):
        glo = tuple(max(int(lo[r, a]) - ghost, 0) for a in range(3))
        ghi = tuple(min(int(hi[r, a]) + ghost, dims[a] - 1) for a in range(3))
        out.append(Block(r, tuple(map(int, index[r])), tuple(map(int, lo[r])),
                         tuple(map(int, hi[r])), glo, ghi, dims, origin, spacing))
    return Decomposition(dims, tuple(len(p) - 1 for p in planes), tuple(out), origin, spacing)


def _check_extents(extents) -> np.ndarray:
    """(P, 6) int64, every extent six integers with at least one cell an axis."""
    out = []
    for r, e in enumerate(extents):
        try:
            v = [int(x) for x in e]
            ok = len(v) == 6 and all(int(x) == x for x in e)
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise DecompositionError(f"extent of rank {r}: must be six integers "
                                     f"(x0, x1, y0, y1, z0, z1), got {e!r}")
        for a in range(3):
            if v[2 * a + 1] <= v[2 * a]:           # any start: VTK's extents may be < 0
                raise DecompositionError(
                    f"extent of rank {r}: {'xyz'[a]} {v[2 * a]}..{v[2 * a + 1]} must satisfy "
                    f"{'xyz'[a]}0 < {'xyz'[a]}1 (at least one cell), got {tuple(v)}")
        out.append(v)
    if not out:
        raise DecompositionError("extents: no block")
    return np.asarray(out, dtype=np.int64)


def _check_no_overlap(ext: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
    """Two blocks overlap where their cells do: sharing a plane is not overlap."""
    for r in range(len(ext) - 1):
        a0, a1 = np.maximum(lo[r], lo[r + 1:]), np.minimum(hi[r], hi[r + 1:])
        hit = np.flatnonzero(np.all(a0 < a1, axis=1))
        if hit.size:
            s = r + 1 + int(hit[0])
            c0, c1 = a0[hit[0]], a1[hit[0]]
            raise DecompositionError(
                f"extents: rank {r}'s block ({_show_extent(ext[r])}) and rank {s}'s "
                f"({_show_extent(ext[s])}) overlap in x {c0[0]}..{c1[0]}, y {c0[1]}..{c1[1]}, "
                f"z {c0[2]}..{c1[2]} (neighbouring blocks share only their boundary plane)")


def _first_gap(lo: np.ndarray, hi: np.ndarray, limit: int = 1 << 21) -> str:
    """"; no block holds the cells x a..b, ...": the first cell of the planes'
    grid that no block holds (empty when that grid is too large to mark)."""
    planes = [np.unique(np.concatenate([lo[:, a], hi[:, a]])) for a in range(3)]
    n = [len(p) - 1 for p in planes]
    if int(np.prod(n, dtype=np.int64)) > limit:
        return ""
    held = np.zeros(n[::-1], dtype=bool)
    for r in range(len(lo)):
        i = [np.searchsorted(planes[a], (lo[r, a], hi[r, a])) for a in range(3)]
        held[i[2][0]:i[2][1], i[1][0]:i[1][1], i[0][0]:i[0][1]] = True
    k, j, i = (int(x[0]) for x in np.nonzero(~held))
    return (f"; no block holds the cells x {planes[0][i]}..{planes[0][i + 1]}, "
            f"y {planes[1][j]}..{planes[1][j + 1]}, z {planes[2][k]}..{planes[2][k + 1]}")
