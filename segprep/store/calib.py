"""`segprep calib`: the views and scans tables of a dataset split, written as a new store."""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from segprep.datasets.records import ScanInfo
from segprep.errors import InputError, SegprepWarning
from segprep.store.store import atomic_store, open_store, root_attributes, write_table
from segprep.store.tables import MAX_RIG_TRANSLATION_M, first_bad_view


def is_segprep_store(path: Path) -> bool:
    """Whether `path` is a store segprep may replace: its zarr.json names a segprep store, or is unreadable
    (a damaged one). Another Zarr store, or any other folder, is not."""
    meta = path / "zarr.json"
    if not meta.is_file():
        return False
    try:
        return "segprep" in json.loads(meta.read_bytes()).get("attributes", {})
    except (ValueError, AttributeError, OSError):
        return True


def check_store_target(store: Path, root: Path) -> None:
    """Refuse a --store that calib must not create or replace: the dataset root or a folder holding it, and an
    existing path that is neither a segprep store nor an empty folder (its files are somebody's)."""
    s, r = Path(store).resolve(), Path(root).resolve()
    if os.path.islink(store) and not s.exists():  # refused before every scan is read, not at the end
        raise InputError(store, f"is a symbolic link to nothing ({os.readlink(store)}); remove it, or give another "
                                "--store")
    if s == r or s in r.parents:
        raise InputError(store, f"is or holds the dataset root {root}; put the store elsewhere")
    if s.exists() and not is_segprep_store(s) and not (s.is_dir() and not any(s.iterdir())):
        raise InputError(store, "exists and is not a segprep store; not replacing it (pick another --store, or "
                                "remove it yourself)")


def views_table(scans: list[ScanInfo]) -> dict[str, np.ndarray]:
    """Columns of group `views`: one row per (scan, camera), in scan then camera order."""
    rows = [(i, s, v) for i, s in enumerate(scans) for v in s.views]
    if not rows:
        raise InputError(None, "the selected scans have no camera views")
    return {
        "scan": np.array([s.id for _, s, _ in rows], dtype=object),
        "scan_index": np.array([i for i, _, _ in rows], dtype=np.int32),
        "camera": np.array([v.camera for _, _, v in rows], dtype=object),
        "image": np.array([v.image for _, _, v in rows], dtype=object),
        "hw": np.array([v.hw for _, _, v in rows], dtype=np.int32).reshape(-1, 2),
        "K": np.stack([v.K for _, _, v in rows]).astype(np.float64),
        "T_lidar_cam": np.stack([v.T_lidar_cam for _, _, v in rows]).astype(np.float64),
        "T_lidar_cam_lidar_time": np.stack([v.T_lidar_cam_lidar_time for _, _, v in rows]).astype(np.float64),
        "t_cam_us": np.array([v.t_cam_us for _, _, v in rows], dtype=np.int64),
        "t_lidar_us": np.array([v.t_lidar_us for _, _, v in rows], dtype=np.int64),
    }


def scans_table(scans: list[ScanInfo], num_points: list[int], labeled: set[str]) -> dict[str, np.ndarray]:
    """Columns of group `scans`."""
    return {
        "id": np.array([s.id for s in scans], dtype=object),
        "token": np.array([s.token for s in scans], dtype=object),
        "lidar": np.array([s.lidar for s in scans], dtype=object),
        "label": np.array([s.label or "" for s in scans], dtype=object),
        "split": np.array([s.split for s in scans], dtype=object),
        "has_labels": np.array([s.label is not None for s in scans], dtype=bool),
        "labeled": np.array([s.id in labeled for s in scans], dtype=bool),
        "num_points": np.array(num_points, dtype=np.int64),
        "timestamp_us": np.array([s.timestamp_us for s in scans], dtype=np.int64),
    }


def warn_incomplete(reader, store: Path, labeled: set[str], subset_asked: bool) -> None:
    """SegprepWarnings for what is written but looks like a partial download or an edited table: train scans
    without labels, scans lacking a camera the others have; and an empty labeled subset that was asked for."""
    train = [s for s in reader.scans if s.split == "train"]
    unlabeled = [s for s in train if s.label is None]
    if unlabeled:  # every train scan of these datasets has labels
        warnings.warn(SegprepWarning(
            f"{reader.root}: {len(unlabeled)} of {len(train)} train scans have no label file (first: scan "
            f"{unlabeled[0].id}, {unlabeled[0].lidar}); they can only be unlabeled"), stacklevel=3)
    cameras = list(dict.fromkeys(v.camera for s in reader.scans for v in s.views))
    short = [s for s in reader.scans if len(s.views) < len(cameras)]
    if short:  # every sample of these datasets has every camera
        lacking = [c for c in cameras if c not in {v.camera for v in short[0].views}]
        warnings.warn(SegprepWarning(
            f"{reader.root}: {len(short)} of {len(reader.scans)} scans lack a camera view the others have (first: "
            f"scan {short[0].id}, no {', '.join(lacking)}); their other views are kept"), stacklevel=3)
    if subset_asked and not labeled:  # train would refuse it
        warnings.warn(SegprepWarning(
            f"{store}: the labeled subset is empty (floor(p * N) of the labeled train scans, or no listed scan in "
            "the store): segprep train needs one"), stacklevel=3)


