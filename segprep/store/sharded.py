"""View-sharded store groups: per-view arrays that many processes fill at once, one Zarr shard at a time.

Groups such as `masks` and `rays` hold one row per row of group `views`. Computing them takes
days on several machines, so they are written differently from the calib tables:

Layout
    Every array has shape (V, *row_shape) and Zarr v3 sharding with S views per shard
    (`views_per_shard`): shard j holds views j*S .. min((j+1)*S, V) - 1 of every array, one file per
    array and shard (`<array>/c/<j>/0/...`); inside it one chunk per view, or one for the shard's
    rows of an array of small rows (`chunk_rows`). A boolean array `done` (same sharding)
    says which views are complete. Attributes: `count` (V), `views_per_shard` (S),
    `views_fingerprint` (sha256 of the views' image paths and sizes), `every_chunk_stored` (each
    written shard has a file in every array, even one of fill values only, so an absent file is lost
    data: segprep/store/integrity.py), plus the caller's.

Work split (`shard=(K, N)`)
    Process K of N owns the shards j with j % N == K (round robin, so every process gets early
    and late parts of the dataset). Processes own disjoint files; none ever writes a file another
    one writes, so N processes (GPUs, machines, a SLURM array) can fill one store at the same time.

Writes
    A shard is computed completely in memory, then each array's shard file is written, then its
    `done` shard file: a view's data is on disk before its done flag. Every file is written to a
    temporary name beside it and renamed into place (`AtomicLocalStore`), with fsync, so a SIGKILL
    (or power loss) at any moment leaves each file either old or new, never torn: an interrupted
    job loses only the shard in progress. Creating, replacing or deleting the group is a directory
    rename, so the group is always either absent or complete.

Locks (fcntl.flock under STORE/.segprep/locks/; needs a file system where flock works between
all the machines: local disks, NFSv4, Lustre mounted with -o flock)
    `<group>.create.lock`  held (exclusive, blocking, for a moment) while a process checks, creates
                           or replaces the group, so N processes starting together create it once;
                           the others check that their attributes equal the group's.
    `<group>.use.lock`     held shared by every writer for its lifetime; replacing or deleting the
                           group needs it exclusively, so --overwrite never pulls a group from
                           under a running writer.
    `calib --overwrite` takes every group's use and create locks (hold_every_group) to replace the
    whole store; a job checks, under its create lock and again under its use lock, that the store is
    still the one it read (store_identity).
    `<group>.shard-<j>.lock`  held exclusively while shard j is computed and written; a second
                           writer of the same shard gets ShardHeld: the jobs leave the shard to
                           the holder and go on with their other shards.

Modes
    "create"    the group must not exist -- except with N > 1, where a group with the same
                attributes whose views of this process are all still undone is joined (that is
                how N processes started together share one group).
    "resume"    create the group, or continue it: views marked done are kept and skipped. An
                existing group with other attributes is refused, naming the attribute. A written
                shard of this process that lost a data file (an incomplete copy) is marked not done
                and recomputed whole, with a warning (`recompute_lost`); "create" with N > 1 refuses
                such a group.
    "overwrite" N == 1: delete and recreate the group. N > 1: recreate it if its attributes differ,
                else keep the other processes' shards and recompute this process's.
"""

from __future__ import annotations

import asyncio
import errno
import hashlib
import json
import math
import os
import shutil
import uuid
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import zarr
from zarr.storage import LocalStore

from segprep.atomic_file import TMP_MARK, atomic_write, fsync_dir
from segprep.errors import InputError, SegprepWarning, write_error
from segprep.file_lock import FileLock
from segprep.store.integrity import (
    CHUNK_COMPRESSORS, EVERY_CHUNK_STORED, STORE_EVERY_CHUNK, arrays_without_metadata, missing_files_error,
    missing_shard_files, nonempty_file, remedy_for, rows_per_file, unreadable_metadata)
from segprep.store.zarr_io import remove_failed_build

WORK_DIR = ".segprep"  # under the store root: locks/ and tmp/ (staging and trash of whole groups)
MODES = ("create", "resume", "overwrite")
DEFAULT_VIEWS_PER_SHARD = 16
LARGE_GROUP_VIEWS, LARGE_VIEWS_PER_SHARD = 65_536, 96


