"""Creating and opening segprep stores (Zarr v3 directories) with their layout checked.

Whole-store writes (calib) are atomic: the store is built beside its destination and renamed
into place, so an interrupted or failed run leaves the previous store, or none, never a half one.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import zarr

from segprep import __version__
from segprep.atomic_file import build_directory, moved_aside, swap_directory
from segprep.datasets.records import MAX_ABS_TIME_US
from segprep.errors import InputError, write_error
from segprep.store.integrity import (
    CHUNK_COMPRESSORS, EVERY_CHUNK_STORED, STORE_EVERY_CHUNK, arrays_without_metadata, corrupt_files,
    missing_files_error, missing_shard_files, missing_table_files, remedy_for, unopenable_array,
    unreadable_metadata)
from segprep.store.schema import SCHEMA_VERSION, describe_group, has_schema, schema_errors
from segprep.store.sharded import (
    OTHER_VIEWS, WORK_DIR, hold_every_group, incomplete_error, recompute_hint, resume_hint, views_fingerprint)
from segprep.store.zarr_io import remove_failed_build

ROW_CHUNK = 4096  # rows per chunk of the per-view / per-scan tables
TABLES = ("views", "scans")  # the groups calib writes, which store.schema.json requires
RECALIB = "rerun `segprep calib` with --overwrite, which also deletes the masks and rays"

# zarr warns (3 lines) about every entry of a group it cannot read when it lists the group: the writers' lock
# directory S/.segprep, and a group that lost its zarr.json, which the store check reports itself (one line)
warnings.filterwarnings("ignore", message=r"Object at .* is not recognized", category=UserWarning)


def root_attributes(dataset: str, version: str | None, split: str, parameters: dict) -> dict:
    return {
        "segprep": {
            "schema_version": SCHEMA_VERSION,
            "dataset": dataset,
            "version": version,
            "split": split,
            "segprep_version": __version__,
            "parameters": parameters,
        }
    }


def _check(path: Path, group: zarr.Group, reads: Iterable[str] | None = None) -> dict[str, InputError]:
    """Raise the store's problems that concern it as a whole or its calib tables; return those of the per-view
    groups in `reads` (None: all), by group name."""
    meta = dict(group.attrs).get("segprep")
    if not isinstance(meta, dict):
        raise InputError(path, "not a segprep store (no 'segprep' root attribute)")
    version = meta.get("schema_version")
    if version != SCHEMA_VERSION:
        raise InputError(path, f"store schema version {version!r} is not supported (this segprep writes "
                               f"version {SCHEMA_VERSION}); re-create it with --overwrite")
    children, unusable = _children(path, group)
    for name in TABLES:
        if name in unusable:
            raise unusable[name]
        if name not in children:
            raise InputError(path, f"the store has no {name!r} group (was it created by segprep calib? rerun "
                                   "calib with --overwrite)")
    _raise_first(path, schema_errors("store", {"attributes": dict(group.attrs), "groups": sorted(children)}))
    for name in TABLES:
        table = children[name]
        for array in arrays_without_metadata(path / name):
            raise InputError(path / name / array, f"is incomplete (its zarr.json is missing); copy the store again, "
                                                  f"or {RECALIB}")
        if bad := unreadable_metadata(path / name):
            raise InputError(bad[0], f"cannot be read ({bad[1]}); "
                                     f"{remedy_for(bad[1], f'copy the store again, or {RECALIB}')}")
        try:
            arrays = dict(table.arrays())
        except Exception as e:  # noqa: BLE001 - metadata zarr refuses (a data type, fill value, shape it cannot read)
            file, problem = (unreadable_metadata(path / name) or unopenable_array(path / name)
                             or (path / name, f"{type(e).__name__}: {e}"))
            raise InputError(file, f"cannot be read ({problem}); "
                                   f"{remedy_for(problem, f'copy the store again, or {RECALIB}')}") from None
        count = table.attrs.get("count")
        _raise_first(path, _schema_problems(name, table, arrays) + [
            f"{name}/{a}: {arr.shape[0]} rows, expected {count}" for a, arr in arrays.items() if arr.shape[0] != count])
        lost = missing_table_files(path / name, table, arrays)
        if lost:
            raise missing_files_error(path / name, name, lost, f"copy the store again, or {RECALIB}")
    views, scans = children["views"], children["scans"]
    try:
        hw = _check_tables(path, views, scans)
        checked = [(n, g) for n, g in children.items() if n not in TABLES and (reads is None or n in reads)]
        fingerprint = views_fingerprint(views, hw) if checked else None
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001 - a chunk that fails its checksum or codec: name it (only now read whole)
        for name in TABLES:
            if bad := corrupt_files(path / name, children[name]):
                raise InputError(path / name / bad[0][0], f"corrupt ({bad[0][1]}): copy the store again, or "
                                                          f"{RECALIB}") from None
        raise InputError(path / "views", f"cannot be read ({type(e).__name__}: {e}); copy the store again, or "
                                         f"{RECALIB}") from None
    for name, child in checked:
        problem = _group_problem(path, name, child, views.attrs["count"], fingerprint, hw)
        if problem:
            unusable[name] = problem
    return dict(sorted(unusable.items()))


def _check_tables(path: Path, views: zarr.Group, scans: zarr.Group) -> np.ndarray:
    """Refuse calib tables that disagree with each other (an edited store): a view of no scan, or of another scan
    than its own (views/scan, t_lidar_us against the scans row views/scan_index names), an image size below one
    pixel, a time out of range. Returns hw (V, 2) int64."""
    scan_index = np.asarray(views["scan_index"][...], dtype=np.int64)
    if scan_index.size and not (0 <= scan_index.min() and scan_index.max() < scans.attrs["count"]):
        raise InputError(path / "views", f"views/scan_index holds {scan_index.min()}..{scan_index.max()}, outside the "
                                         f"{scans.attrs['count']} rows of scans; {RECALIB}")
    ids, own = np.asarray(scans["id"][...]), np.asarray(views["scan"][...])
    t_scan, t_lidar = (np.asarray(a[...], dtype=np.int64) for a in (scans["timestamp_us"], views["t_lidar_us"]))
    for what, bad in (("views/scan", own != ids[scan_index]), ("views/t_lidar_us", t_lidar != t_scan[scan_index])):
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(path / "views", f"view {i}: {what} does not match scans row {scan_index[i]} "
                                             f"({ids[scan_index[i]]}), the row views/scan_index gives it; {RECALIB}")
    for name, t in (("scans/timestamp_us", t_scan), ("views/t_lidar_us", t_lidar),
                    ("views/t_cam_us", np.asarray(views["t_cam_us"][...], dtype=np.int64))):
        if t.size and int(np.abs(t).max()) >= MAX_ABS_TIME_US:
            raise InputError(path / name.split("/")[0], f"{name} holds {int(t[np.argmax(np.abs(t))])}, beyond "
                                                        f"{MAX_ABS_TIME_US} us; {RECALIB}")
    hw = np.asarray(views["hw"][...], dtype=np.int64)
    if hw.size and hw.min() < 1:
        i = int(np.argmax((hw < 1).any(1)))
        raise InputError(path / "views", f"view {i}: views/hw is {hw[i].tolist()}, not an image size; {RECALIB}")
    return hw


def _children(path: Path, group: zarr.Group) -> tuple[dict[str, zarr.Group], dict[str, InputError]]:
    """The store's child groups, and an error for each directory that should be one and cannot be read:
    one lacking its zarr.json (a calib table's name, a schema's, or a view-sharded group's, which has `done`)."""
    groups, unusable = {}, {}
    with os.scandir(path) as entries:
        folders = sorted(e.name for e in entries if e.is_dir() and e.name != WORK_DIR)
    for name in folders:
        if (path / name / "zarr.json").is_file():
            try:
                child = group[name]
            except Exception as e:  # noqa: BLE001 - zarr raises assorted types for corrupt metadata
                file, problem = (unreadable_metadata(path / name) or unopenable_array(path / name)
                                 or (path / name, f"{type(e).__name__}: {e}"))
                unusable[name] = InputError(file, f"cannot be read ({problem}); " + remedy_for(
                    problem, RECALIB if name in TABLES else recompute_hint(name)))
                continue
            if isinstance(child, zarr.Group):
                groups[name] = child
        elif name in TABLES:
            unusable[name] = InputError(path / name, f"is incomplete (its zarr.json is missing); {RECALIB}")
        elif (name != "store" and has_schema(name)) or (path / name / "done").is_dir():
            unusable[name] = incomplete_error(path / name)
    return groups, unusable


def _schema_problems(name: str, group: zarr.Group, arrays: dict[str, zarr.Array]) -> list[str]:
    return [f"{name}/{p}" for p in schema_errors(name, describe_group(group, arrays))] if has_schema(name) else []


def _raise_first(path: Path, problems: list[str]) -> None:
    if problems:
        raise InputError(path, f"store does not match its schema: {problems[0]}"
                               + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))


