"""Block decomposition (paper 3.2): tiling, ghosts, errors, visibility order.

No MPI here: decompose() is pure.  The visibility order is held against brute
force: many random rays cast from the eye, the order in which each ray meets
the blocks recorded, and no pair of blocks may be inverted.
"""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest

try:
    import miniapp  # noqa: F401
except ImportError:  # plain `pytest` from elsewhere: the repository root is ours
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from miniapp.decomposition import decompose, factor_blocks, split_axis
from miniapp.errors import DecompositionError
from miniapp.shadow import block_grid_tables

RANKS = [1, 2, 3, 4, 5, 6, 7, 8, 12]
DIMS = [(32, 32, 32), (24, 40, 17), (64, 9, 33)]


# ---------------------------------------------------------------------------
# split_axis


@pytest.mark.parametrize("n", [2, 3, 5, 17, 32, 33])
@pytest.mark.parametrize("nb", [1, 2, 3, 4, 5, 7, 8, 12])
def test_split_axis_tiles_cells(n, nb):
    ncells = n - 1
    if nb > ncells:
        with pytest.raises(DecompositionError, match="at least one cell"):
            split_axis(n, nb)
        return
    runs = split_axis(n, nb)
    assert len(runs) == nb
    assert runs[0][0] == 0 and runs[-1][1] == ncells
    for (a0, a1), (b0, b1) in zip(runs, runs[1:]):
        assert a1 == b0                       # contiguous: no gap, no overlap
    sizes = [c1 - c0 for c0, c1 in runs]
    assert min(sizes) >= 1
    assert max(sizes) - min(sizes) <= 1       # near-equal


def test_split_axis_rejects_zero_blocks():
    with pytest.raises(DecompositionError):
        split_axis(10, 0)


# ---------------------------------------------------------------------------
# factor_blocks


def _score(b, dims):
    sizes = [(d - 1) / n for d, n in zip(dims, b)]
    return max(sizes) / min(sizes)


@pytest.mark.parametrize("dims", DIMS)
@pytest.mark.parametrize("P", RANKS)
def test_factor_blocks_is_best_fitting_factorisation(P, dims):
    b = factor_blocks(P, dims)
    assert int(np.prod(b)) == P
    assert all(n <= d - 1 for n, d in zip(b, dims))
    # No fitting factorisation has blocks closer to cubes.
    best = min(_score(c, dims) for c in itertools.product(range(1, P + 1), repeat=3)
               if int(np.prod(c)) == P and all(n <= d - 1 for n, d in zip(c, dims)))
    assert _score(b, dims) <= best * (1 + 1e-9)


def test_factor_blocks_examples():
    assert factor_blocks(1, (32, 32, 32)) == (1, 1, 1)
    assert factor_blocks(8, (32, 32, 32)) == (2, 2, 2)
    assert sorted(factor_blocks(4, (32, 32, 32))) == [1, 2, 2]
    assert sorted(factor_blocks(12, (32, 32, 32))) == [2, 2, 3]
    for p in (3, 5, 7):       # primes: one axis only
        assert sorted(factor_blocks(p, (32, 32, 32))) == [1, 1, p]
    # A thin volume: the blocks go along the long axes.
    assert factor_blocks(4, (33, 33, 2)) == (2, 2, 1)
    assert factor_blocks(7, (2, 2, 9))[2] == 7


@pytest.mark.parametrize("P,dims", [(7, (4, 4, 4)), (5, (3, 5, 2)), (9, (3, 3, 3)),
                                    (2, (2, 2, 2))])
def test_factor_blocks_too_many_ranks(P, dims):
    # 7 is prime: 7 cells along one axis (there are 3); 9 needs two axes of 3
    # cells (there are 2); 2 blocks need 2 cells along an axis (there is 1).
    with pytest.raises(DecompositionError, match="cannot be arranged"):
        factor_blocks(P, dims)


def test_factor_blocks_rejects_zero_ranks():
    with pytest.raises(DecompositionError):
        factor_blocks(0, (8, 8, 8))


# ---------------------------------------------------------------------------
# decompose: tiling, indices, ghosts