def default_views_per_shard(rows: int) -> int:
    """Views per shard of a new group of `rows` views: 16, or 96 above 65,536 views (nuScenes trainval: 204k).
    Reading a per-view scalar column (done, count, ...) costs ~0.7 ms per shard file, which every job start,
    resume and `inspect` pays (8 s a column at 16 views per shard on trainval), and a store holds ~32 inodes per
    shard; 96, a multiple of nuScenes' 6 cameras, also keeps each scan's 6 views in one shard (views are stored scan
    by scan, 6 each): `rays` reads no scan twice. The cost: a masks job holds a shard (~0.3 GB at 1600x900) and
    writes the one before in the background, and a killed job redoes up to 96 views."""
    return LARGE_VIEWS_PER_SHARD if rows > LARGE_GROUP_VIEWS else DEFAULT_VIEWS_PER_SHARD


class AtomicLocalStore(LocalStore):
    """A Zarr LocalStore whose every file write is atomic and durable (temporary file, fsync, rename), see
    atomic_write."""

    async def _prepare(self) -> None:
        if not self._is_open:
            await self._open()
        self._check_writable()

    async def set(self, key: str, value) -> None:
        await self._prepare()
        await asyncio.to_thread(atomic_write, self.root / key, value.to_bytes())

    async def set_if_not_exists(self, key: str, value) -> None:
        await self._prepare()
        try:
            await asyncio.to_thread(atomic_write, self.root / key, value.to_bytes(), exclusive=True)
        except FileExistsError:
            pass

    def set_sync(self, key: str, value) -> None:
        self._ensure_open_sync()
        self._check_writable()
        atomic_write(self.root / key, value.to_bytes())


# --------------------------------------------------------------------------------------------
# Locks
# --------------------------------------------------------------------------------------------

def _lock_path(store: str | Path) -> Path:
    return Path(store) / WORK_DIR / "locks"


def _lock_dir(store: Path) -> Path:
    path = _lock_path(store)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise write_error(store, e, f"cannot create the lock directory {path}") from None
    return path


class ShardHeld(InputError):
    """`ShardedGroup.claim` of a shard another process is writing. The jobs leave the shard to it and go on."""


def left_to_others(held: list[int], error: ShardHeld) -> None:
    """Warn, once per job (at its first shard held by another process), that such shards are left to it."""
    if len(held) == 1:
        warnings.warn(SegprepWarning(f"{error.message}; this process goes on with its other shards"), stacklevel=3)


def warn_if_left_undone(group: ShardedGroup, held: list[int]) -> None:
    """At the end of a job: warn when shards it left to other processes are not done and no longer held (those
    processes stopped); a shard still held is still being written."""
    free = [j for j in held if not group.shard_done(j, as_stored=True).all() and not group.shard_in_use(j)]
    # read again after the locks: a holder that finished meanwhile wrote its done flags before letting go
    undone = [j for j in free if not group.shard_done(j, as_stored=True).all()]
    if undone:
        warnings.warn(SegprepWarning(
            f"{group.path}: {len(undone)} of the shards left to another process (first: {undone[0]}) are still not "
            "done: if that process stopped, run this command again with --resume"), stacklevel=3)


def store_identity(store: str | Path) -> tuple[int, int] | None:
    """(device, inode) of the store's directory, None where there is none: a `calib --overwrite` puts another
    directory at the path. A job takes it before it reads the store and hands it to ShardedGroup.open, which
    refuses a store replaced before the group's locks kept calib off. On NFS a client may cache the lookup for
    seconds: a swap made on another machine just before can be missed (the locks still refuse any after)."""
    try:
        st = os.stat(store)
    except OSError as e:
        if e.errno in (errno.ENOENT, errno.ESTALE, errno.ENOTDIR):
            return None
        raise
    return st.st_dev, st.st_ino


def _refuse_if_replaced(store: Path, opened_as: tuple[int, int] | None) -> None:
    if opened_as is not None and store_identity(store) != opened_as:
        raise InputError(store, "was replaced (a `segprep calib --overwrite`?) while this job read it, before it "
                                "began to write: rerun the job on the new store")


def hold_for_reading(store: str | Path, name: str) -> FileLock | None:
    """A shared hold on group `name`'s use lock for a process that reads the group as it runs (segprep train):
    while it lasts, an --overwrite that would replace the group is refused (release() ends it). None where the
    group was never written here (no lock directory), or the lock file cannot be opened (a read-only store,
    which cannot be replaced either) or locked (no flock)."""
    path = _lock_path(store)
    if not path.is_dir():
        return None
    lock = FileLock(path / f"{name}.use.lock")
    try:
        lock.acquire(exclusive=False, blocking=True)  # waits only while an --overwrite swaps the group in
    except (InputError, OSError):
        return None
    return lock