def _group_problem(path: Path, name: str, group: zarr.Group, views: int, fingerprint: str,
                   hw: np.ndarray) -> InputError | None:
    """What makes a per-view group unusable: its schema, rows that are not the `views` rows of the views table
    whose `fingerprint` it records, arrays not of the shape its attributes and the views' image sizes hw (V, 2)
    give, or lost data files; None when it is fine."""
    for array in arrays_without_metadata(path / name):
        return incomplete_error(path / name / array, name)
    try:
        arrays = dict(group.arrays())
        _raise_first(path, _schema_problems(name, group, arrays))
        attrs = dict(group.attrs)
        if "views_fingerprint" in attrs:  # a view-sharded group (masks, rays)
            rows = {attrs.get("count"), *(a.shape[0] for a in arrays.values())}
            if rows != {views} or attrs["views_fingerprint"] != fingerprint:
                return InputError(path / name, f"{OTHER_VIEWS}; {recompute_hint(name)}")
        if problem := _contract_problem(path, name, attrs, arrays, views, hw):
            return problem
        lost = missing_shard_files(path / name, group, arrays)
    except InputError as e:
        return e
    except Exception as e:  # noqa: BLE001 - an array's corrupt metadata
        file, problem = (unreadable_metadata(path / name) or unopenable_array(path / name)
                         or (path / name, f"{type(e).__name__}: {e}"))
        return InputError(file, f"cannot be read ({problem}); {remedy_for(problem, recompute_hint(name))}")
    return missing_files_error(path / name, name, lost, f"copy it again, or {resume_hint(name)}") if lost else None


