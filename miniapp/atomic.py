"""Atomic file writes: every file the miniapp writes (images, timing CSVs,
study results) goes to a temporary name beside its target and is renamed
over it only when complete, so a failed run leaves no half-written file.
A file that several processes update at once (a study's timings CSV,
appended to by concurrent batch jobs) is read, rewritten and replaced under
`locked`, so no process replaces it with a copy that lacks another's rows."""

from __future__ import annotations

import fcntl
import os
import shutil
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
    caller's lock (locked), atomically: the old bytes copied as they are
    (no parsing) and the new rows after them go to a temporary file that
    replaces it, so a reader sees the file before or after, and a writer
    killed half way leaves it as it was (an append in place left a run's
    rows half written, which a done check then counted).  A study's CSV
    grows to millions of rows: parsing and writing it again for every run
    cost 3.5 s and 456 MB a run at 100 k rows (40 MB), the copy and its
    fsync 0.09-0.15 s.  A last line without its line end is ended first;
    the copies of killed writers before it are removed."""
    path = Path(path)
    if path.is_symlink():
        path = path.resolve()
    # A temporary copy left by a writer killed before its rename: under the
    # lock no live writer has one, so it is garbage of the CSV's size.
    for stale in path.parent.glob(f".{path.name}.*.tmp"):
        stale.unlink(missing_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as out:
        last = b"\n"
        if path.exists():
            with open(path, "rb") as old:
                shutil.copyfileobj(old, out, 1 << 20)
                if old.tell() > 0:
                    old.seek(-1, os.SEEK_END)
                    last = old.read(1)
        if last not in (b"\n", b"\r"):
            out.write(b"\r\n")
        out.write(text.encode())
        out.flush()
        os.fsync(out.fileno())


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp"):
    """Yield a temporary path beside `path`; on success it replaces `path`
    (a symbolic link's target, not the link), on any failure it is removed.
    The new file takes the old one's mode and, where this process may give
    it, its owner and group (a study's CSV shared by a group stays
    readable to it); a new path takes mode 0666 & ~umask, not mkstemp's
    0600."""
    path = Path(path)
    if path.is_symlink():
        path = path.resolve()
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        try:
            st = os.stat(path)
        except FileNotFoundError:
            st = None
        if st is None:
            mask = os.umask(0)
            os.umask(mask)
            os.chmod(tmp, 0o666 & ~mask)
        else:
            os.chmod(tmp, st.st_mode & 0o7777)
            try:
                os.chown(tmp, st.st_uid, st.st_gid)
            except OSError:                 # not ours to give: this user's file
                pass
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
    lock, since the update replaces it with a new file.  A symbolic link's
    target is locked, so writers through the link and through the target
    share one lock."""
    path = Path(path)
    if path.is_symlink():
        path = path.resolve()
    with open(str(path) + ".lock", "a") as lk:
        fcntl.flock(lk, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lk, fcntl.LOCK_UN)
