"""Reading volumes: only the vertices a rank needs (MODEL.md sections 0 and 1).

Three layouts, told apart by what the file holds:

- ``dataset``: a plain HDF5 dataset of shape (nz, ny, nx), x fastest;
- ``vtkhdf``: a VTKHDF ImageData file; ``dataset`` names a /VTKHDF/PointData
  array, as ``NAME``, ``/NAME`` or ``/VTKHDF/PointData/NAME``;
- ``blocks``: pre-partitioned blocks, each a dataset with an ``extent``
  attribute [x0, x1, y0, y1, z0, z1] (inclusive vertex indices, VTK style;
  neighbours may share a vertex plane). Either ``dataset`` names a group with a
  ``dims`` attribute (nx, ny, nz) whose member datasets are the blocks, or
  ``path`` is a glob pattern (or one file) and each file's ``dataset`` carries
  ``extent`` and ``dims``.

Every read is an HDF5 hyperslab of the vertices asked for, never the whole array.

Raw files are read by ``miniapp.volume.raw``; ``miniapp.volume`` chooses.
"""

from __future__ import annotations

import glob
import itertools
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from ..errors import InputError

from .info import VolumeInfo


@dataclass(frozen=True)
class _Piece:
    """One HDF5 dataset holding global vertices lo..hi (x, y, z, inclusive)."""
    file: str
    name: str
    lo: tuple[int, int, int]
    hi: tuple[int, int, int]

    def label(self, one_file: bool) -> str:
        return self.name if one_file else f"{self.file}:{self.name}"


@dataclass(frozen=True)
class _Source:
    where: str                  # the path (or pattern) as given, for messages
    info: VolumeInfo
    pieces: tuple[_Piece, ...]


# --------------------------------------------------------------------------- public

def volume_info(path, dataset: str) -> VolumeInfo:
    """Dims, geometry, stored type and layout of a volume; checks every block."""
    return _resolve(path, dataset).info


def read_extent(path, dataset: str, lo, hi, dtype=np.float32) -> np.ndarray:
    """Vertices lo..hi (x, y, z, inclusive) as an array of shape
    (hi_z-lo_z+1, hi_y-lo_y+1, hi_x-lo_x+1), read as hyperslabs.

    float32 unless ``dtype`` says otherwise (None keeps the stored type);
    NaN and Inf are kept as they are.
    """
    src = _resolve(path, dataset)
    lo, hi = _box(src, lo, hi)
    out = np.empty(tuple(hi[a] - lo[a] + 1 for a in (2, 1, 0)),
                   dtype=src.info.dtype if dtype is None else np.dtype(dtype))
    by_file: dict[str, list[_Piece]] = {}
    for p in src.pieces:
        by_file.setdefault(p.file, []).append(p)
    for file, pieces in by_file.items():
        opened = None
        try:
            for p in pieces:
                a = [max(lo[k], p.lo[k]) for k in range(3)]
                b = [min(hi[k], p.hi[k]) for k in range(3)]
                if any(a[k] > b[k] for k in range(3)):
                    continue
                if opened is None:
                    opened = _open(file)
                src_sel = tuple(slice(a[k] - p.lo[k], b[k] - p.lo[k] + 1) for k in (2, 1, 0))
                dst_sel = tuple(slice(a[k] - lo[k], b[k] - lo[k] + 1) for k in (2, 1, 0))
                try:
                    ds = opened[p.name]
                    if ds.dtype == out.dtype:
                        # the stored type: HDF5 reads the hyperslab into
                        # `out` itself (no second copy of the block in
                        # memory; a 256^3 float32 read 10 ms faster)
                        ds.read_direct(out, src_sel, dst_sel)
                        continue
                    part = ds[src_sel]                      # an HDF5 hyperslab
                except (OSError, KeyError, ValueError, TypeError) as e:
                    raise InputError(f"{file}: {p.name}: cannot read: {_why(e)}") from None
                # numpy's conversion, so that a float64 beyond float32 is +-inf
                with np.errstate(over="ignore", invalid="ignore"):
                    out[dst_sel] = part
        finally:
            if opened is not None:
                opened.close()
    return out


# --------------------------------------------------------------------------- resolution

