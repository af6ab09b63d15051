"""Compositing of the ranks' partial images into one (paper 3.3.2).

COMPOSITORS maps composite.method to a function
``f(comm, rect, partial, order, width, height, root=0, **options) -> CompositeResult``:
every rank hands in its partial image over its screen rectangle and the
blocks' front-to-back visibility order; the root gets the final image.  One
module per algorithm, as in miniGraphics (direct_send, binary_swap,
radix_k); what they share, rounds over the visibility order, in rounds.py,
the image code in image.py.  `compositor(spec)` binds a scene's
[composite] options.
"""

from __future__ import annotations

import functools

from .binary_swap import binary_swap
from .direct_send import direct_send
from .image import CompositeResult, over, tile_rows
from .radix_k import radix_k

COMPOSITORS = {"direct-send": direct_send, "binary-swap": binary_swap, "radix-k": radix_k}


def compositor(spec):
    """The function for a scene's CompositeSpec (method, radix)."""
    fn = COMPOSITORS[spec.method]
    return functools.partial(fn, radix=spec.radix) if spec.method == "radix-k" else fn


__all__ = ["COMPOSITORS", "CompositeResult", "binary_swap", "compositor", "direct_send",
           "over", "radix_k", "tile_rows"]
