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


def append_text(path: str | Path, text: str) -> None:
    """Append `text` (whole CSV rows) to the file at `path`, under the
    caller's lock (locked): one write, then fsync.  A study's CSV grows by
    one run at a time to millions of rows, so rewriting it for every run
    (atomic_path) cost time and memory in its size (4 s and 533 MB a run at
    100 k rows).  A last line without its line end, a row cut short by a
    writer killed in its write, is dropped first (the file cut back to its
    last line end), so that no reader meets a row of missing fields."""
    with open(path, "r+b") as f:
        end = f.seek(0, os.SEEK_END)
        keep = end
        while keep > 0:                 # back to the last line end
            start = max(0, keep - 65536)
            f.seek(start)
            chunk = f.read(keep - start)
            cut = max(chunk.rfind(b"\n"), chunk.rfind(b"\r"))
            if cut == len(chunk) - 1 and keep == end:
                break                   # ends with its line end: nothing to drop
            if cut >= 0:
                keep = start + cut + 1
                break
            keep = start
        data = text.encode()
        if keep == 0 and end > 0:       # one line, no line end: the header; end it
            keep, data = end, b"\r\n" + data
        if keep != end:
            f.truncate(keep)
        f.seek(keep)
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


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