def calibrate(
    dataset: str,
    root: str | Path,
    store: str | Path,
    *,
    version: str | None = None,
    split: str = "all",
    labeled_fraction: float | None = None,
    split_seed: int | None = None,
    labeled_list: Path | None = None,
    overwrite: bool = False,
    check_points: bool = True,
    progress: Callable[[Iterable], Iterable] = lambda it: it,
) -> dict:
    """`segprep calib`: the calibration of dataset `dataset` at `root` (`split`), with its labeled subset
    (labeled_ids: a fraction drawn with `split_seed`, default 0, a list file, or every labeled train scan),
    written into a new store (write_calibration), which records how the subset was chosen. Returns its summary."""
    from segprep.datasets import open_dataset
    from segprep.datasets.subsets import labeled_ids

    if split_seed is not None and labeled_fraction is None:  # it would be ignored, silently
        raise InputError(None, "--split-seed seeds the --labeled-fraction draw: give --labeled-fraction too")
    split_seed = 0 if split_seed is None else split_seed
    reader = open_dataset(dataset, root, version=version, split=split)
    labeled = labeled_ids(reader.scans, labeled_fraction, split_seed, labeled_list)
    parameters = {"labeled_fraction": labeled_fraction, "split_seed": split_seed,
                  "labeled_list": None if labeled_list is None else Path(labeled_list).name}
    return write_calibration(reader, Path(store), labeled, parameters, overwrite=overwrite,
                             check_points=check_points, progress=progress)


def write_calibration(
    reader,
    store: Path,
    labeled: set[str],
    parameters: dict,
    overwrite: bool = False,
    check_points: bool = True,
    progress: Callable[[Iterable], Iterable] = lambda it: it,
) -> dict:
    """Verify every scan of `reader` and write a new store at `store`. Returns a summary.

    An existing store is left alone when it already holds exactly this calibration, refused when
    it holds another one (or another dataset or schema version), and replaced with `overwrite`.
    What looks incomplete is warned about (warn_incomplete), once nothing refuses the store.
    """
    check_store_target(store, reader.root)
    scans = reader.scans
    if not scans:
        raise InputError(reader.root, f"no scans in split {reader.split!r}")
    # Validate everything before creating anything, so bad input writes nothing: file sizes, image
    # headers and end markers always; `check_points` also reads every scan (catching non-finite points).
    def count(scan: ScanInfo) -> int:
        n = reader.verify(scan)
        return len(reader.load(scan).points) if check_points else n

    num_points = [count(s) for s in progress(scans)]
    views = views_table(scans)
    bad = first_bad_view({k: views[k] for k in ("K", "T_lidar_cam", "T_lidar_cam_lidar_time")})
    if bad is not None:  # the dataset's own calibration
        i, name = bad
        cam, K = views["camera"][i], views["K"][i]
        raise InputError(reader.root / views["image"][i],
                         f"invalid intrinsics for {cam}: not a pinhole camera's (finite, focal lengths > 0, upper "
                         f"triangular, bottom row 0 0 1), got {K.tolist()}" if name == "K" else
                         f"camera-to-LiDAR transform of {cam} is not a rigid transform within "
                         f"{MAX_RIG_TRANSLATION_M:g} m of the LiDAR")
    table = scans_table(scans, num_points, labeled)
    attrs = root_attributes(reader.name, reader.version, reader.split, parameters)
    summary = {"scans": len(scans), "views": len(views["scan"]), "labeled": len(labeled), "unchanged": False}
    if Path(store).exists() and not overwrite:
        existing = open_store(store, dataset=reader.name, reads=())  # refuses other datasets and schema versions
        difference = calibration_difference(existing, attrs, table, views)
        if difference is not None:
            raise InputError(store, f"already holds a different calibration ({difference}; use --overwrite to replace "
                                    "the store, which deletes its masks and rays; for another labeled subset only, "
                                    "pass --labeled-fraction / --labeled-list to segprep train instead)")
        summary["unchanged"] = True
    # what the store will hold, told once nothing refuses it
    warn_incomplete(reader, store, labeled, any(parameters.get(k) is not None
                                                 for k in ("labeled_fraction", "labeled_list")))
    if summary["unchanged"]:
        return summary
    with atomic_store(store, overwrite) as group:
        group.attrs.update(attrs)
        write_table(group, "scans", table)
        write_table(group, "views", views)
    return summary


def calibration_difference(group, attrs: dict, scans: dict, views: dict) -> str | None:
    """What an existing store holds otherwise than these tables and attributes (the first difference), or None."""
    held, wanted = dict(group.attrs).get("segprep") or {}, attrs["segprep"]
    for key, value in wanted.items():
        if held.get(key) != value:
            what = {"version": "dataset version", "segprep_version": "made by segprep",
                    "parameters": "calib options"}.get(key, key.replace("_", " "))
            return f"its {what} is {held.get(key)!r}, this run's {value!r}" if key != "parameters" else \
                f"its {what} are {held.get(key)}, this run's {value}"
    for name, columns in (("scans", scans), ("views", views)):
        for col, values in columns.items():
            stored = group[name][col][...]
            if stored.shape != values.shape:
                return f"its {name} table has {len(stored)} rows, this run's {len(values)}"
            if not np.array_equal(stored.astype(values.dtype), values):
                changed = int(np.count_nonzero((stored.astype(values.dtype) != values).reshape(len(values), -1).any(1)))
                return f"{changed} of its {len(values)} {name} rows differ in {name}/{col}"
    return None
