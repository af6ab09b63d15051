"""Radix-k compositing (Peterka et al. 2009; IceT's default with k = 8).

Rounds over the visibility order (rounds.py) with groups of up to k ranks:
m = f_0 f_1 ... f_r, each f_s <= k; in round s each group of f_s ranks cuts
the region it holds into f_s strips, each rank receives its strip from the
f_s - 1 others (direct send within the group) and composites it.  k = 2 is
binary swap; k >= n is direct send.  m is the largest number <= n whose
prime factors are all <= k (n itself when it has no larger prime factor);
the n - m others fold into their neighbours first.  The factors are taken
greedily, each the largest divisor <= k of what is left.
"""

from __future__ import annotations

from .image import CompositeResult
from .rounds import composite_in_rounds


def _smooth(m: int, k: int) -> bool:
    for p in range(2, k + 1):
        while m % p == 0:
            m //= p
    return m == 1


def schedule_for(k: int):
    def schedule(n: int) -> tuple[int, list[int]]:
        m = next(c for c in range(n, 0, -1) if _smooth(c, k))
        factors, rest = [], m
        while rest > 1:
            f = max(d for d in range(2, min(k, rest) + 1) if rest % d == 0)
            factors.append(f)
            rest //= f
        return m, factors
    return schedule


def radix_k(comm, rect, partial, order: list[int], width: int, height: int,
            root: int = 0, radix: int = 8) -> CompositeResult:
    """Composite every rank's partial image over its screen rectangle `rect`
    (x, y, w, h) into the full image at `root`, by radix-k with k = radix."""
    if radix < 2:
        raise ValueError(f"radix-k needs k >= 2, got {radix}")
    return composite_in_rounds(comm, rect, partial, order, width, height,
                               schedule_for(radix), root)
