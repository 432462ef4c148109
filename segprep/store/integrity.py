"""Missing and corrupt data files of a store.

Every chunk segprep writes ends in a CRC-32C of its compressed bytes (CHUNK_COMPRESSORS), so a flipped bit is
a decode error, not silently wrong data; `corrupt_files` reads every file to find them (`inspect --verify`).

Missing files are found from directory listings and zarr metadata alone (no data is read).

Zarr reads a chunk (or shard) file that is not there as fill values, so a file lost on the way (an
interrupted rsync, a partial restore) would pass unnoticed: a checksum catches a corrupt file, not an
absent one. segprep therefore stores every chunk it writes, even one of fill values only
(`write_empty_chunks`), and marks the groups written that way with attribute `EVERY_CHUNK_STORED`; in
those, an absent file is lost data:

- calib tables (views, scans): every chunk of every array;
- view-sharded groups (masks, rays; segprep/store/sharded.py): a shard's `done` file is written last, after
  the shard's file of every other array, so each array's file of each shard whose `done` file exists.
  A shard without a `done` file has nothing done (never written, or a writer still at it): not a loss.

Groups written before the marker existed may lack all-fill files legitimately and are not checked.
"""

from __future__ import annotations

import itertools
import json
import os
import stat
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

from segprep.errors import InputError

EVERY_CHUNK_STORED = "every_chunk_stored"  # group attribute: an absent chunk file is lost data
STORE_EVERY_CHUNK = {"write_empty_chunks": True}  # zarr array config of segprep's writes
CHUNK_COMPRESSORS = (ZstdCodec(level=3), Crc32cCodec())  # of every chunk segprep writes (stores before: zstd only)
_MARK = 918273645546372819  # an axis-0 index no array reaches: encoded, then cut out


def rows_per_file(array: zarr.Array) -> int:
    """Rows (views) per storage file along axis 0: a shard's, or a chunk's in an unsharded array."""
    return (array.shards or array.chunks)[0]


