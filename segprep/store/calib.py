"""`segprep calib`: the views and scans tables of a dataset split, written as a new store."""

from __future__ import annotations

import dataclasses
import json
import os
import time
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from segprep.datasets.records import ScanInfo
from segprep.errors import InputError, SegprepWarning, file_stat
from segprep.geometry import rigid_mask
from segprep.store.store import atomic_store, open_store, root_attributes, write_table


def first_bad_view(columns: dict[str, np.ndarray]) -> tuple[int, str] | None:
    """(row, column) of the first view whose calibration cannot be a pinhole camera on a rigid rig, or None.
    `columns`: views columns K (V, 3, 3) and / or T_* (V, 4, 4); K is told first when a row has both wrong."""
    checks = []  # (column, (V,) bool bad)
    for name, a in columns.items():
        a = np.asarray(a, dtype=np.float64)
        if name == "K":
            K = a.reshape(-1, 3, 3)
            checks.append((name, ~(np.isfinite(K).all((1, 2)) & (K[:, 0, 0] > 0) & (K[:, 1, 1] > 0))))
        elif name.startswith("T_"):
            checks.append((name, ~rigid_mask(a.reshape(-1, 4, 4))))
    checks.sort(key=lambda c: c[0] != "K")
    bad = np.any([b for _, b in checks], axis=0) if checks else np.zeros(0, dtype=bool)
    if not bad.any():
        return None
    i = int(np.argmax(bad))
    return i, next(name for name, b in checks if b[i])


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


def read_view_calibration(top, store: str | Path, rows=slice(None),
                          names=("K", "T_lidar_cam", "T_lidar_cam_lidar_time")) -> dict[str, np.ndarray]:
    """views/{names} of `rows` as float64 ((V, 3, 3) K, (V, 4, 4) transforms), refused with an InputError
    naming a bad view when one is not a pinhole camera on a rigid rig. calib checks the same when
    it writes; reading checks again because a store can be edited afterwards."""
    views = top["views"]
    out = {n: np.asarray(views[n][rows], dtype=np.float64) for n in names}
    bad = first_bad_view(out)
    if bad is not None:
        i, name = int(np.arange(views["hw"].shape[0])[rows][bad[0]]), bad[1]
        what = "K has a non-finite or non-positive focal length" if name == "K" else f"{name} is not a rigid transform"
        raise InputError(Path(store) / "views", f"view {i} ({views['camera'][i]} of scan {views['scan'][i]}): "
                                                f"{what}; was the store edited after calib? (rerun `segprep calib`)")
    return out


def read_scans(top) -> list[ScanInfo]:
    """The store's scans table as the records calib wrote it from (views=(): the cameras are group views)."""
    t = top["scans"]
    columns = {c: t[c][...].tolist() for c in ("id", "token", "lidar", "label", "split", "timestamp_us")}
    return [ScanInfo(id=str(i), lidar=str(lidar), label=str(label) or None, split=str(split), timestamp_us=int(t_us),
                     token=str(token))
            for i, token, lidar, label, split, t_us in zip(*columns.values())]


def check_root_holds(root: str | Path, info: ScanInfo) -> None:
    """Refuse a dataset root without the LiDAR file of the store's scan `info`: the root of another dataset
    most likely, told as such before a job writes anything."""
    path = Path(root) / info.lidar
    file_stat(path, f"LiDAR file is missing (a scan of the store: is {root} the dataset the store was made from?)")


def check_scan(reader, info: ScanInfo, stored_points: int) -> None:
    """Refuse the store's scan `info` whose files `reader` finds missing or bad, or whose point count is not the
    one calib stored (file sizes only: nothing is read)."""
    n = reader.verify(info)
    if n != stored_points:
        raise InputError(Path(reader.root) / info.lidar, f"scan has {n} points, the store's scans table says "
                                                         f"{stored_points} (files changed since calib?)")


class StoreScans:
    """Points of the store's scans, read through the dataset reader; the last scan is kept. LiDAR only:
    the cameras are the store's views, so no image has to be on disk, and the scans are the store's, so
    no dataset table is parsed."""

    def __init__(self, top, root: Path, dataset: str):
        from segprep.datasets import open_dataset

        meta = top.attrs["segprep"]
        self.infos = [dataclasses.replace(s, label=None) for s in read_scans(top)]  # points only
        self.reader = open_dataset(dataset, root, version=meta.get("version"), split=meta.get("split", "all"),
                                   cameras=False, scans=self.infos)
        self.num_points = np.asarray(top["scans"]["num_points"][...], dtype=np.int64)
        self._cached: tuple[int, np.ndarray] | None = None
        self.read_time = 0.0
        check_root_holds(root, self.infos[0])  # before anything is written
        check_scan(self.reader, self.infos[0], self.num_points[0])

    def check(self, k: int) -> None:
        """Refuse scan k if its file is missing or not the size calib found (a stat, nothing read)."""
        check_scan(self.reader, self.infos[k], self.num_points[k])

    def points(self, k: int) -> np.ndarray:
        if self._cached is None or self._cached[0] != k:
            t0 = time.perf_counter()
            self.check(k)
            pts = self.reader.load(self.infos[k]).points
            self._cached = (k, np.asarray(pts[:, :3], dtype=np.float64))
            self.read_time += time.perf_counter() - t0
        return self._cached[1]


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
    What looks incomplete is warned about (warn_incomplete).
    """
    check_store_target(store, reader.root)
    scans = reader.scans
    if not scans:
        raise InputError(reader.root, f"no scans in split {reader.split!r}")
    warn_incomplete(reader, store, labeled, any(parameters.get(k) is not None
                                                 for k in ("labeled_fraction", "labeled_list")))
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
                         f"invalid intrinsics for {cam} (focal lengths {K[0, 0]}, {K[1, 1]})" if name == "K" else
                         f"camera-to-LiDAR transform of {cam} is not a rigid transform")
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
        return {**summary, "unchanged": True}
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
