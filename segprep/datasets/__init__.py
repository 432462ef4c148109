"""Dataset readers: each lists `ScanInfo` records and loads `Scan`s (see records.py).

A reader has `name`, `root`, `version`, `split`, `scans`, and the methods `verify(info) -> int`
(stat the scan's files, return its point count) and `load(info) -> Scan`, which need no more than the
ScanInfo: a reader given the scans of a store reads none of the dataset's index.
"""

from __future__ import annotations

from pathlib import Path

from segprep.errors import InputError

DATASETS = ("nuscenes", "semantickitti", "scribblekitti")


def split_names(name: str) -> tuple[str, ...]:
    """Every split dataset `name` knows, in any version (which ones a version has, its reader checks)."""
    if name == "nuscenes":
        from segprep.datasets.nuscenes import SPLITS_OF_VERSION

        return tuple(sorted({s for splits in SPLITS_OF_VERSION.values() for s in splits}))
    from segprep.datasets.semantickitti import SPLITS

    return SPLITS


def open_dataset(name: str, root: str | Path, version: str | None = None, split: str = "all", cameras: bool = True,
                 scans: list | None = None):
    """The reader of dataset `name` at `root`, restricted to `split`; `cameras=False` for LiDAR-only work
    (train, eval, predict), which then needs no camera image on disk. `scans`: the records to read, e.g. a
    store's (segprep.store.tables.read_scans), instead of the dataset's index: nuScenes' JSON tables, which
    for v1.0-trainval take ~20 s and ~2.3 GiB in every process that parses them, are then not read."""
    if name == "nuscenes":
        from segprep.datasets.nuscenes import NuScenesReader as Reader
    elif name == "semantickitti":
        from segprep.datasets.semantickitti import SemanticKittiReader as Reader
    elif name == "scribblekitti":
        from segprep.datasets.semantickitti import ScribbleKittiReader as Reader
    else:
        raise InputError(None, f"unknown dataset {name!r} (expected one of {', '.join(DATASETS)})")
    return Reader(Path(root), version=version, split=split, cameras=cameras, scans=scans)
