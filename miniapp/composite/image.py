"""What every compositor shares: premultiplied "over", image tiles, the result."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def tile_rows(height: int, ntiles: int) -> list[tuple[int, int]]:
    """Rows [a, b) of each of ntiles horizontal tiles, near-equal."""
    edges = [(height * t) // ntiles for t in range(ntiles + 1)]
    return [(edges[t], edges[t + 1]) for t in range(ntiles)]


def over(front: np.ndarray, back: np.ndarray) -> np.ndarray:
    """Premultiplied front-over-back, in place on `front`."""
    front += (1.0 - front[..., 3:4]) * back
    return front


@dataclass
class CompositeResult:
    image: np.ndarray | None     # (H, W, 4) on the root, None elsewhere
    seconds: float               # packing, compositing, the transfers
    wait_seconds: float          # waiting for the other ranks
    bytes_sent: int
    bytes_recv: int