def _check_decomposition(d, dims, P, ghost=1):
    B = d.blocks_per_axis
    assert d.nblocks == P == int(np.prod(B))
    assert d.dims == tuple(dims)
    # Every cell owned by exactly one block.
    owner = np.full(tuple(n - 1 for n in dims[::-1]), -1, dtype=np.int64)
    seen_index = set()
    for r, b in enumerate(d.blocks):
        assert b.rank == r
        assert all(0 <= b.index[a] < B[a] for a in range(3))
        # Ranks numbered x fastest, then y, then z.
        i, j, k = b.index
        assert r == i + B[0] * (j + B[1] * k)
        seen_index.add(b.index)
        for a in range(3):
            assert 0 <= b.lo[a] < b.hi[a] <= dims[a] - 1
        cells = owner[b.lo[2]:b.hi[2], b.lo[1]:b.hi[1], b.lo[0]:b.hi[0]]
        assert (cells == -1).all(), "blocks overlap"
        cells[...] = r
        # Ghosts: one more vertex on every side that is not a global bound.
        for a in range(3):
            assert b.ghost_lo[a] == (b.lo[a] - ghost if b.lo[a] > 0 else 0)
            assert b.ghost_hi[a] == (b.hi[a] + ghost if b.hi[a] < dims[a] - 1 else dims[a] - 1)
        assert b.read_shape == tuple(b.ghost_hi[a] - b.ghost_lo[a] + 1 for a in (2, 1, 0))
        # Neighbours along an axis share one vertex plane.
        for a in range(3):
            if b.index[a] + 1 < B[a]:
                nidx = list(b.index)
                nidx[a] += 1
                nb = d.blocks[nidx[0] + B[0] * (nidx[1] + B[1] * nidx[2])]
                assert nb.lo[a] == b.hi[a]
                assert all(nb.lo[c] == b.lo[c] and nb.hi[c] == b.hi[c] for c in range(3) if c != a)
        # Upper faces closed exactly on the global bound.
        assert d.blocks[r].closed() == tuple(int(b.hi[a] == dims[a] - 1) for a in range(3))
    assert (owner >= 0).all(), "cells left unowned"
    assert len(seen_index) == P
    # Bounds in world space.
    o, s = np.asarray(d.origin), np.asarray(d.spacing)
    for r, b in enumerate(d.blocks):
        lo, hi = d.bounds(r)
        np.testing.assert_allclose(lo, o + np.asarray(b.lo) * s)
        np.testing.assert_allclose(hi, o + np.asarray(b.hi) * s)
    # The block-walk tables agree with the blocks.
    rank_of, planes = block_grid_tables(d)
    assert sorted(rank_of.tolist()) == list(range(P))
    for b in d.blocks:
        i, j, k = b.index
        assert rank_of[i + B[0] * (j + B[1] * k)] == b.rank
    assert planes.size == sum(B) + 3


