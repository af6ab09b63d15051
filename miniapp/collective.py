"""One error on every rank: `agree` runs a rank's own work and shares its
outcome, so that a failure on one rank is raised on all of them and none
waits forever in the next collective (pipeline, the shadow volume, InSitu,
the drivers)."""

from __future__ import annotations

from .errors import AgreedError, MiniappError
from .timing import waiting


def agree(comm, fn, *args, **kwargs):
    """Run fn on every rank; if it fails on any rank, raise on every rank the
    first failing rank's message (so no rank waits forever in a collective)."""
    import pyopencl as cl
    err, out = None, None
    try:
        out = fn(*args, **kwargs)
    except MiniappError as e:
        err = str(e)
    except (OSError, ValueError, MemoryError, cl.Error) as e:   # cl.Error: the device's
        err = f"{type(e).__name__}: {e}"
    with waiting():                              # for the slowest rank's fn
        errs = comm.allgather(err)
    for e in errs:
        if e is not None:
            raise AgreedError(e)
    return out