def _is_pattern(path: str) -> bool:
    return any(c in path for c in "*?[") and not Path(path).exists()


def volume_files(path) -> list[Path]:
    """The files a volume's `file` names: the files a pattern matches (one
    file per block), sorted, else the one file."""
    path = str(path)
    return [Path(f) for f in sorted(glob.glob(path))] if _is_pattern(path) else [Path(path)]


def _resolve(path, dataset: str) -> _Source:
    path = str(path)
    if not isinstance(dataset, str) or not dataset.strip("/"):
        raise InputError(f"{path}: no dataset named (got {dataset!r})")
    if _is_pattern(path):
        files = [str(f) for f in volume_files(path)]
        if not files:
            raise InputError(f"{path}: no file matches this pattern")
        return _resolve_files(path, files, dataset)
    with _open(path) as f:
        vtk = f.get("VTKHDF")
        if isinstance(vtk, h5py.Group):
            return _resolve_vtkhdf(path, f, vtk, dataset)
        obj = _get(f, dataset)
        if obj is None:
            raise InputError(f"{path}: no dataset {dataset!r} (the file has: {_contents(f)})")
        if isinstance(obj, h5py.Group):
            return _resolve_group(path, f, obj)
        if "extent" in obj.attrs and "dims" in obj.attrs:
            single_block = True
        else:
            single_block = False
            _check_array(path, obj)
            dims = tuple(int(n) for n in obj.shape[::-1])
            # MODEL.md section 0: the dataset's attributes, else the root's, else 0 and 1.
            origin, spacing = _geometry(path, obj, f)
            info = VolumeInfo(dims, origin, spacing, np.dtype(obj.dtype), "dataset")
            piece = _Piece(path, obj.name, (0, 0, 0), tuple(n - 1 for n in dims))
    if single_block:
        return _resolve_files(path, [path], dataset)
    return _Source(path, info, (piece,))


def _resolve_vtkhdf(path, f, vtk, dataset) -> _Source:
    kind = _attr_str(vtk.attrs.get("Type"))
    if kind != "ImageData":
        raise InputError(f"{path}: a VTKHDF {kind or 'file without a Type'}; "
                         "only VTKHDF ImageData is supported")
    name = dataset
    for prefix in ("/VTKHDF/PointData/", "VTKHDF/PointData/", "/"):
        if name.startswith(prefix):
            name = name[len(prefix):]
            break
    pd = vtk.get("PointData")
    ds = pd.get(name) if isinstance(pd, h5py.Group) else None
    if not isinstance(ds, h5py.Dataset):
        cd = vtk.get("CellData")
        if isinstance(cd, h5py.Group) and name in cd:
            raise InputError(f"{path}: {name!r} is VTKHDF CellData; the volume must be "
                             "point data (vertex-centred, MODEL.md section 1)")
        have = ", ".join(sorted(pd.keys())) if isinstance(pd, h5py.Group) else "no PointData group"
        raise InputError(f"{path}: no PointData array {name!r} in VTKHDF ImageData (has: {have or 'none'})")
    _check_array(path, ds)
    ext = _ints(path, "/VTKHDF WholeExtent", vtk.attrs.get("WholeExtent"), 6)
    shape = tuple(ext[2 * a + 1] - ext[2 * a] + 1 for a in (2, 1, 0))
    if ds.shape != shape:
        raise InputError(f"{path}: {ds.name} has shape {ds.shape}, but WholeExtent "
                         f"{list(ext)} means (nz, ny, nx) = {shape}")
    org = _vec3(path, "/VTKHDF Origin", vtk.attrs.get("Origin", (0.0, 0.0, 0.0)))
    spc = _vec3(path, "/VTKHDF Spacing", vtk.attrs.get("Spacing", (1.0, 1.0, 1.0)), positive=True)
    if "Direction" in vtk.attrs:
        d = np.asarray(vtk.attrs["Direction"], dtype=float).ravel()
        if d.size != 9 or not np.array_equal(d, np.eye(3).ravel()):
            raise InputError(f"{path}: /VTKHDF Direction is not the identity; "
                             "only axis-aligned ImageData is supported (MODEL.md section 1)")
    dims = tuple(int(n) for n in ds.shape[::-1])
    # VTK places vertex i at Origin + i * Spacing, and the array starts at WholeExtent's lows.
    origin = tuple(org[a] + ext[2 * a] * spc[a] for a in range(3))
    info = VolumeInfo(dims, origin, spc, np.dtype(ds.dtype), "vtkhdf")
    return _Source(path, info, (_Piece(path, ds.name, (0, 0, 0), tuple(n - 1 for n in dims)),))


