"""Atomic file writes: a temporary file beside the target, then a rename, so a reader (or a killed
writer's rerun) sees the old file or the new one, never a partial one."""

from __future__ import annotations

import errno
import os
import re
import shutil
import socket
import uuid
from collections.abc import Callable
from contextlib import contextmanager, nullcontext, suppress
from pathlib import Path

from segprep.errors import write_error
from segprep.interrupts import deferred_interrupts

TMP_MARK = ".segprep-tmp-"  # infix of the temporary files of atomic writes
NAME_MAX = 255  # bytes in one file name on the file systems segprep writes to (ext4, xfs, NFS, Lustre)


def atomic_write(path: Path, data, durable: bool = True, exclusive: bool = False) -> None:
    """Write `data` (bytes-like) to `path` atomically (atomic_path). With `exclusive`, an existing file is kept
    (FileExistsError). A failed write raises `write_error(path, ...)` and leaves no temporary file."""
    try:
        with atomic_path(path, durable, exclusive) as tmp:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            try:
                view = memoryview(data).cast("B")
                while view:
                    view = view[os.write(fd, view):]
            finally:
                os.close(fd)
    except FileExistsError:
        raise
    except OSError as e:
        raise write_error(path, e) from None


@contextmanager
def atomic_path(path: Path, durable: bool = True, exclusive: bool = False, suffix: str = ""):
    """Yield a temporary path beside `path` for the block to write, then rename it to `path`; a block that
    raises leaves no temporary file and `path` as it was. `suffix` ends the temporary name (a writer that takes
    the format from it, e.g. ".png").

    With `durable`, the file is fsynced before the rename and its directory after, so the rename order survives
    a power loss too. With `exclusive`, an existing `path` is kept (FileExistsError)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(temporary_name(path.name, suffix))
    try:
        yield tmp
        if durable:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        if exclusive:
            os.link(tmp, path)  # fails if path exists
            os.unlink(tmp)
        else:
            os.replace(tmp, path)
    except BaseException:
        with suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    if durable:
        fsync_dir(path.parent)


def temporary_name(name: str, suffix: str = "") -> str:
    """`.NAME.segprep-tmp-PID-8HEX[suffix]`, unique to this writer; NAME's bytes (os.fsencode: any name the file
    system gave) are cut short where the whole would pass NAME_MAX, so any file name that fits can be written
    atomically."""
    tail = f"{TMP_MARK}{os.getpid()}-{uuid.uuid4().hex[:8]}{suffix}"
    return f".{_cut(name, tail)}{tail}"


def _cut(name: str, tail: str) -> str:
    """NAME's bytes cut short so that `.NAME` + `tail` fits NAME_MAX."""
    return os.fsdecode(os.fsencode(name)[:NAME_MAX - 1 - len(os.fsencode(tail))])


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse fsync on directories
        pass
    finally:
        os.close(fd)


# ---- whole directories ----------------------------------------------------------------------------

def moved_aside(target: Path) -> list[Path]:
    """What swap_directory moved aside for `target` and did not get to delete (its process was killed after the
    first rename, or while deleting), by name."""
    name = re.compile(rf"\.{re.escape(target.name)}\.old-\d+-[0-9a-f]{{8}}")
    try:
        return sorted(p for p in target.parent.iterdir() if name.fullmatch(p.name))
    except OSError:
        return []


BUILD_MARK = ".build-"  # `.NAME.build-HOST-PIDNS-PID-8HEX`: a directory built beside NAME (build_directory)
_BUILT_HERE: set[Path] = set()  # the build directories this process made


def _pid_namespace() -> int:
    """The inode of this process's PID namespace (a container has its own: its PIDs mean nothing outside); 0 where
    there is no /proc."""
    try:
        return os.stat("/proc/self/ns/pid").st_ino
    except OSError:
        return 0


def _builder() -> str:
    """`HOST-PIDNS` of this process: where its PIDs can be checked."""
    return f"{socket.gethostname()}-{_pid_namespace()}"


def _build_prefix(name: str) -> str:
    """`.NAME.build-`, NAME cut short so that the whole name fits NAME_MAX with any PID (temporary_name)."""
    longest = f"{BUILD_MARK}{socket.gethostname()}-{'9' * 20}-{'9' * 20}-{'f' * 8}"  # 20 digits: any PID, PIDNS
    return f".{_cut(name, longest)}{BUILD_MARK}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (OSError, OverflowError):  # EPERM: another user's process; no PID that large: not a name we gave
        return True
    return True


def dead_builds(target: Path) -> list[Path]:
    """The build directories of `target` (build_directory) whose process was killed (SIGKILL, the out-of-memory
    killer): made on this host in this PID namespace, by a PID that runs nothing now. Another host's or another
    namespace's (a container, also one since restarted) are not listed: their PIDs cannot be checked from here."""
    prefix = _build_prefix(target.name)
    here = re.compile(rf"{re.escape(_builder())}-(\d+)-[0-9a-f]{{8}}")
    try:
        names = [p.name for p in target.parent.iterdir() if p.name.startswith(prefix)]
    except OSError:
        return []
    found = [(target.parent / name, here.fullmatch(name[len(prefix):])) for name in names]
    # this PID's own, not made by this process: a former one's (a container's PID 1 after a restart of its process)
    return sorted(path for path, m in found if m and path not in _BUILT_HERE
                  and (int(m[1]) == os.getpid() or not _alive(int(m[1]))))


def build_directory(target: Path) -> Path:
    """A new empty directory beside `target` to build its replacement in, for swap_directory, after deleting the
    builds killed processes left there (dead_builds: a calib, synth or export-sam SIGKILLed mid-build would
    otherwise leave a hidden copy of a store, dataset or model for good). The parent must exist; OSError as
    os.mkdir raises it."""
    for stale in dead_builds(target):
        _remove(stale)
    path = target.with_name(f"{_build_prefix(target.name)}{_builder()}-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    _BUILT_HERE.add(path)  # before it exists: another thread's dead_builds never takes it for a former process's
    path.mkdir()
    return path


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with suppress(OSError):
            path.unlink()


def swap_directory(built: Path, target: Path, hold: Callable = nullcontext, exclusive: bool = False) -> None:
    """Rename the finished directory `built` to `target`, replacing what is there: that is renamed aside first
    and deleted after, with what earlier swaps killed midway left (moved_aside). A Ctrl-C or stop signal waits
    until both renames are done; a failed second rename puts the old `target` back. `hold()`: a context held
    over the renames (the store's group locks). With `exclusive`, a `target` that is there (another process
    made it meanwhile) is kept and FileExistsError raised, in the one rename (an empty directory is replaced)."""
    aside = target.with_name(f".{target.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    swapped, moved = False, False
    try:
        with deferred_interrupts(), hold():
            if exclusive:
                try:
                    os.rename(built, target)  # unlike a check before it, cannot replace what appears meanwhile
                except OSError as e:
                    if e.errno in (errno.EEXIST, errno.ENOTEMPTY, errno.ENOTDIR, errno.EISDIR):
                        raise FileExistsError(errno.EEXIST, "exists", str(target)) from None
                    raise
            else:
                if os.path.lexists(target):
                    os.replace(target, aside)
                    moved = True
                try:
                    os.replace(built, target)
                except OSError:
                    if moved and not os.path.lexists(target):
                        os.replace(aside, target)
                    raise
            swapped = True
    finally:
        if swapped:  # also when a Ctrl-C held back above is raised now
            for path in moved_aside(target):  # this swap's, and those of swaps killed before deleting theirs
                _remove(path)
