"""Input volumes: Perlin noise, raw importer, block splitter.

All writers work in z-slabs, so no volume ever sits whole in memory, and write
the layouts that ``miniapp.volume`` reads (MODEL.md sections 0 and 1: shape
(nz, ny, nx), x fastest, origin/spacing as (x, y, z) attributes).
"""

from __future__ import annotations

import glob
import math
import os
import re
from pathlib import Path

import h5py
import numpy as np

from . import volume
from .decomposition import decompose
from .errors import InputError
from .volume.raw import RAW_DTYPES, parse_raw_name  # noqa: F401  (re-exported)
from .volume.raw import check_dims as _check_dims

WRITE_DTYPES = ("float32", "float64", "float16", "uint8", "uint16")
_SLAB_BYTES = 64 << 20
_CHUNK = 32

# ----------------------------------------------------------------------------- Perlin
# Ken Perlin, "Improving Noise" (SIGGRAPH 2002): gradient h & 15 picks one of 12
# edge directions of a cube (4 repeated to make 16); written as +-1/0 tables so that
# g . (x, y, z) is exactly the reference's (h&1 ? -u : u) + (h&2 ? -v : v).
_GRAD = np.array([(1, 1, 0), (-1, 1, 0), (1, -1, 0), (-1, -1, 0),
                  (1, 0, 1), (-1, 0, 1), (1, 0, -1), (-1, 0, -1),
                  (0, 1, 1), (0, -1, 1), (0, 1, -1), (0, -1, -1),
                  (1, 1, 0), (0, -1, 1), (-1, 1, 0), (0, -1, -1)], dtype=np.float64)
_PERLIN_BYTES_PER_VOXEL = 160      # peak working memory of one octave, measured roughly


def permutation(seed: int) -> np.ndarray:
    """Perlin's table: 0..255 shuffled by default_rng(seed), repeated to 512 entries."""
    p = np.arange(256, dtype=np.int64)
    np.random.default_rng(seed).shuffle(p)
    return np.concatenate([p, p])


def _fade(t):
    return t * t * t * (t * (t * 6 - 15) + 10)


def _lerp(t, a, b):
    return a + t * (b - a)


def improved_noise(p, x, y, z) -> np.ndarray:
    """Perlin's improved noise at the grid x (nx,) by y (ny,) by z (nz,): shape (nz, ny, nx)."""
    def axis(c, shape):
        c = np.asarray(c, dtype=np.float64)
        fl = np.floor(c)
        f = c - fl
        return (fl.astype(np.int64) & 255).reshape(shape), f.reshape(shape), _fade(f).reshape(shape)
    X, x, u = axis(x, (1, 1, -1))
    Y, y, v = axis(y, (1, -1, 1))
    Z, z, w = axis(z, (-1, 1, 1))
    A, B = p[X] + Y, p[X + 1] + Y
    AA, AB, BA, BB = p[A] + Z, p[A + 1] + Z, p[B] + Z, p[B + 1] + Z

    def grad(h, dx, dy, dz):
        g = _GRAD[p[h] & 15]
        return g[..., 0] * (x - dx) + g[..., 1] * (y - dy) + g[..., 2] * (z - dz)
    return _lerp(w, _lerp(v, _lerp(u, grad(AA, 0, 0, 0), grad(BA, 1, 0, 0)),
                          _lerp(u, grad(AB, 0, 1, 0), grad(BB, 1, 1, 0))),
                 _lerp(v, _lerp(u, grad(AA + 1, 0, 0, 1), grad(BA + 1, 1, 0, 1)),
                          _lerp(u, grad(AB + 1, 0, 1, 1), grad(BB + 1, 1, 1, 1))))


def perlin(dims, seed: int, z0: int = 0, z1: int | None = None, octaves: int = 4,
           frequency: float = 4.0) -> np.ndarray:
    """Fractal Perlin noise in [0, 1] on vertex planes z0..z1-1 of a dims=(nx, ny, nz)
    grid: float64 of shape (z1-z0, ny, nx).

    ``frequency`` is the number of noise periods across the longest axis (the
    lattice is isotropic); octave k has frequency * 2**k and amplitude 0.5**k. The
    sum n is mapped by 0.5 * (n + 1) and clipped to [0, 1]. Each value depends only
    on its global vertex index, so any slab split gives the same bits.
    """
    nx, ny, nz = (int(d) for d in dims)
    z1 = nz if z1 is None else z1
    p = permutation(seed)
    total = np.zeros((z1 - z0, ny, nx))
    span = max(nx, ny, nz) - 1
    for k in range(octaves):
        f = frequency * 2.0 ** k / span
        total += 0.5 ** k * improved_noise(p, np.arange(nx) * f, np.arange(ny) * f,
                                           np.arange(z0, z1) * f)
    return np.clip(0.5 * (total + 1.0), 0.0, 1.0)


def _to_dtype(values, dtype: np.dtype) -> np.ndarray:
    """[0, 1] floats to the stored type: integers take the full range, rounded."""
    if dtype.kind == "u":
        return np.round(values * np.iinfo(dtype).max).astype(dtype)
    return values.astype(dtype)