def _resolve_group(path, f, grp) -> _Source:
    """Blocks in one file: the members of a group that has a `dims` attribute."""
    if "dims" not in grp.attrs:
        raise InputError(f"{path}: {grp.name} is a group, not a dataset (a group of blocks "
                         f"needs a 'dims' attribute; it has: {_contents(grp)})")
    dims = _dims(path, f"{grp.name} attribute dims", grp.attrs["dims"])
    origin, spacing = _geometry(path, grp, f)
    pieces, dtypes = [], []
    for key in sorted(grp.keys()):
        ds = grp[key]
        if not isinstance(ds, h5py.Dataset):
            continue
        pieces.append(_block_piece(path, ds, dims))
        dtypes.append(ds.dtype)
    if not pieces:
        raise InputError(f"{path}: block group {grp.name} holds no datasets")
    return _blocks_source(path, dims, origin, spacing, dtypes, pieces, one_file=True)


def _resolve_files(where, files, dataset) -> _Source:
    """Blocks, one file per block, each holding `dataset` with `extent` and `dims`."""
    dims = geom = None
    pieces, dtypes = [], []
    for file in files:
        with _open(file) as f:
            ds = _get(f, dataset)
            if not isinstance(ds, h5py.Dataset):
                raise InputError(f"{file}: no dataset {dataset!r} (the file has: {_contents(f)})")
            for key in ("extent", "dims"):
                if key not in ds.attrs:
                    raise InputError(f"{file}: {ds.name} has no {key!r} attribute, "
                                     "so it is not a block file")
            d = _dims(file, f"{ds.name} attribute dims", ds.attrs["dims"])
            g = _geometry(file, ds, f)
            if dims is None:
                dims, geom = d, g
            elif d != dims or g != geom:
                raise InputError(f"{file}: dims/origin/spacing {d}/{g[0]}/{g[1]} differ from "
                                 f"{files[0]}'s {dims}/{geom[0]}/{geom[1]}")
            pieces.append(_block_piece(file, ds, dims))
            dtypes.append(ds.dtype)
    return _blocks_source(where, dims, *geom, dtypes, pieces, one_file=False)


def _block_piece(file, ds, dims) -> _Piece:
    _check_array(file, ds, min_vertices=1)
    if "extent" not in ds.attrs:
        raise InputError(f"{file}: {ds.name} has no 'extent' attribute, so it is not a block "
                         "of this group (every dataset in a block group is one)")
    e = _ints(file, f"{ds.name} attribute extent", ds.attrs["extent"], 6)
    lo, hi = (e[0], e[2], e[4]), (e[1], e[3], e[5])
    for a in range(3):
        if not 0 <= lo[a] <= hi[a] <= dims[a] - 1:
            raise InputError(f"{file}: {ds.name} extent {list(e)} is outside the volume's "
                             f"vertices 0..{dims[0] - 1}, 0..{dims[1] - 1}, 0..{dims[2] - 1} "
                             "(or has a low above its high)")
    shape = tuple(hi[a] - lo[a] + 1 for a in (2, 1, 0))
    if ds.shape != shape:
        raise InputError(f"{file}: {ds.name} has shape {ds.shape}, but its extent {list(e)} "
                         f"means (nz, ny, nx) = {shape}")
    return _Piece(file, ds.name, lo, hi)


def _blocks_source(where, dims, origin, spacing, dtypes, pieces, one_file) -> _Source:
    _check_coverage(where, dims, pieces, one_file)
    dtype = np.result_type(*dtypes)
    return _Source(where, VolumeInfo(dims, origin, spacing, dtype, "blocks"), tuple(pieces))


# --------------------------------------------------------------------------- coverage

