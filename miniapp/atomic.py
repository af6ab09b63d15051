"""Atomic file writes: every file the miniapp writes (images, timing CSVs,
study results) goes to a temporary name beside its target and is renamed
over it only when complete, so a failed run leaves no half-written file.
A file that several processes update at once (a study's timings CSV,
appended to by concurrent batch jobs) is read, rewritten and replaced under
`locked`, so no process replaces it with a copy that lacks another's rows."""

from __future__ import annotations

import fcntl
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

from .errors import OutputError


def check_writable(path: str | Path) -> Path:
    """Before a run: `path`'s folder takes new files (the temporary name beside
    `path`, a lock file), so that a read-only or foreign folder is one line up
    front, not a failure after the work. A read-only file system counts, for
    root too (access(2) reports EROFS)."""
    path = Path(path)
    folder = path.parent
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: folder {folder} is not writable")
    return path


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp"):
    """Yield a temporary path beside `path`; on success it replaces `path`
    (mode 0666 & ~umask, not mkstemp's 0600), on any failure it is removed."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write(path: str | Path, write, mode: str = "wb") -> Path:
    """write(f) into `path` atomically, creating its folder if needed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, mode) as f:
        write(f)
    return path


@contextmanager
def locked(path: str | Path):
    """An exclusive lock for updating `path`: flock on `path`.lock beside it
    (kept, not removed: a lock file removed while another process waits on
    it would let a third lock a new one).  The target itself cannot be the
    lock, since the update replaces it with a new file."""
    with open(str(path) + ".lock", "a") as lk:
        fcntl.flock(lk, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lk, fcntl.LOCK_UN)
