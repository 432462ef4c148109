"""What the figures read from a store and a dataset root: views, scans, groups, with bad input as InputError."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from segprep.errors import InputError
from segprep.store.store import child_groups

__all__ = ["ViewInfo", "load_ground_truth_scan", "load_scan", "open_viz_store", "refuse_inside_inputs", "require_group",
           "resolve_scan", "resolve_view", "view_info"]


def refuse_inside_inputs(out: str | Path, option: str = "--out", *, root: str | Path | None = None,
                         store: str | Path | None = None) -> None:
    """InputError naming `out` (the value of `option`) where it is the dataset root or the store or lies inside
    one, links resolved: a figure there would replace a camera image or a store file, or sit among them."""
    # realpath, not Path.resolve: it resolves the existing parents of a path not there yet, and leaves a link
    # loop to the write to report (Path.resolve raises RuntimeError)
    p = Path(os.path.realpath(out))
    for what, flag, d in (("the dataset root", "--root", root), ("the store", "--store", store)):
        real = Path(os.path.realpath(d)) if d is not None else None
        if real in (p, *p.parents):
            raise InputError(out, f"is {'' if p == real else 'inside '}{what} ({flag} {d}), which a figure must not "
                                  f"write into; pick another {option}")


def open_viz_store(store: str | Path, dataset: str | None = None, reads: tuple[str, ...] | None = ()):
    """The opened, checked store (segprep.store.open_store), read-only; of the per-view groups, those in
    `reads` (None: all) are checked for lost files."""
    from segprep.store import open_store

    return open_store(store, dataset=dataset, reads=reads)


def require_group(top, store: str | Path, name: str, hint: str):
    """Group `name` of the store, or InputError naming the command that makes it."""
    if name not in child_groups(top):
        raise InputError(store, f"no {name} group in this store ({hint})")
    return top[name]


def _num_views(top) -> int:
    return int(top["views"].attrs["count"])


def resolve_scan(top, store: str | Path, scan: int | str) -> int:
    """Store scan row of `scan`: a row index (int, or a string of digits) or a scan id (nuScenes LIDAR_TOP
    token, KITTI "SS/NNNNNN")."""
    scans = top["scans"]
    n = int(scans.attrs["count"])
    if isinstance(scan, (int, np.integer)) or (isinstance(scan, str) and scan.strip().isdigit()):
        k = int(scan)
        if not 0 <= k < n:
            raise InputError(store, f"scan index {k} is out of range (the store has {n} scans: 0..{n - 1})")
        return k
    ids = [str(x) for x in scans["id"][...].tolist()]
    if scan not in ids:
        raise InputError(store, f"no scan with id {scan!r} in this store")
    return ids.index(scan)


def resolve_view(top, store: str | Path, view: int | None = None, camera: str | None = None,
                 scan: int | str | None = None) -> int:
    """The views row of `view` (an index), or of the (camera, scan) pair. InputError when out of range or absent."""
    n = _num_views(top)
    if view is not None:
        if camera is not None or scan is not None:
            raise InputError(None, "give either --view INDEX or --camera NAME --scan SCAN, not both")
        if not 0 <= int(view) < n:
            raise InputError(store, f"view index {view} is out of range (the store has {n} views: 0..{n - 1})")
        return int(view)
    if camera is None or scan is None:
        raise InputError(None, "say which view: --view INDEX, or --camera NAME with --scan SCAN")
    k = resolve_scan(top, store, scan)
    views = top["views"]
    cams = np.array([str(c) for c in views["camera"][...].tolist()], dtype=object)
    rows = np.flatnonzero((cams == camera) & (np.asarray(views["scan_index"][...]) == k))
    if not len(rows):
        known = ", ".join(dict.fromkeys(cams.tolist()))
        raise InputError(store, f"scan {k} has no view of camera {camera!r} (cameras: {known})")
    return int(rows[0])


@dataclass
class ViewInfo:
    index: int
    camera: str
    image: str  # path relative to the dataset root
    hw: tuple[int, int]
    K: np.ndarray  # (3, 3)
    T_lidar_cam: np.ndarray  # (4, 4) capture-time pose
    scan_index: int
    scan_id: str


def view_info(top, store: str | Path, i: int) -> ViewInfo:
    from segprep.store.tables import read_view_calibration

    v = top["views"]
    hw = tuple(int(x) for x in v["hw"][i])
    calib = read_view_calibration(top, store, slice(i, i + 1), names=("K", "T_lidar_cam"))
    return ViewInfo(i, str(v["camera"][i]), str(v["image"][i]), hw, calib["K"][0], calib["T_lidar_cam"][0],
                    int(v["scan_index"][i]), str(v["scan"][i]))


def load_scan(top, root: str | Path, scan_row: int, dataset: str, version: str | None = None):
    """The dataset reader's Scan (points (N, 4), labels) of store scan row `scan_row`."""
    from segprep.datasets import open_dataset
    from segprep.store.tables import check_root_holds, read_scans

    meta = dict(top.attrs["segprep"])
    info = read_scans(top)[scan_row]
    check_root_holds(root, info)
    reader = open_dataset(dataset, root, version=version if version is not None else meta.get("version"),
                          split=meta.get("split", "all"), cameras=False, scans=[info])
    return reader.load(info)


def load_ground_truth_scan(top, root: str | Path, scan_row: int, dataset: str, version: str | None = None):
    """`load_scan` with the labels LiDAR-only inference scores against: ScribbleKITTI's are SemanticKITTI's full
    labels/ (read through that reader, on the scan's split), not the scribbles its store's scans table names."""
    from segprep.datasets import open_dataset
    from segprep.store.tables import check_root_holds, read_scans
    from segprep.train.evaluate import inference_dataset

    scored = inference_dataset(dataset)
    if scored == dataset:
        return load_scan(top, root, scan_row, dataset, version)
    info = read_scans(top)[scan_row]
    check_root_holds(root, info)
    reader = open_dataset(scored, root, split=info.split, cameras=False)
    found = [s for s in reader.scans if s.id == info.id]
    if not found:
        raise InputError(Path(root) / info.lidar, f"scan {info.id} of the store is not among the {scored} scans of "
                                                  f"split {info.split} of this root")
    return reader.load(found[0])