@pytest.mark.parametrize("dims", DIMS)
@pytest.mark.parametrize("P", RANKS)
def test_decompose_tiles_cells(P, dims):
    d = decompose(dims, P, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    assert d.blocks_per_axis == factor_blocks(P, dims)
    _check_decomposition(d, dims, P)


@pytest.mark.parametrize("blocks", [(1, 1, 4), (4, 1, 1), (1, 3, 1), (2, 1, 3), (3, 2, 2),
                                    (1, 1, 1), (5, 1, 1), (1, 7, 1)])
def test_decompose_forced_blocks(blocks):
    dims = (9, 33, 5)
    P = int(np.prod(blocks))
    if any(n > d - 1 for n, d in zip(blocks, dims)):
        with pytest.raises(DecompositionError):
            decompose(dims, P, (0, 0, 0), (1, 1, 1), blocks)
        return
    d = decompose(dims, P, (-1.0, 2.0, 0.5), (0.5, 1.0, 2.0), blocks)
    assert d.blocks_per_axis == blocks
    _check_decomposition(d, dims, P)


def test_decompose_thin_forced_along_z():
    # 5 vertices = 4 cells along z: 4 blocks of one cell each, 5 is one too many.
    d = decompose((24, 24, 5), 4, (0, 0, 0), (1, 1, 1), (1, 1, 4))
    assert [(b.lo[2], b.hi[2]) for b in d.blocks] == [(0, 1), (1, 2), (2, 3), (3, 4)]
    assert [(b.ghost_lo[2], b.ghost_hi[2]) for b in d.blocks] == [(0, 2), (0, 3), (1, 4), (2, 4)]
    with pytest.raises(DecompositionError, match="axis z"):
        decompose((24, 24, 5), 5, (0, 0, 0), (1, 1, 1), (1, 1, 5))


@pytest.mark.parametrize("blocks,P", [((1, 1, 3), 4), ((2, 2, 2), 4), ((1, 1, 1), 2)])
def test_decompose_blocks_must_match_ranks(blocks, P):
    with pytest.raises(DecompositionError, match="blocks"):
        decompose((16, 16, 16), P, (0, 0, 0), (1, 1, 1), blocks)


@pytest.mark.parametrize("P,dims", [(8, (2, 2, 2)), (40, (4, 4, 4)), (3, (2, 3, 2))])
def test_decompose_more_blocks_than_cells(P, dims):
    with pytest.raises(DecompositionError):
        decompose(dims, P, (0, 0, 0), (1, 1, 1))


# ---------------------------------------------------------------------------
# visibility_order against brute force


def _ray_box(o, D, lo, hi):
    """Slab test of rays o + t D (D: (n, 3)) against [lo, hi]: (t_in, t_out),
    t_in clamped to 0 (the rays start at the eye)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / D
        t0 = (lo - o) * inv
        t1 = (hi - o) * inv
    tmin = np.nanmax(np.minimum(t0, t1), axis=1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=1)
    return np.maximum(tmin, 0.0), tmax


def _brute_force_pairs(d, eye, nrays, rng, targets=None):
    """Pairs (a, b): some ray from the eye crosses a (over a positive length) before b."""
    eye = np.asarray(eye, float)
    D = rng.normal(size=(nrays, 3))
    if targets is not None:        # aim half of the rays at the volume
        D[: nrays // 2] = targets[rng.integers(0, len(targets), nrays // 2)] - eye
        D[: nrays // 2] += rng.normal(scale=0.3, size=(nrays // 2, 3))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    P = d.nblocks
    tin = np.empty((P, nrays))
    tout = np.empty((P, nrays))
    for r in range(P):
        lo, hi = d.bounds(r)
        tin[r], tout[r] = _ray_box(eye, D, lo, hi)
    scale = float(np.max(np.abs(np.asarray(d.spacing)) * np.asarray(d.dims)))
    meets = tout - tin > 1e-7 * scale
    pairs = set()
    hits = 0
    for n in range(nrays):
        met = np.flatnonzero(meets[:, n])
        if met.size < 2:
            hits += met.size
            continue
        hits += met.size
        seq = met[np.argsort(tin[met, n], kind="stable")]
        for ia in range(len(seq)):
            for ib in range(ia + 1, len(seq)):
                a, b = int(seq[ia]), int(seq[ib])
                # A genuine "a before b": a's crossing ends no later than b's begins.
                if tout[a, n] <= tin[b, n] + 1e-9 * scale:
                    pairs.add((a, b))
    return pairs, hits


def _block_points(d):
    """Centres, corners and face centres of the blocks (ray targets)."""
    pts = []
    for r in range(d.nblocks):
        lo, hi = d.bounds(r)
        pts.append((lo + hi) / 2)
        pts.extend(np.array(c) for c in itertools.product(*zip(lo, hi)))
    return np.array(pts)


def _cameras(d):
    """Eyes outside, inside, on a block face, at a block corner, on the bound."""
    o, s = np.asarray(d.origin), np.asarray(d.spacing)
    lo, hi = o, o + (np.asarray(d.dims) - 1) * s
    c, ext = (lo + hi) / 2, hi - lo
    eyes = {
        "outside-diag": c + 1.7 * ext,
        "outside-axis": c + np.array([-2.0 * ext[0], 0.1 * ext[1], 0.05 * ext[2]]),
        "outside-below": c + np.array([0.3 * ext[0], -1.5 * ext[1], -0.9 * ext[2]]),
        "inside": lo + np.array([0.31, 0.62, 0.47]) * ext,
        "on-volume-face": np.array([hi[0], c[1] + 0.13 * ext[1], c[2] - 0.21 * ext[2]]),
        "in-plane-outside": np.array([c[0], hi[1] + ext[1], lo[2] - 0.5 * ext[2]]),
    }
    # On a face between two blocks and at a corner where blocks meet, if any.
    b0 = d.blocks[0]
    inner = [a for a in range(3) if d.blocks_per_axis[a] > 1]
    if inner:
        a = inner[0]
        p = lo + np.array([0.37, 0.41, 0.53]) * ext
        p[a] = o[a] + b0.hi[a] * s[a]
        eyes["on-block-face"] = p
        # Just off that face, on the upper block's side (where a sort by the
        # distance to the block centres goes wrong for blocks of unequal size).
        eyes["near-block-face"] = p + np.eye(3)[a] * 0.1 * s[a]
        q = lo + np.array([0.43, 0.29, 0.61]) * ext
        for a in inner:
            q[a] = o[a] + b0.hi[a] * s[a]
        eyes["at-block-corner" if len(inner) == 3 else "on-block-edge"] = q
        # On a block plane but outside the volume.
        r = c + 1.5 * ext
        r[a] = o[a] + b0.hi[a] * s[a]
        eyes["outside-on-block-plane"] = r
    return eyes


VIS_CASES = [
    ((32, 32, 32), 8, None), ((32, 32, 32), 12, None), ((32, 32, 32), 27, (3, 3, 3)),
    ((24, 40, 17), 7, None), ((24, 40, 17), 6, None), ((33, 9, 25), 4, (2, 1, 2)),
    ((32, 32, 5), 4, (1, 1, 4)), ((6, 9, 7), 8, (2, 2, 2)), ((6, 4, 4), 2, (2, 1, 1)), ((32, 32, 32), 2, None), ((32, 32, 32), 3, None),
    ((32, 32, 32), 5, None), ((17, 17, 17), 1, None), ((40, 40, 40), 64, (4, 4, 4)),
]


@pytest.mark.parametrize("dims,P,blocks", VIS_CASES,
                         ids=[f"{'x'.join(map(str, c[0]))}-P{c[1]}" for c in VIS_CASES])
def test_visibility_order_brute_force(dims, P, blocks):
    rng = np.random.default_rng(P * 1000 + sum(dims))
    d = decompose(dims, P, (-3.0, 1.0, 0.5), (1.0, 0.75, 1.25), blocks)
    targets = _block_points(d)
    for name, eye in _cameras(d).items():
        order = d.visibility_order(eye)
        assert sorted(order) == list(range(P)), name
        pos = {r: i for i, r in enumerate(order)}
        pairs, hits = _brute_force_pairs(d, eye, 6000, rng, targets)
        assert hits > 0, f"{name}: no ray met the volume"
        bad = [(a, b) for a, b in pairs if pos[a] > pos[b]]
        assert not bad, (f"{name} eye={eye}: order {order} puts a behind b for "
                         f"rays meeting a first: {bad[:5]}")


def test_visibility_order_simple_cases():
    d = decompose((9, 9, 9), 2, (0, 0, 0), (1, 1, 1), (2, 1, 1))
    assert d.visibility_order((-10, 4, 4)) == [0, 1]
    assert d.visibility_order((20, 4, 4)) == [1, 0]
    assert d.visibility_order((1, 4, 4))[0] == 0      # inside block 0
    assert d.visibility_order((7, 4, 4))[0] == 1      # inside block 1
    d = decompose((9, 9, 9), 8, (0, 0, 0), (1, 1, 1))
    # From beyond the (+,+,+) corner, block 7 is first and block 0 last.
    order = d.visibility_order((30, 30, 30))
    assert order[0] == 7 and order[-1] == 0


def _owner_float32(d, p):
    """The rank whose block owns point p by the kernels' rule (cl/common.h
    world_to_index and owns(), in float32): lower faces belong to the block,
    upper faces only on the volume's bound."""
    g = (np.float32(p) - np.asarray(d.origin, np.float32)) * \
        (1.0 / np.asarray(d.spacing)).astype(np.float32)
    for r, b in enumerate(d.blocks):
        ok = all(g[a] >= np.float32(b.lo[a]) and
                 (g[a] <= np.float32(b.hi[a]) if b.hi[a] == d.dims[a] - 1 else g[a] < np.float32(b.hi[a]))
                 for a in range(3))
        if ok:
            return r
    return None


@pytest.mark.parametrize("z_index", [1, 2, 3])
def test_visibility_order_camera_on_block_plane_starts_with_eye_owner(z_index):
    # The camera's slab is found in float32, as the kernels find a sample's
    # block: (3.6 - 2) / 0.8 is 2.0 in float64 but 1.9999999 in float32.  The
    # order starts with the block that holds the eye by the kernels' position
    # rule (rays leaving the plane downwards give their samples to the block
    # below, which then has none of the upward rays' samples: either order of
    # the two is correct for them, and this one is stable).
    d = decompose((25, 23, 5), 4, (-3.0, 1.0, 2.0), (1.0, 1.25, 0.8), (1, 1, 4))
    o, s = np.asarray(d.origin), np.asarray(d.spacing)
    for eye in ([9.0, 14.75, o[2] + z_index * s[2]],            # inside, on the plane
                [-30.0, 14.75, o[2] + z_index * s[2]]):         # outside, in the plane
        eye = np.array(eye)
        owner = _owner_float32(d, np.clip(eye, o, o + (np.asarray(d.dims) - 1) * s))
        assert d.visibility_order(eye)[0] == owner
