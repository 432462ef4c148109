"""Errors that mean "the input is wrong", as opposed to a bug.

The CLI turns an `InputError` into one line on stderr, `error: <file>: <problem>`, and exit code 2,
and an OSError into one line naming its file: exit 1 for the environment failing (disk full, I/O error), exit 2 for a
file this user may not read or a location it cannot write (failure_line).
"""

from __future__ import annotations

import codecs
import errno
import os
import stat
from pathlib import Path


class InputError(Exception):
    """Bad input: a missing or malformed file, an incompatible store, a bad option value."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(self.message)

    @property
    def message(self) -> str:
        return self.problem if self.path is None else f"{self.path}: {self.problem}"


class TrainingDiverged(Exception):
    """Training produced a non-finite loss or weights; the run stops before saving them (one line, exit 1)."""


class ProcessLost(Exception):
    """A process the run depends on died: a DataLoader worker (most often the kernel's out-of-memory killer)
    or, under torchrun, another rank; the run stops with its checkpoints as they are (one line, exit 1)."""


class PeerFailure(Exception):
    """Another process of a distributed run failed where every process checks its input; this one stops
    with it instead of waiting for it in the next collective. `rank` failed with `message`; the CLI exits
    `exit_code` (that process's own: 2 for bad input) and prints the line only on rank 0 (`this_rank`),
    since the failing process prints its own."""

    def __init__(self, rank: int, message: str, exit_code: int, this_rank: int):
        self.rank, self.message, self.exit_code, self.this_rank = rank, message, exit_code, this_rank
        super().__init__(f"rank {rank}: {message}")


class SegprepWarning(UserWarning):
    """Something the user should know that does not stop the command; the CLI prints it as one line."""


class CarriedInputError:
    """An InputError as data, for a DataLoader worker to return instead of raising: torch re-raises a
    worker's exception as its type called with the formatted traceback, which InputError cannot take (the
    user would see a TypeError, exit 1, instead of the file and the problem)."""

    def __init__(self, e: InputError):
        self.path, self.problem = e.path, e.problem

    def error(self) -> InputError:
        return InputError(self.path, self.problem)


def read_text(path: str | Path, what: str = "file") -> str:
    """The text of the UTF-8 file `path` (a leading byte-order mark dropped), for every reader of a text input.

    A file that cannot be read or is not UTF-8 is bad input: InputError naming `path`, with "cannot read the
    {what} (reason)" or "not UTF-8 text (byte 0xNN at offset N, line L)"; the offset counts from the file's
    start, so a hex dump finds the byte.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot read the {what} ({e.strerror or e})") from None
    try:
        return data.decode("utf-8-sig")  # -sig: drops the byte-order mark some Windows editors write
    except UnicodeDecodeError as e:
        at = e.start + (len(codecs.BOM_UTF8) if data.startswith(codecs.BOM_UTF8) else 0)  # counted after a BOM
        line = data.count(b"\n", 0, at) + 1
        raise InputError(path, f"not UTF-8 text (byte 0x{data[at]:02x} at offset {at}, line {line})") from None


def file_stat(path: str | Path, missing: str) -> os.stat_result:
    """The stat of the input file `path` (links followed), for every reader that sizes or opens a data file.

    Nothing there is InputError(path, `missing`); a directory (or a FIFO, a device) in its place is bad input
    too: its st_size (a directory's 4096 bytes) is no file size, so a reader would count 256 points in it, or
    mistake it for a missing file. The check reads the st_mode of the stat a reader takes anyway: no extra call.
    """
    try:
        st = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):  # NotADirectoryError: a file where a parent directory is
        raise InputError(path, missing) from None
    except OSError as e:  # no permission to search a parent, a symlink loop: unusable input, as read_text says
        raise InputError(path, f"cannot read the file ({e.strerror or e})") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(path, "is a directory, not a file" if stat.S_ISDIR(st.st_mode) else "is not a regular file")
    return st


# a location this user cannot write (permission, read-only file system), or one a file or directory is in the
# way of (EEXIST: the path is a file; ENOTDIR: a parent is; EISDIR: a file's path is a directory), or a name too
# long for the file system: bad input
NOT_WRITABLE = (errno.EACCES, errno.EPERM, errno.EROFS, errno.EEXIST, errno.ENOTDIR, errno.EISDIR, errno.ENAMETOOLONG)


def is_corrupt_chunk(e: BaseException) -> bool:
    """`e` is zarr failing to decode a chunk file: its CRC-32C (segprep's chunks, every shard index) or codec."""
    text = str(e)
    return isinstance(e, (ValueError, RuntimeError)) and ("checksum do not match" in text
                                                          or "decompression error" in text.lower())


def failure_line(e: BaseException, store: str | None = None) -> tuple[str, int]:
    """How the CLI tells a failure: the text after "error: ", on one line (OpenCV's and zarr's messages span
    several), and the exit code (2: bad input, 1: the rest). `store`: the command's --store, named for a corrupt
    chunk."""
    text, code = _failure(e, store)
    return " ".join(text.split()), code


def _failure(e: BaseException, store: str | None) -> tuple[str, int]:
    if isinstance(e, InputError):
        return e.message, 2
    if is_corrupt_chunk(e):  # a read that does not name its array: `inspect --verify` finds the file
        where = f"{store}: the store" if store else "a store"
        return (f"{where} holds a corrupt data file ({e}); `segprep inspect {store or 'STORE'} --verify` names "
                "it (then copy the store again, or recompute that group)"), 2
    if isinstance(e, (TrainingDiverged, ProcessLost)):
        return str(e), 1
    if isinstance(e, OSError):  # the environment failed (disk full, I/O error): the file, then the problem
        # a file this user may not read is unusable as given, as one it may not write (write_error)
        code = 2 if e.errno in (errno.EACCES, errno.EPERM) else 1
        return (f"{e.filename}: " if e.filename else "") + str(e.strerror or e), code
    return f"{type(e).__name__}: {e}", 1


def write_error(path: str | Path, e: OSError, what: str = "cannot write") -> Exception:
    """The exception to raise for a failed write of `path`, as the CLI reports it (one line naming `path`).

    A location this user cannot write (permission denied, read-only file system) or that a file is in the
    way of is bad input, like any other unusable argument: InputError (exit code 2). Anything else -- disk
    full, file size limit, I/O error -- is the environment failing: an OSError that names `path` (exit 1).
    """
    in_the_way = e.errno == errno.EEXIST and e.filename and Path(e.filename) != Path(path)
    where = f": {e.filename}" if in_the_way else ""  # a file where a parent directory of `path` should be
    problem = f"{what} ({e.strerror or e}{where})"
    if e.errno in NOT_WRITABLE:
        return InputError(path, problem)
    return OSError(e.errno, problem, str(path))


def os_error_in(e: BaseException) -> OSError | None:
    """The OSError behind `e` (itself, or its cause / context: torch.save reports a failed write as a
    RuntimeError raised while handling the file's OSError), or None."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, OSError):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None
