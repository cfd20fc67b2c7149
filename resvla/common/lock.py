"""One writer per directory: an advisory lock (`fcntl.flock`) on `DIR/.resvla.lock`.

    with DirLock(run_dir, "training run"):
        ...  # nobody else holding DirLock(run_dir) runs at the same time

The lock belongs to an open file, so the kernel drops it when the holder exits in any
way (return, exception, SIGKILL, a crash): a lock file left behind by a dead process
is stale by construction and the next `DirLock` takes it (and says so). While held, the
file names its holder (pid, host, command, start time); a second writer is refused with
a `UserError` that quotes it. The file itself is never deleted (deleting a flock file
lets two processes hold locks on two different inodes), only emptied on release.

`waiting_lock(path)` is the blocking kind, for work that a second process should wait for and then reuse
(a cache entry being built) rather than be refused.

flock is advisory and per host: it guards against a second `resvla` process, not against
other programs, and on a network file system shared by several hosts it may not hold
across them (the holder's host is in the message for that reason).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path

from resvla.errors import UserError

LOCK_FILE = ".resvla.lock"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _describe(holder: dict) -> str:
    if not holder:
        return "another process (it has not written its name yet)"
    started = holder.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)) if isinstance(started, (int, float)) else "?"
    return (f"pid {holder.get('pid', '?')} on {holder.get('host', '?')} since {when}: "
            f"{holder.get('command', '?')}")


def read_holder(directory: str | Path) -> dict:
    """What the lock file of `directory` says about its holder ({} when empty, absent or garbled)."""
    try:
        text = (Path(directory) / LOCK_FILE).read_text()
        holder = json.loads(text) if text.strip() else {}
    except (OSError, ValueError):
        return {}
    return holder if isinstance(holder, dict) else {}


class DirLock:
    """Exclusive, non-blocking lock of `directory` (created if missing) for `what` (a noun for
    messages, e.g. "training run"). Re-entrant within one object: `acquire` twice is one hold."""

    def __init__(self, directory: str | Path, what: str = "directory"):
        self.directory, self.what = Path(directory), what
        self.path = self.directory / LOCK_FILE
        self._fd: int | None = None
        self.stale: dict = {}  # the previous holder's record, when it died holding the lock

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> DirLock:
        if self._fd is not None:
            return self
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as e:
            raise UserError(f"cannot lock {self.directory} ({self.what}): {e.strerror or e}") from e
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise UserError(f"cannot lock {self.directory} ({self.what}): {e.strerror or e}") from e
            raise UserError(f"{self.directory} is in use by another {self.what}: {_describe(read_holder(self.directory))}"
                            f"; wait for it to finish or stop it (lock file {self.path})") from None
        previous = read_holder(self.directory)
        if previous and not (previous.get("host") == socket.gethostname() and previous.get("pid") == os.getpid()):
            # Someone held it and is gone (the kernel released its flock): a stale lock.
            self.stale = previous
            alive = isinstance(previous.get("pid"), int) and _alive(previous["pid"])
            if previous.get("host") == socket.gethostname() and not alive:
                print(f"note: {self.directory}: took over the stale lock of {_describe(previous)} "
                      "(that process is gone)", file=sys.stderr)
        holder = {"pid": os.getpid(), "host": socket.gethostname(),
                  "command": " ".join([os.path.basename(sys.argv[0] or "python"), *sys.argv[1:]])[:500],
                  "started": round(time.time(), 3), "what": self.what}
        data = (json.dumps(holder) + "\n").encode()
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, data, 0)
        except OSError:
            pass  # a full disk: the lock itself still holds, only its label is missing
        self._fd = fd
        return self

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)

    def __enter__(self) -> DirLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self):  # an object dropped without release (a failed constructor): let go
        with contextlib.suppress(Exception):
            self.release()


@contextlib.contextmanager
def waiting_lock(path: str | Path, on_wait=None):
    """Exclusive and blocking flock on the file `path` (created if missing); `on_wait()` is called once when
    another holder makes it wait. The kernel drops it when its holder dies, so a killed holder locks nothing."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if on_wait is not None:
                on_wait()
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)