def _cover_counts(a, b, n):
    """Count how many boxes [a, b) (integer, half-open, per axis) cover each cell of
    [0, n) compressed on the boxes' breakpoints: returns (edges per axis, counts)."""
    edges = [np.unique(np.concatenate(([0, n[k]], a[:, k], b[:, k]))) for k in range(3)]
    ia = [np.searchsorted(edges[k], a[:, k]) for k in range(3)]
    ib = [np.searchsorted(edges[k], b[:, k]) for k in range(3)]
    diff = np.zeros([len(e) for e in edges], dtype=np.int64)
    for corner in itertools.product((0, 1), repeat=3):
        idx = tuple(ib[k] if c else ia[k] for k, c in enumerate(corner))
        np.add.at(diff, idx, (-1) ** sum(corner))
    counts = diff.cumsum(0).cumsum(1).cumsum(2)[:-1, :-1, :-1]
    return edges, counts


def _check_coverage(where, dims, pieces, one_file):
    """Every vertex in some block; no two blocks sharing more than a vertex plane.

    In vertex space block i holds [lo, hi + 1): a compressed box counted 0 times
    is a gap. In cell space it holds the cells [lo, hi): two blocks that both hold
    a cell overlap by two vertex planes or more on every axis.
    """
    lo = np.array([p.lo for p in pieces], dtype=np.int64)
    hi = np.array([p.hi for p in pieces], dtype=np.int64)
    n = np.array(dims, dtype=np.int64)

    def box(edges, idx):
        return [(int(edges[k][idx[k]]), int(edges[k][idx[k] + 1]) - 1) for k in range(3)]

    def show(bx):
        return ", ".join(f"{'xyz'[k]} {a}..{b}" for k, (a, b) in enumerate(bx))

    def names(sel):
        picked = [pieces[i].label(one_file) for i in np.flatnonzero(sel)[:4]]
        more = int(np.count_nonzero(sel)) - len(picked)
        return ", ".join(picked) + (f" and {more} more" if more > 0 else "")

    edges, counts = _cover_counts(lo, hi + 1, n)
    holes = np.argwhere(counts == 0)
    if len(holes):
        widths = [np.diff(e) for e in edges]
        missing = sum(int(np.prod([widths[k][h[k]] for k in range(3)])) for h in holes)
        gap = box(edges, holes[0])
        near = np.all((lo <= np.array([g[1] for g in gap]) + 1) &
                      (hi >= np.array([g[0] for g in gap]) - 1), axis=1)
        beside = f" (beside {names(near)})" if near.any() else ""
        raise InputError(f"{where}: the blocks leave a gap: vertices {show(gap)} are in no "
                         f"block{beside}; {missing} vertices uncovered in all")
    edges, counts = _cover_counts(lo, hi, n - 1)
    thick = np.argwhere(counts > 1)
    if len(thick):
        cell = box(edges, thick[0])
        c0 = np.array([c[0] for c in cell])
        both = np.all((lo <= c0) & (hi >= c0 + 1), axis=1)
        i, j = np.flatnonzero(both)[:2]
        shared = [(int(max(lo[i, k], lo[j, k])), int(min(hi[i, k], hi[j, k]))) for k in range(3)]
        raise InputError(f"{where}: blocks {names(both)} overlap by more than one shared "
                         f"vertex plane ({pieces[i].label(one_file)} and "
                         f"{pieces[j].label(one_file)} both hold vertices {show(shared)})")


# --------------------------------------------------------------------------- helpers

def _why(e: Exception) -> str:
    s = str(e).strip() or type(e).__name__
    return s.splitlines()[0][:160]


def _open(file) -> h5py.File:
    p = Path(file)
    if not p.exists():
        raise InputError(f"{file}: no such file")
    if p.is_dir():
        raise InputError(f"{file}: is a folder, not an HDF5 file")
    try:
        return h5py.File(p, "r")
    except OSError as e:
        raise InputError(f"{file}: not a readable HDF5 file ({_why(e)})") from None


def _get(f, name):
    try:
        return f.get(name)
    except (KeyError, ValueError, TypeError, OSError):
        return None


