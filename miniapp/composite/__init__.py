"""Compositing of the ranks' partial images into one (paper 3.3.2).

COMPOSITORS maps composite.method to a function
``f(comm, rect, partial, order, width, height, root=0) -> CompositeResult``:
every rank hands in its partial image over its screen rectangle and the
blocks' front-to-back visibility order; the root gets the final image.  One
module per algorithm, as in miniGraphics; the shared image code in image.py.
"""

from __future__ import annotations

from .direct_send import direct_send
from .image import CompositeResult, over, tile_rows

COMPOSITORS = {"direct-send": direct_send}

__all__ = ["COMPOSITORS", "CompositeResult", "direct_send", "over", "tile_rows"]