def hold_every_group(store: str | Path) -> list[FileLock]:
    """Exclusive holds on the use and create locks of all the store's groups, for replacing the whole store (calib
    --overwrite): InputError naming a group that a segprep process is writing or reading. Release them after.
    Lock files that cannot be opened or locked (a read-only store, no flock) guard nothing and are passed over."""
    path = _lock_path(store)
    holds: list[FileLock] = []
    try:
        for f in sorted([*path.glob("*.use.lock"), *path.glob("*.create.lock")]) if path.is_dir() else ():
            lock = FileLock(f)
            try:
                free = lock.acquire(exclusive=True, blocking=False)
            except (InputError, OSError):
                continue
            if not free:
                lock.release()
                raise InputError(Path(store) / f.name.split(".")[0], "is in use by another segprep "
                                 "process (a masks / rays job writing it, or a train run reading it); not replacing "
                                 "the store (stop that job first)")
            holds.append(lock)
    except BaseException:
        for h in holds:
            h.release()
        raise
    return holds


# --------------------------------------------------------------------------------------------
# The group
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Column:
    """One per-view array: dtype, the shape of one view's row, and the value of unwritten cells."""

    name: str
    dtype: str
    shape: tuple[int, ...] = ()
    fill_value: Any = 0


SMALL_ROW_BYTES = 64  # done, count, origin, ...: one chunk per shard file


def chunk_rows(column: Column, per_shard: int) -> int:
    """Views per chunk inside a shard file: one for a view's maps and ray arrays (a view is read alone), the
    whole shard for small rows, which are read as columns (done, count: every job start, every training item),
    where each chunk costs a round trip through zarr's sharding codec whatever its size. Shards are written
    whole, so a chunk is never rewritten in part."""
    return per_shard if np.dtype(column.dtype).itemsize * math.prod(column.shape) <= SMALL_ROW_BYTES else 1


def views_fingerprint(views: zarr.Group, hw: np.ndarray | None = None) -> str:
    """sha256 of the views table's image paths and sizes (hw (V, 2), read from the table unless given): which
    images a per-view group belongs to."""
    h = hashlib.sha256()
    hw = np.asarray(views["hw"][...] if hw is None else hw, dtype=np.int64)
    for image, (height, width) in zip(views["image"][...].tolist(), hw.tolist()):
        h.update(f"{image}\0{height}\0{width}\n".encode())
    return h.hexdigest()


def parse_shard(text: str) -> tuple[int, int]:
    """'K/N' -> (K, N) with 0 <= K < N; ValueError otherwise."""
    try:
        k, n = (int(p) for p in text.split("/"))
    except ValueError:
        raise ValueError(f"expected K/N (e.g. 0/4), got {text!r}") from None
    if not (n >= 1 and 0 <= k < n):
        raise ValueError(f"need 0 <= K < N, got {text!r}")
    return k, n


def _normal(value):
    """Attributes as they come back from zarr.json (tuples -> lists, numpy scalars -> numbers)."""
    return json.loads(json.dumps(value, default=lambda o: o.item() if hasattr(o, "item") else str(o)))


def _first_difference(old, new, path: str = ""):
    """(path, old, new) of the first difference between two JSON values, or None."""
    if isinstance(old, dict) and isinstance(new, dict):
        for key in list(new) + [k for k in old if k not in new]:
            sub = f"{path}.{key}" if path else str(key)
            if key not in old:
                return sub, "<absent>", new[key]
            if key not in new:
                return sub, old[key], "<absent>"
            found = _first_difference(old[key], new[key], sub)
            if found:
                return found
        return None
    both_nan = isinstance(old, float) and isinstance(new, float) and math.isnan(old) and math.isnan(new)
    if old != new and not both_nan:
        return path, old, new
    return None