def _contract_problem(path: Path, name: str, attrs: dict, arrays: dict[str, zarr.Array], views: int,
                      hw: np.ndarray) -> InputError | None:
    """What a masks / rays group breaks that its schema cannot say: the rays' parameters, and the trailing shape of
    each array its writer makes for these attributes and the views' image sizes hw (V, 2). (The group modules are
    imported here: they build on this one.)"""
    if name == "masks":
        from segprep.masks.store import mask_columns

        columns, problem = mask_columns(*(int(x) for x in hw.max(0)), int(attrs["kmax"])), None
    elif name == "rays":
        from segprep.rays.store import parameter_problem, ray_columns

        columns, problem = ray_columns(int(attrs["capacity"])), parameter_problem(attrs["parameters"])
    else:
        return None
    if problem:
        return InputError(path / name, f"{problem}; {recompute_hint(name)}")
    for column in columns:
        a = arrays[column.name]
        if tuple(a.shape[1:]) != tuple(column.shape):
            return InputError(path / name / column.name, f"is {list(a.shape)}, its group's attributes and the views' "
                                                         f"image sizes give {[views, *column.shape]}; "
                                                         f"{recompute_hint(name)}")
    return None


def group_problems(path: str | Path, group: zarr.Group) -> dict[str, InputError]:
    """What makes each unusable per-view group of the store opened at `path` unusable (what open_store raises for
    it where a caller reads it), by group name; the fine groups are left out."""
    return _check(Path(path), group, None)


def child_groups(top: zarr.Group) -> frozenset[str]:
    """Names of the store's child directories that hold a zarr.json, from a listing alone: no metadata is
    parsed, so a group whose metadata is unreadable stops only the commands that read it (open_store's `reads`),
    and --overwrite can replace it. (zarr's `name in top` and `top.groups()` parse every child's.)"""
    path = Path(str(top.store.root))
    with os.scandir(path) as entries:
        return frozenset(e.name for e in entries if e.is_dir() and e.name != WORK_DIR
                         and (path / e.name / "zarr.json").is_file())