# ----------------------------------------------------------------------------- writing

def _check_vec3(what, name, v, positive=False):
    try:
        t = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        t = ()
    if len(t) != 3 or not all(math.isfinite(x) for x in t) or (positive and min(t) <= 0):
        need = "3 numbers > 0" if positive else "3 finite numbers"
        raise InputError(f"{what}: {name} must be {need} (x, y, z), got {v!r}")
    return t


def _slab(dims, slab, bytes_per_voxel, compression) -> int:
    """Planes per slab: ~64 MiB of working memory, a whole number of chunks if compressed."""
    if slab is not None:
        if int(slab) < 1:
            raise InputError(f"slab must be >= 1 z-planes, got {slab}")
        return int(slab)
    s = max(1, _SLAB_BYTES // (bytes_per_voxel * dims[0] * dims[1]))
    return max(_CHUNK, s // _CHUNK * _CHUNK) if compression else s


def _create_volume(f: h5py.File, dims, dtype, fmt, dataset, origin, spacing,
                   compression, shuffle) -> h5py.Dataset:
    """An empty (nz, ny, nx) dataset as a plain dataset or a VTKHDF ImageData file."""
    nx, ny, nz = dims
    opts = {}
    if compression:
        opts = dict(chunks=(min(nz, _CHUNK), min(ny, _CHUNK), min(nx, _CHUNK)),
                    compression=compression, shuffle=shuffle)
    if fmt == "dataset":
        ds = f.create_dataset(dataset, shape=(nz, ny, nx), dtype=dtype, **opts)
        ds.attrs["origin"] = np.asarray(origin, dtype=np.float64)    # MODEL.md section 0
        ds.attrs["spacing"] = np.asarray(spacing, dtype=np.float64)
        return ds
    if fmt == "vtkhdf":
        name = dataset.strip("/").split("/")[-1]
        g = f.create_group("VTKHDF")
        g.attrs["Version"] = np.array([2, 0], dtype=np.int64)
        g.attrs["Type"] = np.bytes_("ImageData")        # fixed-length ASCII, as VTK writes it
        g.attrs["WholeExtent"] = np.array([0, nx - 1, 0, ny - 1, 0, nz - 1], dtype=np.int64)
        g.attrs["Origin"] = np.asarray(origin, dtype=np.float64)
        g.attrs["Spacing"] = np.asarray(spacing, dtype=np.float64)
        g.attrs["Direction"] = np.eye(3).ravel()
        pd = g.create_group("PointData")
        pd.attrs["Scalars"] = np.bytes_(name)
        return pd.create_dataset(name, shape=(nz, ny, nx), dtype=dtype, **opts)
    raise InputError(f"{f.filename}: unknown format {fmt!r} (dataset or vtkhdf)")


def write_perlin(path, dims, seed: int, octaves: int = 4, frequency: float = 4.0,
                 dtype="float32", fmt: str = "dataset", compression: str | None = None,
                 shuffle: bool = False, slab: int | None = None,
                 dataset: str = "/data") -> volume.VolumeInfo:
    """Write fractal Perlin noise (see `perlin`) to `path`, slab by slab."""
    dims = _check_dims(str(path), dims)
    if str(np.dtype(dtype)) not in WRITE_DTYPES:
        raise InputError(f"{path}: dtype must be one of {', '.join(WRITE_DTYPES)}, got {dtype}")
    if int(octaves) < 1 or not (math.isfinite(frequency) and frequency > 0):
        raise InputError(f"{path}: octaves must be >= 1 and frequency > 0, "
                         f"got {octaves} and {frequency}")
    dtype = np.dtype(dtype)
    step = _slab(dims, slab, _PERLIN_BYTES_PER_VOXEL, compression)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        ds = _create_volume(f, dims, dtype, fmt, dataset, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0),
                            compression, shuffle)
        ds.attrs["perlin"] = np.array([seed, octaves, frequency], dtype=np.float64)
        for z0 in range(0, dims[2], step):
            z1 = min(z0 + step, dims[2])
            ds[z0:z1] = _to_dtype(perlin(dims, seed, z0, z1, octaves, frequency), dtype)
    return volume.volume_info(path, dataset)


# ----------------------------------------------------------------------------- raw

def import_raw(raw_path, out_path, dims=None, dtype=None, spacing=None,
               compression: str | None = "gzip", slab: int | None = None,
               dataset: str = "/data") -> volume.VolumeInfo:
    """Convert a headerless raw volume (x fastest, little-endian) to an HDF5 dataset
    of shape (nz, ny, nx) in its own type, spacing 1 unless given."""
    raw_path = Path(raw_path)
    if dims is None or dtype is None:
        pdims, pdtype = parse_raw_name(raw_path)
        dims = pdims if dims is None else dims
        dtype = pdtype if dtype is None else dtype
    dims = _check_dims(str(raw_path), dims)
    try:
        name = str(np.dtype(dtype))
    except TypeError:
        name = str(dtype)
    if name not in RAW_DTYPES:
        raise InputError(f"{raw_path}: raw data type must be one of {', '.join(RAW_DTYPES)}, got {dtype}")
    dtype = np.dtype(RAW_DTYPES[name])
    spacing = (1.0, 1.0, 1.0) if spacing is None else _check_vec3(str(raw_path), "spacing",
                                                                  spacing, positive=True)
    try:
        size = raw_path.stat().st_size
    except OSError as e:
        raise InputError(f"{raw_path}: cannot read: {e.strerror or e}") from None
    need = dims[0] * dims[1] * dims[2] * dtype.itemsize
    if size != need:
        raise InputError(f"{raw_path}: has {size} bytes, but {dims[0]}x{dims[1]}x{dims[2]} "
                         f"{name} needs {need}")
    mm = np.memmap(raw_path, dtype=dtype, mode="r", shape=(dims[2], dims[1], dims[0]))
    step = _slab(dims, slab, dtype.itemsize, compression)
    Path(out_path).parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(out_path, "w") as f:
        ds = _create_volume(f, dims, dtype.newbyteorder("="), "dataset", dataset,
                            (0.0, 0.0, 0.0), spacing, compression, False)
        for z0 in range(0, dims[2], step):
            ds[z0:z0 + step] = mm[z0:z0 + step]
    del mm
    return volume.volume_info(out_path, dataset)


# ----------------------------------------------------------------------------- blocks

def write_blocks(in_path, dataset: str, out_path, blocks=(2, 2, 2), per_file: bool = False,
                 compression: str | None = None) -> tuple[str, str]:
    """Split a volume into pre-partitioned blocks (the ``blocks`` layout of miniapp.volume).

    Blocks come from miniapp.decomposition.decompose: block vertex extents lo..hi
    that share their boundary planes. One file: a group named like the input
    array holding ``block_00000``... Per file: ``out_path`` is a pattern with
    ``{rank}`` (e.g. ``parts/part_{rank:03d}.h5``) or a folder (then
    ``block_{rank:05d}.h5`` in it). Returns the (path, dataset) to read them by.
    """
    info = volume.volume_info(in_path, dataset)
    try:
        blocks = tuple(int(b) for b in blocks)
    except (TypeError, ValueError):
        blocks = ()
    if len(blocks) != 3:
        raise InputError(f"{in_path}: blocks must be 3 integers (bx, by, bz), got {blocks!r}")
    dec = decompose(info.dims, int(np.prod(blocks)), info.origin, info.spacing,
                    blocks=blocks, ghost=0)
    name = "/" + dataset.strip("/").split("/")[-1]
    opts = dict(compression=compression) if compression else {}

    def put(node, key, b):
        data = volume.read_extent(in_path, dataset, b.lo, b.hi, dtype=None)   # stored type kept
        ds = node.create_dataset(key, data=data, **opts)
        ds.attrs["extent"] = np.array([v for a in range(3) for v in (b.lo[a], b.hi[a])],
                                      dtype=np.int64)
        ds.attrs["rank"] = b.rank
        return ds

    def geometry(node):
        node.attrs["dims"] = np.array(info.dims, dtype=np.int64)
        node.attrs["origin"] = np.array(info.origin)
        node.attrs["spacing"] = np.array(info.spacing)
        node.attrs["blocks"] = np.array(blocks, dtype=np.int64)

    if not per_file:
        if Path(out_path).exists() and Path(out_path).resolve() == Path(in_path).resolve():
            raise InputError(f"{out_path}: would overwrite the input volume")
        Path(out_path).parent.mkdir(parents=True, exist_ok=True)
        with h5py.File(out_path, "w") as f:
            g = f.create_group(name)
            geometry(g)
            for b in dec.blocks:
                put(g, f"block_{b.rank:05d}", b)
        return str(out_path), name

    pattern = str(out_path)
    if "{rank" not in pattern:
        pattern = os.path.join(pattern, "block_{rank:05d}.h5")
    try:
        files = [pattern.format(rank=b.rank) for b in dec.blocks]
    except (KeyError, IndexError, ValueError) as e:
        raise InputError(f"{out_path}: bad file pattern ({e}); use {{rank}} or {{rank:04d}}") from None
    where = re.sub(r"\{rank[^}]*\}", "*", pattern)
    stale = sorted(set(glob.glob(where)) - set(files))
    if stale:
        raise InputError(f"{where}: {len(stale)} other file(s) match the pattern "
                         f"(e.g. {stale[0]}); remove them or choose another name")
    if any(Path(fn).exists() and Path(fn).resolve() == Path(in_path).resolve() for fn in files):
        raise InputError(f"{out_path}: would overwrite the input volume")
    for b, fn in zip(dec.blocks, files):
        Path(fn).parent.mkdir(parents=True, exist_ok=True)
        with h5py.File(fn, "w") as f:
            geometry(put(f, name, b))
    return where, name
