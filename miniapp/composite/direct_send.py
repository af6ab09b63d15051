"""Direct-send compositing (paper 3.3.2; Eilemann & Pajarola).

The screen region that the blocks cover is cut into one strip per rank that
has something to show; every such rank sends the part of its partial image
that falls in strip t to the rank that owns it, which composites the pieces
front to back in the blocks' visibility order (exact for a grid of boxes, see
Decomposition.visibility_order), and the strips are gathered at the root.
Premultiplied "over": C = C_front + (1 - A_front) C_back.  One round of all
n ranks of rounds.py (n - 1 messages per rank at most, then the gather);
the messages are sparse (image.encode), ranks with an empty image stay out.
"""

from __future__ import annotations

from .image import CompositeResult
from .rounds import composite_in_rounds


def schedule(n: int) -> tuple[int, list[int]]:
    """No fold; one round of all n (none for one)."""
    return n, [n] if n > 1 else []


def direct_send(comm, rect, partial, order: list[int], width: int, height: int,
                root: int = 0) -> CompositeResult:
    """Composite every rank's partial image over its screen rectangle `rect`
    (x, y, w, h) into the full image at `root`."""
    return composite_in_rounds(comm, rect, partial, order, width, height, schedule, root)