def open_store(path: str | Path, dataset: str | None = None, reads: Iterable[str] | None = None) -> zarr.Group:
    """Open an existing store read-only and check its layout and files; with `dataset`, refuse a store of another one.
    Test for a group with child_groups, not `name in group`.

    A problem of the store or its calib tables is always raised; one of a per-view group (masks, rays) only
    when the caller `reads` it (None: every group). So a job goes on beside a group it does not use, and
    `segprep masks / rays` leave their own group to ShardedGroup.open, which replaces it under --overwrite."""
    path = Path(path)
    if not (path / "zarr.json").is_file():
        aside = [p for p in moved_aside(path) if (p / "zarr.json").is_file()]  # not one whose delete was cut short
        if aside and not os.path.lexists(path):
            aside.sort(key=lambda p: p.stat().st_mtime)
            raise InputError(path, f"no segprep store here, but {aside[-1].name} beside it is the store here before a "
                                   "`segprep calib --overwrite` that was killed while replacing it: rerun that calib "
                                   f"to finish, or rename {aside[-1].name} back to {path.name} to keep the old store")
        raise InputError(path, "no segprep store here (run `segprep calib` first)")
    try:
        group = zarr.open_group(str(path), mode="r", zarr_format=3)
    except Exception as e:  # zarr raises assorted types for corrupt metadata
        not_an_object = unreadable_metadata(path) == (path / "zarr.json", "not a JSON object")
        problem = "zarr.json is not a JSON object" if not_an_object else f"{type(e).__name__}: {e}"
        raise InputError(path, f"cannot open the store ({problem})") from None
    reads = None if reads is None else tuple(reads)
    unusable = _check(path, group, reads)
    found = group.attrs["segprep"]["dataset"]
    if dataset is not None and found != dataset:
        raise InputError(path, f"store holds dataset {found!r}, not {dataset!r}")
    for name, error in unusable.items():
        if reads is None or name in reads:
            raise error
    return group


def write_table(group: zarr.Group, name: str, columns: dict[str, np.ndarray]) -> zarr.Group:
    """A child group of equal-length arrays, chunked by rows, with attribute `count`."""
    table = group.create_group(name)
    count = len(next(iter(columns.values())))
    for col, values in columns.items():
        dtype = str if values.dtype.kind in ("U", "O", "T") else values.dtype
        chunks = (ROW_CHUNK,) + values.shape[1:]
        arr = table.create_array(col, shape=values.shape, dtype=dtype, chunks=chunks, config=STORE_EVERY_CHUNK,
                                 compressors=CHUNK_COMPRESSORS)
        arr[...] = values
    table.attrs.update({"count": count, EVERY_CHUNK_STORED: True})  # so an absent chunk file is lost data
    return table


@contextmanager
def _holding_every_group(path: Path):
    """No masks / rays job or train run is using the store being replaced (hold_every_group)."""
    holds = hold_every_group(path)
    try:
        yield
    finally:
        for hold in holds:
            hold.release()


@contextmanager
def atomic_store(path: str | Path, overwrite: bool):
    """Yield a fresh Zarr v3 group that replaces `path` only if the block completes (swap_directory)."""
    path = Path(path)
    if os.path.lexists(path) and not overwrite:  # a dangling link too: the exclusive swap would not replace it
        raise InputError(path, "already exists (use --overwrite to replace it)")
    for hold in hold_every_group(path):  # fail fast, before the new store is built; held again for the swap
        hold.release()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = build_directory(path)
        group = zarr.open_group(str(tmp), mode="w", zarr_format=3)
    except OSError as e:
        raise write_error(path, e, "cannot write the store") from None
    try:
        yield group
        try:
            swap_directory(tmp, path, hold=lambda: _holding_every_group(path), exclusive=not overwrite)
        except FileExistsError:  # a calib beside this one was first: its store is kept
            raise InputError(path, "was created by another process while this one wrote the store, and is kept "
                                   "(rerun to compare the calibrations)") from None
    except OSError as e:
        remove_failed_build(tmp)
        raise write_error(path, e, "cannot write the store") from None
    except BaseException:
        remove_failed_build(tmp)
        raise
