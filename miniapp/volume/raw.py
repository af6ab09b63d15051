"""Open SciVis raw files, read in place (MODEL.md 1).

A path ending in ``.raw`` named ``NAME_NXxNYxNZ_DTYPE.raw`` (x fastest,
little-endian, no header, origin 0, spacing 1) is read through a memory map,
so the real volumes in ../shared/data render without converting them
(``dataset`` is then ignored); ``miniapp-inputs raw`` converts them to HDF5.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from .info import VolumeInfo

RAW_DTYPES = {"uint8": "<u1", "uint16": "<u2", "int16": "<i2", "uint32": "<u4",
              "int32": "<i4", "float32": "<f4", "float64": "<f8"}
# The extension and the type in any case, as is_raw takes the extension
# (a NEGHIP_66X66X66_UINT8.RAW copied from a case-insensitive file system).
_RAW_NAME = re.compile(r"^(?P<name>.+)_(?P<nx>\d+)x(?P<ny>\d+)x(?P<nz>\d+)_(?P<dtype>[a-z0-9]+)\.raw$",
                       re.IGNORECASE)


def is_raw(path) -> bool:
    return str(path).lower().endswith(".raw")


def check_dims(what, dims) -> tuple[int, int, int]:
    try:
        d = tuple(int(x) for x in dims)
    except (TypeError, ValueError):
        d = ()
    if len(d) != 3 or min(d) < 2:
        raise InputError(f"{what}: dims must be 3 integers >= 2 (nx, ny, nz), got {dims!r}")
    return d


def parse_raw_name(path) -> tuple[tuple[int, int, int], np.dtype]:
    """dims (nx, ny, nz) and little-endian dtype from an Open SciVis name
    ``NAME_NXxNYxNZ_DTYPE.raw``."""
    m = _RAW_NAME.match(Path(path).name)
    if not m:
        raise InputError(f"{path}: the name does not follow NAME_NXxNYxNZ_DTYPE.raw "
                         "(e.g. neghip_66x66x66_uint8.raw); give dims and dtype")
    dtype = m["dtype"].lower()
    if dtype not in RAW_DTYPES:
        raise InputError(f"{path}: unknown raw data type {m['dtype']!r} "
                         f"(known: {', '.join(RAW_DTYPES)})")
    return check_dims(str(path), (m["nx"], m["ny"], m["nz"])), np.dtype(RAW_DTYPES[dtype])


def raw_info(path) -> VolumeInfo:
    dims, dtype = parse_raw_name(path)
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{path}: no such file")
    want = int(np.prod(dims)) * dtype.itemsize
    if p.stat().st_size != want:
        raise InputError(f"{path}: {p.stat().st_size} bytes, but {dims[0]}x{dims[1]}x{dims[2]} "
                         f"{dtype.name} needs {want}")
    return VolumeInfo(dims, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), dtype, "raw")


def read_raw(path, lo, hi, dtype) -> np.ndarray:
    info = raw_info(path)
    nx, ny, nz = info.dims
    if any(lo[a] < 0 or hi[a] >= info.dims[a] or lo[a] > hi[a] for a in range(3)):
        raise InputError(f"{path}: extent {tuple(lo)}..{tuple(hi)} is outside {info.dims}")
    mm = np.memmap(path, dtype=info.dtype, mode="r", shape=(nz, ny, nx))
    part = mm[lo[2]:hi[2] + 1, lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
    with np.errstate(over="ignore"):   # float64 beyond float32 becomes +-inf, as HDF5's read
        out = np.array(part, dtype=info.dtype if dtype is None else np.dtype(dtype))
    del mm
    return out