def _contents(node, limit: int = 6) -> str:
    """A short list of what a file or group holds, for 'not found' messages."""
    found = []       # (0 for what could be a volume, text)

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            dt = obj.dtype
            usable = obj.ndim == 3 and dt.kind in "iuf" and dt.fields is None
            kind = "compound" if dt.fields is not None else dt.name
            found.append((not usable, f"/{name} {'x'.join(map(str, obj.shape)) or 'scalar'} {kind}"))
        elif isinstance(obj, h5py.Group) and "dims" in obj.attrs:
            found.append((False, f"/{name}/ (block group)"))
    node.visititems(visit)
    if not found:
        return "no datasets"
    found = [t for _, t in sorted(found, key=lambda e: e[0])]
    more = f", and {len(found) - limit} more" if len(found) > limit else ""
    return ", ".join(found[:limit]) + more


def _check_array(file, ds, min_vertices: int = 2):
    """A 3-D real integer or floating array, each axis at least 2 vertices (MODEL.md 0)."""
    if ds.ndim != 3:
        raise InputError(f"{file}: {ds.name} has shape {ds.shape}; a volume must be a "
                         "3-D array (nz, ny, nx)")
    try:
        dt = np.dtype(ds.dtype)
    except TypeError:
        dt = None
    if dt is None or dt.kind not in "iuf" or dt.fields is not None:
        raise InputError(f"{file}: {ds.name} has data type {ds.dtype}; a volume must hold "
                         "real integer or floating values (not bool, complex, string or compound)")
    if min(ds.shape) < min_vertices:
        raise InputError(f"{file}: {ds.name} has shape {ds.shape}; every axis needs at "
                         f"least {min_vertices} vertices")


def _attr_str(v) -> str:
    if isinstance(v, np.ndarray):
        v = v.ravel()[0] if v.size else ""
    if isinstance(v, (bytes, np.bytes_)):
        v = v.decode("ascii", "replace")
    return str(v).strip("\0 ") if v is not None else ""


def _ints(file, what, v, n) -> tuple[int, ...]:
    a = np.asarray(v).ravel() if v is not None else np.zeros(0)
    if a.size != n or a.dtype.kind not in "iuf" or not np.all(np.isfinite(a)) or \
            not np.array_equal(a, np.round(a)):
        raise InputError(f"{file}: {what} must be {n} integers, got {_short(v)}")
    return tuple(int(x) for x in a)


def _dims(file, what, v) -> tuple[int, int, int]:
    d = _ints(file, what, v, 3)
    if min(d) < 2:
        raise InputError(f"{file}: {what} is {list(d)}; every axis needs at least 2 vertices")
    return d


def _vec3(file, what, v, positive=False) -> tuple[float, float, float]:
    a = np.asarray(v).ravel()
    if a.size != 3 or a.dtype.kind not in "iuf" or not np.all(np.isfinite(a)):
        raise InputError(f"{file}: {what} must be 3 finite numbers, got {_short(v)}")
    if positive and np.any(a <= 0):
        raise InputError(f"{file}: {what} must be > 0 on every axis, got {a.tolist()}")
    return tuple(float(x) for x in a)


def _geometry(file, node, root):
    """origin and spacing (x, y, z): the node's attributes, else the root's, else 0 and 1
    (MODEL.md section 0)."""
    out = []
    for key, default in (("origin", (0.0, 0.0, 0.0)), ("spacing", (1.0, 1.0, 1.0))):
        for holder, label in ((node, node.name), (root, "/")):
            if key in holder.attrs:
                out.append(_vec3(file, f"{label} attribute {key}", holder.attrs[key],
                                 positive=key == "spacing"))
                break
        else:
            out.append(default)
    return out[0], out[1]


def _box(src, lo, hi):
    dims = src.info.dims
    try:
        lo = tuple(int(x) for x in lo)
        hi = tuple(int(x) for x in hi)
    except (TypeError, ValueError):
        raise InputError(f"{src.where}: extent {lo!r}..{hi!r} must be 3 integers each") from None
    if len(lo) != 3 or len(hi) != 3 or any(not 0 <= lo[a] <= hi[a] < dims[a] for a in range(3)):
        raise InputError(f"{src.where}: extent {lo}..{hi} is outside the volume's vertices "
                         f"(0, 0, 0)..{tuple(d - 1 for d in dims)}")
    return lo, hi


def _short(v) -> str:
    s = repr(v.tolist() if isinstance(v, np.ndarray) else v)
    return s if len(s) <= 60 else s[:57] + "..."
