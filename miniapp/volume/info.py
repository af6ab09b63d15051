"""What every volume source tells before any vertex is read."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VolumeInfo:
    dims: tuple[int, int, int]              # (nx, ny, nz) vertices
    origin: tuple[float, float, float]      # world position of vertex (0, 0, 0)
    spacing: tuple[float, float, float]
    dtype: np.dtype                         # as stored (reads give float32)
    layout: str                             # "dataset" | "vtkhdf" | "blocks" | "raw" | "array"