def key_templates(array: zarr.Array) -> list[tuple[str, str]]:
    """(head, tail) per index of the axes after the first: the key (path relative to the array's directory)
    of its storage file i along axis 0 -- shard i of a sharded array, else chunk i -- is head + str(i) + tail.
    From the array's own chunk key encoding."""
    per_file = array.shards or array.chunks
    grid = [-(-n // c) for n, c in zip(array.shape, per_file)]
    encode = array.metadata.chunk_key_encoding.encode_chunk_key
    return [tuple(encode((_MARK, *rest)).split(str(_MARK))) for rest in itertools.product(*map(range, grid[1:]))]


def absent(folder: str, head: str, tail: str, indices: Iterable[int]) -> list[int]:
    """The indices i with no file folder/head<i>tail. With the index in a directory name (a sharded array:
    one file per shard directory) each file is stat'ed, and an empty one is absent too (zarr reads a 0-byte
    shard as fill values; the stat is made anyway); with it in the file name, the directory is listed once."""
    if "/" in tail:
        return [i for i in indices if not nonempty_file(f"{folder}/{head}{i}{tail}")]
    parent, _, stem = head.rpartition("/")
    present = _files_in(f"{folder}/{parent}")
    return [i for i in indices if f"{stem}{i}{tail}" not in present]


def nonempty_file(path: str | Path) -> bool:
    """A regular file with data: what a written shard file is (zarr reads an empty one as fill values)."""
    try:
        st = os.stat(path)
    except OSError:
        return False
    return stat.S_ISREG(st.st_mode) and st.st_size > 0


def _files_in(folder: str) -> frozenset[str]:
    try:
        with os.scandir(folder) as entries:
            return frozenset(e.name for e in entries if e.is_file())
    except (FileNotFoundError, NotADirectoryError):
        return frozenset()


def _absent_files(path: Path, name: str, array: zarr.Array, indices: Iterable[int] | None = None) \
        -> list[tuple[int, str]]:
    """(first row, path relative to the group) of the absent files of array `name` of the group at `path`:
    all its files, or those of `indices` along axis 0."""
    rows = rows_per_file(array)
    indices = range(-(-array.shape[0] // rows)) if indices is None else list(indices)
    return [(i * rows, f"{name}/{head}{i}{tail}") for head, tail in key_templates(array)
            for i in absent(f"{path}/{name}", head, tail, indices)]


def missing_table_files(path: Path, table: zarr.Group, arrays: dict[str, zarr.Array] | None = None) \
        -> list[tuple[int, str]]:
    """(first row, file path) of every absent chunk file of a calib table at `path` (`arrays`: its arrays,
    if listed already), in row order."""
    if not table.attrs.get(EVERY_CHUNK_STORED):
        return []
    arrays = dict(table.arrays()) if arrays is None else arrays
    return sorted(f for name, array in arrays.items() for f in _absent_files(path, name, array))


def missing_shard_files(path: Path, group: zarr.Group, arrays: dict[str, zarr.Array] | None = None) \
        -> list[tuple[int, str]]:
    """(first row, file path) of every absent file of the shards with a `done` file of the view-sharded
    group at `path` (`arrays`: its arrays, if listed already), in row order. `done` is listed before the
    other arrays: a writer at work writes a shard's data files before its done file, so a shard seen done
    here already has all its files."""
    arrays = dict(group.arrays()) if arrays is None else arrays
    done = arrays.get("done")
    if not group.attrs.get(EVERY_CHUNK_STORED) or done is None:
        return []
    per_shard = rows_per_file(done)
    written = np.ones(-(-done.shape[0] // per_shard), dtype=bool)
    written[[row // per_shard for row, _ in _absent_files(path, "done", done)]] = False
    views = np.arange(done.shape[0])
    found = []
    for name, array in arrays.items():
        if name != "done" and array.shape[:1] == done.shape:
            per_file = rows_per_file(array)  # segprep's writer: per_shard
            files = np.flatnonzero(written) if per_file == per_shard else \
                np.unique(views[written[views // per_shard]] // per_file)
            found += _absent_files(path, name, array, files.tolist())
    return sorted(found)


NOT_READABLE = "permission denied: this user may not read it"


def remedy_for(problem: str, remedy: str) -> str:
    """What to tell a user to do about a file with `problem`: where this user may not read it, fix its permissions
    (the data may be intact: copying or recomputing it would replace it needlessly); else `remedy`."""
    return "fix its permissions (its data may be intact)" if problem == NOT_READABLE else remedy


def unreadable_metadata(path: Path) -> tuple[Path, str] | None:
    """(file, problem) of the first zarr.json of the group at `path` or of its arrays that is not a JSON object
    (a damaged copy), or None. Zarr reports one only as a JSON error, without the file."""
    try:
        with os.scandir(path) as entries:
            folders = sorted(e.name for e in entries if e.is_dir() and not e.name.startswith("."))
    except OSError:
        return None
    for file in [path / "zarr.json", *(path / name / "zarr.json" for name in folders)]:
        try:
            doc = json.loads(file.read_bytes())
        except FileNotFoundError:
            continue
        except PermissionError:
            return file, NOT_READABLE
        except (OSError, ValueError) as e:
            return file, f"{type(e).__name__}: {e}"
        if not isinstance(doc, dict):
            return file, "not a JSON object"
    return None


def unopenable_array(path: Path) -> tuple[Path, str] | None:
    """(zarr.json, problem) of the first array of the group at `path` whose metadata is JSON that zarr refuses
    (a data type, fill value or shape it cannot read), or None."""
    try:
        with os.scandir(path) as entries:
            folders = sorted(e.name for e in entries if e.is_dir() and not e.name.startswith("."))
    except OSError:
        return None
    for name in folders:
        if (path / name / "zarr.json").is_file():
            try:
                zarr.open_array(str(path / name), mode="r", zarr_format=3)
            except PermissionError:
                return path / name / "zarr.json", NOT_READABLE
            except Exception as e:  # noqa: BLE001 - zarr raises assorted types for metadata it refuses
                return path / name / "zarr.json", f"{type(e).__name__}: {e}"
    return None


def arrays_without_metadata(path: Path) -> list[str]:
    """Names of the folders in the group at `path` that hold no zarr.json: arrays whose metadata file was lost
    (zarr lists them as absent; segprep's groups hold arrays only)."""
    try:
        with os.scandir(path) as entries:
            folders = sorted(e.name for e in entries if e.is_dir() and not e.name.startswith("."))
    except (FileNotFoundError, NotADirectoryError):
        return []
    return [name for name in folders if not os.path.isfile(f"{path}/{name}/zarr.json")]


def missing_files_error(path: Path, name: str, found: list[tuple[int, str]], remedy: str) -> InputError:
    """The one-line error for the absent files `found` of group `name` at `path` (the first one named)."""
    n = len(found)
    return InputError(path / found[0][1], f"missing ({n} data file{'s' if n != 1 else ''} of group {name} "
                                          f"{'are' if n != 1 else 'is'} absent: copied incompletely? {remedy})")


def corrupt_files(path: Path, group: zarr.Group) -> list[tuple[str, str]]:
    """(file relative to `path`, problem) of each storage file (shard, or chunk) of the group's arrays that is
    empty (zarr would read fill values) or fails to decode (checksum, codec), reading every file once; files
    not there are not reported (see missing_table_files / missing_shard_files)."""
    bad = []
    for name, array in sorted(group.arrays()):
        per_file = array.shards or array.chunks
        encode = array.metadata.chunk_key_encoding.encode_chunk_key
        for index in itertools.product(*(range(-(-n // c)) for n, c in zip(array.shape, per_file))):
            key = f"{name}/{encode(index)}"
            try:
                if os.path.getsize(path / key) == 0:
                    bad.append((key, "empty file"))
                    continue
            except OSError:
                continue
            try:
                array[tuple(slice(i * c, (i + 1) * c) for i, c in zip(index, per_file))]
            except (ValueError, RuntimeError, TypeError) as e:
                bad.append((key, str(e)))
    return bad
