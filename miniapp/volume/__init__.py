"""Volume sources: where a rank's block of vertices comes from (MODEL.md 0, 1).

    source = open_source(scene.volume)     # FileSource: HDF5 layouts or raw
    info = source.info                     # dims, origin, spacing, dtype
    block = load_block(source, block)      # the Block with its held vertices

A source reads only the vertices asked for (an HDF5 hyperslab, a memory-mapped
slice, a numpy view).  ``FileSource`` serves the file layouts
(``miniapp.volume.hdf5``: plain dataset, VTKHDF ImageData, block files;
``miniapp.volume.raw``: Open SciVis raw files); ``ArraySource`` serves an
array already in memory (tests, and a simulation's own data).  A new kind of
source is one class with ``info`` and ``read(lo, hi)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..decomposition import Block
from ..errors import InputError
from . import hdf5, raw
from .info import VolumeInfo

__all__ = ["VolumeInfo", "FileSource", "ArraySource", "open_source", "load_block",
           "volume_info", "read_extent", "count_nonfinite"]


def volume_info(path, dataset: str) -> VolumeInfo:
    """Dims, geometry, stored type and layout of a volume file; checks every block."""
    if raw.is_raw(path):
        return raw.raw_info(path)
    return hdf5.volume_info(path, dataset)


def read_extent(path, dataset: str, lo, hi, dtype=np.float32) -> np.ndarray:
    """Vertices lo..hi (x, y, z, inclusive) of a volume file, numpy (nz, ny, nx);
    float32 unless ``dtype`` says otherwise (None keeps the stored type)."""
    if raw.is_raw(path):
        return raw.read_raw(path, lo, hi, dtype)
    return hdf5.read_extent(path, dataset, lo, hi, dtype)


def count_nonfinite(array) -> int:
    """How many values are NaN or +-Inf."""
    a = np.asarray(array)
    if a.dtype.kind not in "fc":
        return 0
    return int(a.size - np.count_nonzero(np.isfinite(a)))


@dataclass(frozen=True)
class FileSource:
    """A volume file: a layout ``miniapp.volume.hdf5`` reads, or a raw file."""
    path: Path
    dataset: str
    info: VolumeInfo

    @classmethod
    def open(cls, path, dataset: str) -> "FileSource":
        return cls(Path(path), dataset, volume_info(path, dataset))

    @property
    def name(self) -> str:
        return self.path.name

    def read(self, lo, hi) -> np.ndarray:
        return read_extent(self.path, self.dataset, lo, hi)


@dataclass(frozen=True)
class ArraySource:
    """A float array already in memory, numpy (nz, ny, nx), x fastest."""
    values: np.ndarray
    info: VolumeInfo
    name: str = "array"

    @classmethod
    def of(cls, values, origin=(0.0, 0.0, 0.0), spacing=(1.0, 1.0, 1.0),
           name: str = "array") -> "ArraySource":
        v = np.asarray(values)
        if v.ndim != 3 or min(v.shape) < 2 or v.dtype.kind not in "iuf":
            raise InputError(f"{name}: a volume must be a real 3-D array (nz, ny, nx) with "
                             f"at least 2 vertices an axis, got {v.dtype} {v.shape}")
        info = VolumeInfo(tuple(int(n) for n in v.shape[::-1]), tuple(map(float, origin)),
                          tuple(map(float, spacing)), v.dtype, "array")
        return cls(v, info, name)

    def read(self, lo, hi) -> np.ndarray:
        return np.array(self.values[lo[2]:hi[2] + 1, lo[1]:hi[1] + 1, lo[0]:hi[0] + 1],
                        dtype=np.float32)


def open_source(spec) -> FileSource:
    """The source a scene's [volume] names (a VolumeSpec)."""
    return FileSource.open(spec.file, spec.dataset)


def load_block(source, block: Block) -> Block:
    """`block` with the vertices it holds (its ghost extent), read from `source`."""
    return block.with_values(source.read(block.ghost_lo, block.ghost_hi))
