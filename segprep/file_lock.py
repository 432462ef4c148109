"""An advisory lock between processes, on any machine that shares the file system: fcntl.flock on a file."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import socket
from pathlib import Path

from segprep.errors import InputError, write_error

__all__ = ["FileLock", "LockingUnsupported"]


class LockingUnsupported(InputError):
    """The file system refuses flock (NFS mounted nolock, Lustre without -o flock)."""


class FileLock:
    """An fcntl.flock on a lock file; while held exclusively, the file records who holds it, for error messages
    (it is emptied on release)."""

    def __init__(self, path: Path):
        self.path = path
        self.fd: int | None = None
        self._owner: int | None = None  # the pid that locked: a forked child's copy must not unlock it
        self._wrote = False  # an exclusive lock records its holder in the file

    def acquire(self, exclusive: bool = True, blocking: bool = True) -> bool:
        if self.fd is None:
            try:
                self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            except OSError as e:
                raise write_error(self.path, e, "cannot open the lock file") from None
        flags = (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | (0 if blocking else fcntl.LOCK_NB)
        try:
            fcntl.flock(self.fd, flags)
        except OSError as e:
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                return False
            raise LockingUnsupported(self.path, f"cannot lock ({e.strerror}): the file system must support flock "
                                                "between all writers (e.g. mount Lustre with -o flock)") from None
        if exclusive or self._wrote:  # (an exclusive lock made shared names no holder any more)
            os.ftruncate(self.fd, 0)
        if exclusive:
            os.pwrite(self.fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        self._owner, self._wrote = os.getpid(), exclusive
        return True

    def holder(self) -> str:
        try:
            return self.path.read_text().strip() or "another process"
        except OSError:
            return "another process"

    def release(self) -> None:
        if self.fd is not None:
            fd, owner, wrote = self.fd, self._owner, self._wrote
            self.fd, self._owner, self._wrote = None, None, False
            try:
                # forked children (DataLoader workers) share this open file description: closing our
                # descriptor alone would leave it locked while they live
                if owner == os.getpid():
                    if wrote:  # no stale holder for the next message, and stores compare file for file
                        with contextlib.suppress(OSError):
                            os.ftruncate(fd, 0)
                    fcntl.flock(fd, fcntl.LOCK_UN)
            finally:
                os.close(fd)

    __del__ = release  # a lock nobody holds any more is released
