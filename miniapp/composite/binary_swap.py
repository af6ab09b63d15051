"""Binary-swap compositing (Ma et al. 1994; IceT's bswap, miniGraphics).

log2 m rounds over the visibility order (rounds.py): in each, the ranks pair
up (position j with j xor 2^s), each keeps half of the region the pair
holds and sends the other half to its partner, and composites the half it
keeps (the front pair member's piece over the back one's).  After the last
round each of the m ranks holds 1/m of the image, composited over every
block; the pieces go to the root.  m is the largest power of two <= n (the
ranks with something to show); the n - m others fold into their
neighbours first.
"""

from __future__ import annotations

from .image import CompositeResult
from .rounds import composite_in_rounds


def schedule(n: int) -> tuple[int, list[int]]:
    """m = the largest power of two <= n, rounds of 2."""
    m = 1 << (n.bit_length() - 1)
    return m, [2] * (m.bit_length() - 1)


def binary_swap(comm, rect, partial, order: list[int], width: int, height: int,
                root: int = 0) -> CompositeResult:
    """Composite every rank's partial image over its screen rectangle `rect`
    (x, y, w, h) into the full image at `root`, by binary swap."""
    return composite_in_rounds(comm, rect, partial, order, width, height, schedule, root)
