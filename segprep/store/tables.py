"""Reading a store's calib tables back: views/{K, T_*} checked as cameras on a rigid rig, the scans table as
ScanInfo records, and the points of its scans through the dataset reader (no dataset table is parsed)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from segprep.datasets.records import ScanInfo
from segprep.errors import InputError, file_stat
from segprep.geometry import rigid_mask

__all__ = ["StoreScans", "check_root_holds", "check_scan", "first_bad_view", "read_scans", "read_view_calibration"]


MAX_RIG_TRANSLATION_M = 1e4  # a camera this far from its LiDAR is no rig: an edited or corrupt transform


def first_bad_view(columns: dict[str, np.ndarray]) -> tuple[int, str] | None:
    """(row, column) of the first view whose calibration cannot be a pinhole camera on a rigid rig, or None.
    `columns`: views columns K (V, 3, 3) and / or T_* (V, 4, 4); K is told first when a row has both wrong.
    A pinhole K is upper triangular with positive focal lengths and bottom row (0, 0, 1); a rig transform is
    rigid with its translation within MAX_RIG_TRANSLATION_M."""
    checks = []  # (column, (V,) bool bad)
    for name, a in columns.items():
        a = np.asarray(a, dtype=np.float64)
        if name == "K":
            K = a.reshape(-1, 3, 3)
            pinhole = (np.isfinite(K).all((1, 2)) & (K[:, 0, 0] > 0) & (K[:, 1, 1] > 0) & (K[:, 1, 0] == 0)
                       & (K[:, 2] == [0, 0, 1]).all(1))
            checks.append((name, ~pinhole))
        elif name.startswith("T_"):
            T = a.reshape(-1, 4, 4)
            with np.errstate(invalid="ignore"):
                near = np.abs(T[:, :3, 3]).max(1) <= MAX_RIG_TRANSLATION_M
            checks.append((name, ~(rigid_mask(T) & near)))
    checks.sort(key=lambda c: c[0] != "K")
    bad = np.any([b for _, b in checks], axis=0) if checks else np.zeros(0, dtype=bool)
    if not bad.any():
        return None
    i = int(np.argmax(bad))
    return i, next(name for name, b in checks if b[i])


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
        what = ("K is not a pinhole camera's (finite, focal lengths > 0, upper triangular, bottom row 0 0 1)"
                if name == "K" else f"{name} is not a rigid transform within {MAX_RIG_TRANSLATION_M:g} m of the LiDAR")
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