class ShardedGroup:
    """An open view-sharded group of a store, as one process K of N writes it (see the module doc).

    Use `ShardedGroup.open(...)` as a context manager; per shard: `with g.claim(j): ... g.write(j, data)`.
    """

    def __init__(self, store: Path, name: str, group: zarr.Group, columns: list[Column], shard: tuple[int, int],
                 recompute: bool, use_lock: FileLock):
        self.store, self.name, self.group, self.columns = store, name, group, columns
        self.path = store / name
        self.shard = shard
        self.recompute = recompute  # overwrite of this process's shards in a shared group
        self.rows = int(group.attrs["count"])
        self.views_per_shard = int(group.attrs["views_per_shard"])
        self._use_lock = use_lock
        # every shard file is written, fill values only or not: an absent one is then lost data (integrity.py)
        self._arrays = {c.name: group[c.name].with_config(STORE_EVERY_CHUNK) for c in columns}

    # ---- opening --------------------------------------------------------------------------

    @classmethod
    def open(cls, store: str | Path, name: str, columns: list[Column], attributes: dict, *, mode: str = "create",
             shard: tuple[int, int] = (0, 1), views_per_shard: int | None = None,
             recompute_lost: bool = True,
             opened_as: tuple[int, int] | None = None) -> ShardedGroup:
        """Create, join, resume or replace group `name` of the store at `store` (already checked).

        `views_per_shard` None: the existing group's, or default_views_per_shard(V) for a new one.
        `recompute_lost` False: a "resume" that does not compute shards refuses lost files as "create" does.
        `opened_as`: the store_identity the caller saw before it read the store (its views, images, scans): a
        store replaced since, before this group's lock keeps a `calib --overwrite` off, is refused (InputError).
        """
        store = Path(store)
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        k, n = shard
        if not (n >= 1 and 0 <= k < n):
            raise InputError(None, f"--shard {k}/{n}: need 0 <= K < N")
        if views_per_shard is not None and views_per_shard < 1:
            raise InputError(None, f"views per shard must be at least 1, got {views_per_shard}")
        if name in ("views", "scans") or not name.isidentifier():
            raise ValueError(f"not a per-view group name: {name!r}")
        reserved = {"done"} & {c.name for c in columns}
        if reserved:
            raise ValueError(f"column names reserved by the writer: {sorted(reserved)}")
        root = zarr.open_group(store=AtomicLocalStore(store), mode="r+", zarr_format=3)
        views = root["views"]
        rows = int(views.attrs["count"])
        fingerprint = views_fingerprint(views)
        columns = list(columns) + [Column("done", "bool", (), False)]
        gpath = store / name
        locks = _lock_dir(store)
        create_lock = FileLock(locks / f"{name}.create.lock")
        use_lock = FileLock(locks / f"{name}.use.lock")
        recompute = False
        lost: list[tuple[int, str]] = []  # (first row, file) absent from a resumed group's written shards
        create_lock.acquire(exclusive=True, blocking=True)
        try:
            _refuse_if_replaced(store, opened_as)  # a swap before this lock, which calib's swap waits for
            tmp = store / WORK_DIR / "tmp"
            _remove_stale(tmp, name)  # staging or trash a killed process left behind
            exists = (gpath / "zarr.json").is_file()
            unreadable = _unreadable_group(root, name) if exists else None  # a damaged zarr.json: (file, problem)
            broken = os.path.lexists(gpath) and (not exists or unreadable is not None)  # e.g. lost in a copy
            exists = exists and unreadable is None
            if broken and mode != "overwrite":
                if unreadable:
                    raise InputError(unreadable[0], f"cannot be read ({unreadable[1]}); "
                                                    f"{remedy_for(unreadable[1], recompute_hint(name))}")
                raise incomplete_error(gpath)
            if exists and mode != "overwrite" and (headless := arrays_without_metadata(gpath)):
                raise incomplete_error(gpath / headless[0], name)
            if views_per_shard is None:
                views_per_shard = default_views_per_shard(rows)
                if exists and (mode != "overwrite" or n > 1):  # N > 1: the siblings' group
                    views_per_shard = int(root[name].attrs.get("views_per_shard", views_per_shard))
            wanted = _normal({"count": rows, "views_per_shard": int(views_per_shard),
                              "views_fingerprint": fingerprint, **attributes})
            if broken:  # nothing to compare its attributes with: replaced, whatever N
                cls._replace(gpath, tmp, use_lock)
            if exists:
                if mode == "create" and n == 1:
                    raise InputError(gpath, "already exists (use --resume to continue it, or --overwrite to "
                                            "recompute it)")
                problem = cls._mismatch(root, name, wanted, columns, rows)
                if mode == "overwrite" and (n == 1 or problem):
                    cls._replace(gpath, tmp, use_lock)
                    exists = False
                elif problem:
                    raise InputError(gpath, f"{problem}; {recompute_hint(name)}" if problem == OTHER_VIEWS else
                                     f"{problem}; run with the same parameters to continue it, or use --overwrite "
                                     "to recompute it")
                elif mode == "overwrite":
                    recompute = True  # N > 1, same attributes: keep the others' shards, redo ours
                    lost = missing_shard_files(gpath, root[name])  # the others' are told
                elif (lost := missing_shard_files(gpath, root[name])) and not (mode == "resume" and recompute_lost):
                    raise missing_files_error(gpath, name, lost, f"copy it again, or {resume_hint(name)}")
                elif mode == "create":  # N > 1: join the group the other processes share, if ours are undone
                    done = np.asarray(root[name]["done"][...], dtype=bool)
                    mine = [i for j in _owned(rows, views_per_shard, shard) for i in
                            _rows(rows, views_per_shard, j)]
                    if done[mine].any():
                        raise InputError(gpath, f"already holds finished views of --shard {k}/{n} (use --resume to "
                                                "continue, or --overwrite to recompute them)")
            if not exists:
                cls._create(store, tmp, name, wanted, columns, rows, views_per_shard)
            try:
                use_lock.acquire(exclusive=False, blocking=True)  # converts an exclusive lock taken above
            except Exception:  # e.g. no lock directory: a new store, without one, may be at the path now
                _refuse_if_replaced(store, opened_as)
                raise
            # a calib that listed the lock files before this job made its own swapped meanwhile
            _refuse_if_replaced(store, opened_as)
            group = zarr.open_group(store=AtomicLocalStore(gpath), mode="r+", zarr_format=3)
        except BaseException:
            use_lock.release()
            raise
        finally:
            create_lock.release()
        opened = cls(store, name, group, columns, shard, recompute, use_lock)
        if lost:
            try:
                opened._forget_lost(lost)
            except BaseException:
                opened.close()
                raise
        if rows and not opened.owned_shards():  # its summary alone would read like a job already finished
            try:
                warnings.warn(SegprepWarning(
                    f"{gpath}: --shard {k}/{n} owns none of its {opened.n_shards} Zarr shards ({views_per_shard} "
                    f"views each), so this process has nothing to do; at most {opened.n_shards} processes get work"),
                    stacklevel=3)
            except BaseException:  # a warnings filter that raises: not with the group's lock held
                opened.close()
                raise
        return opened

    @staticmethod
    def _replace(gpath: Path, tmp: Path, use_lock: FileLock) -> None:
        """Move the group away (it is recreated after), unless a writer or reader holds it."""
        if not use_lock.acquire(exclusive=True, blocking=False):
            raise InputError(gpath, "is in use by another segprep process (a masks / rays job writing it, or a "
                                    "train run reading it); not replacing it (stop that job first)")
        _move_away(gpath, tmp / f"trash-{gpath.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}")

    @staticmethod
    def _mismatch(root: zarr.Group, name: str, wanted: dict, columns: list[Column], rows: int) -> str | None:
        """Why the existing group cannot be continued by this run, or None when it can."""
        try:
            group = root[name]
            have = _normal(dict(group.attrs))
        except Exception as e:  # noqa: BLE001 - any unreadable metadata
            return f"cannot be read ({type(e).__name__}: {e})"
        # how the group's files were written, not what it holds: a group from before the attribute continues
        have.pop(EVERY_CHUNK_STORED, None)
        wanted = {k: v for k, v in wanted.items() if k != EVERY_CHUNK_STORED}
        diff = _first_difference(have, wanted)
        if diff:
            key, old, new = diff
            if key in ("count", "views_fingerprint"):  # no parameters would continue it
                return OTHER_VIEWS
            key = key.removeprefix("parameters.")
            return f"was made with {key}={json.dumps(old)}, this run has {key}={json.dumps(new)}"
        try:
            arrays = dict(group.arrays())
        except Exception as e:  # noqa: BLE001 - an array's zarr.json unreadable
            return f"holds an array whose metadata cannot be read ({type(e).__name__}: {e})"
        for c in columns:
            a = arrays.get(c.name)
            if a is None:
                return f"has no array {c.name!r}"
            if a.shape != (rows, *c.shape) or np.dtype(a.dtype) != np.dtype(c.dtype):
                return f"array {c.name} is {a.dtype} {a.shape}, expected {np.dtype(c.dtype)} {(rows, *c.shape)}"
            per_file = rows_per_file(a)
            if rows and per_file != wanted["views_per_shard"]:  # shard j must be file j of every array
                return f"array {c.name} holds {per_file} views per file, the group's shards {wanted['views_per_shard']}"
        return None

    @staticmethod
    def _create(store: Path, tmp: Path, name: str, attrs: dict, columns: list[Column], rows: int,
                per_shard: int) -> None:
        """Build the group in STORE/.segprep/tmp and rename it into place (atomic)."""
        staging = tmp / f"new-{name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        staging.parent.mkdir(parents=True, exist_ok=True)
        try:
            group = zarr.open_group(store=AtomicLocalStore(staging), mode="w-", zarr_format=3,
                                    attributes={**attrs, EVERY_CHUNK_STORED: True})
            for c in columns:
                group.create_array(c.name, shape=(rows, *c.shape), dtype=c.dtype, chunks=(chunk_rows(c, per_shard), *c.shape),
                                   shards=(per_shard, *c.shape), fill_value=c.fill_value,
                                   compressors=CHUNK_COMPRESSORS)
            os.rename(staging, store / name)
        except OSError as e:
            remove_failed_build(staging)
            if e.errno in (errno.EEXIST, errno.ENOTEMPTY):  # only when flock does not reach all writers
                raise InputError(store / name, "was created by another process at the same time although this one "
                                               "held the create lock: flock does not work between the writers' "
                                               "machines on this file system; run again with --resume") from None
            raise write_error(store / name, e, "cannot create the group") from None
        except BaseException:
            remove_failed_build(staging)
            raise
        fsync_dir(store)

    # ---- geometry -------------------------------------------------------------------------

    @property
    def n_shards(self) -> int:
        return -(-self.rows // self.views_per_shard)

    def shard_rows(self, j: int) -> range:
        return _rows(self.rows, self.views_per_shard, j)

    def owned_shards(self) -> list[int]:
        return _owned(self.rows, self.views_per_shard, self.shard)

    # ---- reading and writing --------------------------------------------------------------

    def _get(self, name: str, rows: slice = slice(None)) -> np.ndarray:
        """Rows of one column; a chunk that fails to decode (checksum, codec) is bad input naming the array."""
        try:
            return self._arrays[name][rows]
        except (ValueError, RuntimeError, TypeError) as e:
            raise InputError(self.path / name, f"cannot read it (corrupt chunk: {e}); recompute the group with "
                                               "--overwrite") from None

    def done(self, as_stored: bool = False) -> np.ndarray:
        """(V,) bool: views complete in the store; unless `as_stored`, this process's own are all
        False when it recomputes them (overwrite of a shared group)."""
        done = np.asarray(self._get("done"), dtype=bool)
        if self.recompute and not as_stored:
            done[[i for j in self.owned_shards() for i in self.shard_rows(j)]] = False
        return done

    def complete(self) -> int:
        """The number of views done in the store, less those of shards that lost a data file (readers refuse
        them): a job's summary count."""
        done = self.done(as_stored=True)
        for row, _ in missing_shard_files(self.path, self.group):
            done[self.shard_rows(row // self.views_per_shard)] = False
        return int(np.count_nonzero(done))

    def pending(self) -> tuple[dict[int, list[int]], int]:
        """({owned shard: its views still to compute, in order}, shards with none left omitted; the number of
        this process's views already done)."""
        owned = self.owned_shards()
        done = owned_done(lambda rows: self._get("done", rows), self.rows, self.views_per_shard, self.shard)
        if self.recompute:
            done[:] = False
        plan = {j: [i for i in self.shard_rows(j) if not done[i]] for j in owned}
        plan = {j: rows for j, rows in plan.items() if rows}
        return plan, sum(len(self.shard_rows(j)) for j in owned) - sum(map(len, plan.values()))

    def shard_done(self, j: int, as_stored: bool = False) -> np.ndarray:
        """The done flags of shard j's views; all False when this process recomputes them, unless `as_stored`."""
        r = self.shard_rows(j)
        done = np.asarray(self._get("done", slice(r.start, r.stop)), dtype=bool)
        return np.zeros_like(done) if self.recompute and not as_stored else done

    def read(self, j: int) -> dict[str, np.ndarray]:
        """Every column of shard j, as stored."""
        r = self.shard_rows(j)
        return {c.name: self._get(c.name, slice(r.start, r.stop)) for c in self.columns if c.name != "done"}

    def blank(self, j: int) -> dict[str, np.ndarray]:
        """Fill-value rows for every column of shard j, to fill in and `write`."""
        n = len(self.shard_rows(j))
        return {c.name: np.full((n, *c.shape), c.fill_value, dtype=c.dtype) for c in self.columns if c.name != "done"}

    def refill(self, j: int, done: np.ndarray) -> dict[str, np.ndarray]:
        """Rows of shard j to fill in and `write`: the stored rows of views already `done` (bool per
        row of the shard), fill values for the others."""
        data = self.blank(j)
        if done.any():
            stored, keep = self.read(j), done.nonzero()[0]
            for name in data:
                data[name][keep] = stored[name][keep]
        return data

    @contextmanager
    def claim(self, j: int):
        """Hold shard j's lock; ShardHeld (an InputError) when another process holds it."""
        if j not in self.owned_shards():
            raise ValueError(f"shard {j} is not one of --shard {self.shard[0]}/{self.shard[1]}")
        lock = FileLock(_lock_dir(self.store) / f"{self.name}.shard-{j:06d}.lock")
        if not lock.acquire(exclusive=True, blocking=False):
            holder = lock.holder()
            lock.release()
            r = self.shard_rows(j)
            raise ShardHeld(self.path, f"shard {j} (views {r.start}-{r.stop - 1}) is being written by {holder}; "
                                       "leaving it to that process (two runs with the same --shard, or a --resume "
                                       "started beside a running job?)")
        try:
            self._remove_partial_files(j)
            yield
        finally:
            lock.release()

    def claim_unless_held(self, j: int, held: list[int]):
        """Shard j's claim, entered (its __exit__ releases it); None when another process holds the shard: it is
        left to that process, appended to `held` (the job's first such shard is warned about)."""
        claim = self.claim(j)
        try:
            claim.__enter__()
        except ShardHeld as e:
            held.append(j)
            left_to_others(held, e)
            return None
        return claim

    def _forget_lost(self, lost: list[tuple[int, str]]) -> None:
        """--resume of a group whose written shards lost data files (`lost`: (first row, file in the group)):
        our shards' done flags are cleared, so this job recomputes them whole; a shard another process holds
        is left to it, and other processes' shards to their own --resume. One warning line each."""
        by_shard: dict[int, list[str]] = {}
        for row, file in lost:
            by_shard.setdefault(row // self.views_per_shard, []).append(file)
        owned = set(self.owned_shards())
        cleared = []
        for j in sorted(by_shard.keys() & owned):
            try:
                with self.claim(j):
                    if not all(nonempty_file(self.path / f) for f in by_shard[j]):  # not rewritten meanwhile
                        r = self.shard_rows(j)
                        self._arrays["done"][r.start:r.stop] = np.zeros(len(r), dtype=bool)
                        cleared.append(j)
            except ShardHeld:
                warnings.warn(SegprepWarning(
                    f"{self.path / by_shard[j][0]}: missing, in shard {j}, which another process holds: left to "
                    "it (if the group is still refused once that process ends, run this --resume again)"),
                    stacklevel=4)
        n = self.shard[1]
        others = sorted(by_shard.keys() - owned)
        procs = ", ".join(f"{m}/{n}" for m in sorted({j % n for j in others}))
        for shards, what in ((cleared, "this job recomputes them"),
                             (others, f"the --resume of --shard {procs} recomputes them")):
            if shards:
                files = [f for j in shards for f in by_shard[j]]
                warnings.warn(SegprepWarning(
                    f"{self.path / files[0]}: missing ({_count(len(files), 'data file')} of "
                    f"{_count(len(shards), 'written shard')} of group {self.name} absent: copied incompletely?); "
                    f"{what}"), stacklevel=4)

    def shard_in_use(self, j: int) -> bool:
        """Whether another process holds shard j's lock now (is computing or writing it)."""
        lock = FileLock(_lock_dir(self.store) / f"{self.name}.shard-{j:06d}.lock")
        free = lock.acquire(exclusive=True, blocking=False)
        lock.release()
        return not free

    def write(self, j: int, data: dict[str, np.ndarray], done: np.ndarray | None = None) -> None:
        """Write every column of shard j (one file each), then its done flags: all set, or `done` (bool per row
        of the shard: a shard cut short keeps the views it finished). Call inside claim(j).

        A recompute rewrites finished shards in place: their done flags are cleared first, so that a process
        killed half-way leaves the shard to redo rather than done over old and new columns mixed."""
        r = self.shard_rows(j)
        done = np.ones(len(r), dtype=bool) if done is None else np.asarray(done, dtype=bool)
        if self.recompute:
            self._arrays["done"][r.start:r.stop] = np.zeros(len(r), dtype=bool)
        for c in self.columns:
            if c.name == "done":
                continue
            value = np.asarray(data[c.name])
            if value.shape != (len(r), *c.shape):
                raise ValueError(f"{c.name}: shard {j} needs shape {(len(r), *c.shape)}, got {value.shape}")
            self._arrays[c.name][r.start:r.stop] = value.astype(c.dtype, copy=False)
        self._arrays["done"][r.start:r.stop] = done

    def _remove_partial_files(self, j: int) -> None:
        """Temporary files of shard j's atomic writes that a killed process left behind."""
        for c in self.columns:
            key = Path(self.path, c.name, "c", str(j), *(["0"] * len(c.shape)))
            for stale in key.parent.glob(f".{key.name}{TMP_MARK}*"):
                stale.unlink(missing_ok=True)

    # ---- lifetime -------------------------------------------------------------------------

    def close(self) -> None:
        self._use_lock.release()

    def __enter__(self) -> ShardedGroup:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


OTHER_VIEWS = "was computed for other views than the store's (another dataset, split or calibration)"


def recompute_hint(name: str) -> str:
    """How to recompute group `name`: its command's --overwrite (masks and rays are named as theirs)."""
    return f"recompute it with `segprep {name} --overwrite`" if name in ("masks", "rays") else \
        "recompute it with --overwrite"


def resume_hint(name: str) -> str:
    """How to recompute the written shards of group `name` that lost files: its command's --resume."""
    return f"recompute the lost shards with `segprep {name} --resume` (and the job's options)" \
        if name in ("masks", "rays") else "recompute the lost shards with --resume"


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'s' if n != 1 else ''}"


def incomplete_error(path: Path, group: str | None = None) -> InputError:
    """A group directory (or an array of group `group`) without its metadata: unreadable, and nothing shows what
    made it."""
    return InputError(path, f"is incomplete (its zarr.json is missing); {recompute_hint(group or path.name)}")


def _unreadable_group(root: zarr.Group, name: str) -> tuple[Path, str] | None:
    """(file, problem) where the metadata of group `name` or of an array of it cannot be read: not JSON (named
    by unreadable_metadata), or JSON zarr refuses (the group's zarr.json named); None when it reads."""
    gpath = Path(str(root.store.root)) / name
    bad = unreadable_metadata(gpath)
    if bad is None:
        try:
            group = root[name]
            dict(group.attrs), dict(group.arrays())
        except Exception as e:  # noqa: BLE001 - zarr raises assorted types for metadata it refuses
            bad = gpath / "zarr.json", f"{type(e).__name__}: {e}"
    return bad


def _rows(rows: int, per_shard: int, j: int) -> range:
    return range(j * per_shard, min((j + 1) * per_shard, rows))


def rows_to_compute(store: Path, top, name: str, rows: int, mode: str, shard: tuple[int, int],
                    per_shard: int | None) -> np.ndarray:
    """(rows,) bool: the views a run of `mode` on `shard` computes into group `name` (its shards' views not done; a
    resume also recomputes the shards that lost files), known before the group is opened or replaced, so that the
    inputs they need are checked first."""
    done = np.zeros(rows, dtype=bool)
    readable = (Path(store) / name / "zarr.json").is_file() and _unreadable_group(top, name) is None
    if readable and (mode != "overwrite" or shard[1] > 1):  # N > 1: the siblings' group, as `ShardedGroup.open`
        try:
            existing = top[name]
            per_shard = per_shard or int(existing.attrs["views_per_shard"])
            # a group of other views is refused by ShardedGroup.open, which says so (its done rows of as many
            # views only steer which inputs are checked first)
            if mode == "resume" and existing["done"].shape == (rows,):
                done = owned_done(existing["done"].__getitem__, rows, per_shard, shard)
                for row, _ in missing_shard_files(Path(store) / name, existing):
                    first = row - row % per_shard
                    done[first:first + per_shard] = False
        except Exception:  # noqa: BLE001 - opening the group explains what is wrong with it
            pass
    per_shard = per_shard or default_views_per_shard(rows)
    todo = np.zeros(rows, dtype=bool)
    for j in _owned(rows, per_shard, shard):
        todo[j * per_shard:(j + 1) * per_shard] = True
    return todo & ~done


def owned_done(read: Callable[[slice], np.ndarray], rows: int, per_shard: int, shard: tuple[int, int]) -> np.ndarray:
    """(rows,) bool: the done flags of the shards `shard` owns, False elsewhere; `read(rows slice)` reads the done
    column. N = 1: one read of the column, which zarr fetches concurrently; N > 1: 1/N of its files, shard by
    shard (each file costs ~0.7 ms, whatever its size)."""
    if shard[1] == 1:
        return np.asarray(read(slice(None)), dtype=bool)
    done = np.zeros(rows, dtype=bool)
    for j in _owned(rows, per_shard, shard):
        r = _rows(rows, per_shard, j)
        done[r.start:r.stop] = np.asarray(read(slice(r.start, r.stop)), dtype=bool)
    return done


def _owned(rows: int, per_shard: int, shard: tuple[int, int]) -> list[int]:
    k, n = shard
    return list(range(k, -(-rows // per_shard), n))


def _move_away(path: Path, trash: Path) -> None:
    """Delete a directory atomically: rename it out of the hierarchy, then remove it."""
    trash.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.rename(path, trash)
    except OSError as e:
        raise InputError(path, f"cannot delete it ({e.strerror})") from None
    shutil.rmtree(trash, ignore_errors=True)


def _remove_stale(tmp: Path, name: str) -> None:
    """Staging / trash directories of group `name` (only ever present under its create lock)."""
    if tmp.is_dir():
        for p in tmp.iterdir():
            if p.name.startswith((f"new-{name}-", f"trash-{name}-")):
                shutil.rmtree(p, ignore_errors=True)
