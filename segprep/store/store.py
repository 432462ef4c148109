"""Creating and opening segprep stores (Zarr v3 directories) with their layout checked.

Whole-store writes (calib) are atomic: the store is built beside its destination and renamed
into place, so an interrupted or failed run leaves the previous store, or none, never a half one.
"""

from __future__ import annotations

import os
import shutil
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import zarr

from segprep import __version__
from segprep.errors import InputError, write_error
from segprep.store.schema import SCHEMA_VERSION, describe_group, has_schema, schema_errors
from segprep.store.sharded import hold_every_group

ROW_CHUNK = 4096  # rows per chunk of the per-view / per-scan tables

# Writers keep their locks in S/.segprep/; zarr warns about any unknown entry when it lists a group.
warnings.filterwarnings("ignore", message=r"Object at \.segprep is not recognized", category=UserWarning)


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


def check_store(path: Path, group: zarr.Group) -> None:
    """Refuse a store whose layout does not match the schemas in `segprep.schemas`."""
    meta = dict(group.attrs).get("segprep")
    if not isinstance(meta, dict):
        raise InputError(path, "not a segprep store (no 'segprep' root attribute)")
    version = meta.get("schema_version")
    if version != SCHEMA_VERSION:
        raise InputError(path, f"store schema version {version} is not supported (this segprep writes "
                               f"version {SCHEMA_VERSION}); re-create it with --overwrite")
    doc = {"attributes": dict(group.attrs), "groups": sorted(name for name, _ in group.groups())}
    problems = schema_errors("store", doc)
    for name, child in group.groups():
        if has_schema(name):
            problems += [f"{name}/{p}" for p in schema_errors(name, describe_group(child))]
    for name in ("views", "scans"):
        if name in doc["groups"]:
            count = group[name].attrs.get("count")
            bad = [a for a, arr in group[name].arrays() if arr.shape[0] != count]
            problems += [f"{name}/{a}: {group[name][a].shape[0]} rows, expected {count}" for a in bad]
    if problems:
        raise InputError(path, f"store does not match its schema: {problems[0]}"
                               + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))


def open_store(path: str | Path, mode: str = "r", dataset: str | None = None) -> zarr.Group:
    """Open an existing store and check its layout; with `dataset`, refuse a store of another one."""
    path = Path(path)
    if not (path / "zarr.json").is_file():
        raise InputError(path, "no segprep store here (run `segprep calib` first)")
    try:
        group = zarr.open_group(str(path), mode=mode, zarr_format=3)
    except Exception as e:  # zarr raises assorted types for corrupt metadata
        raise InputError(path, f"cannot open the store ({type(e).__name__}: {e})") from None
    check_store(path, group)
    found = group.attrs["segprep"]["dataset"]
    if dataset is not None and found != dataset:
        raise InputError(path, f"store holds dataset {found!r}, not {dataset!r}")
    return group


def write_table(group: zarr.Group, name: str, columns: dict[str, np.ndarray]) -> zarr.Group:
    """A child group of equal-length arrays, chunked by rows, with attribute `count`."""
    table = group.create_group(name)
    count = len(next(iter(columns.values())))
    for col, values in columns.items():
        dtype = str if values.dtype.kind in ("U", "O", "T") else values.dtype
        chunks = (ROW_CHUNK,) + values.shape[1:]
        arr = table.create_array(col, shape=values.shape, dtype=dtype, chunks=chunks)
        arr[...] = values
    table.attrs["count"] = count
    return table


@contextmanager
def atomic_store(path: str | Path, overwrite: bool):
    """Yield a fresh Zarr v3 group that replaces `path` only if the block completes."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise InputError(path, "already exists (use --overwrite to replace it)")
    for hold in hold_every_group(path):  # fail fast, before the new store is built; held again for the swap
        hold.release()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        group = zarr.open_group(str(tmp), mode="w", zarr_format=3)
    except OSError as e:
        raise write_error(path, e, "cannot write the store") from None
    try:
        yield group
        old = path.with_name(f".{path.name}.old-{os.getpid()}")
        holds = hold_every_group(path)  # no masks / rays job or train run is using the store being replaced
        try:
            if path.exists():
                os.replace(path, old)
            os.replace(tmp, path)
        finally:
            for hold in holds:
                hold.release()
        shutil.rmtree(old, ignore_errors=True)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise write_error(path, e, "cannot write the store") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
