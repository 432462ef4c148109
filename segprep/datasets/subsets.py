"""Labeled subsets of the train split for semi-supervised training (LaserMix protocol).

A subset is either a seeded uniform draw of floor(p * N) train scans, or a LaserMix-style list
file: one entry per line, nuScenes sample tokens (or LIDAR_TOP sample_data tokens, segprep's scan ids) or
KITTI scan paths such as `sequences/00/velodyne/000123.bin` (any path ending in SS/velodyne/NNNNNN.bin, or
"SS/NNNNNN").
"""

from __future__ import annotations

import math
import re
import warnings
from pathlib import Path

import numpy as np

from segprep.datasets.records import ScanInfo
from segprep.errors import InputError, SegprepWarning, read_text

_KITTI_ENTRY = re.compile(r"(?:^|/)(\d{2})/(?:velodyne/)?(\d{6})(?:\.bin)?$")  # a whole folder name: not 100/


def draw_labeled(train_ids: list[str], fraction: float, seed: int) -> set[str]:
    """floor(fraction * N) ids drawn uniformly without replacement from the N train scan ids."""
    if not 0.0 < fraction <= 1.0:
        raise InputError(None, f"--labeled-fraction must be in (0, 1], got {fraction}")
    if seed < 0:  # numpy seeds non-negative integers only
        raise InputError(None, f"--split-seed must be >= 0, got {seed}")
    k = math.floor(fraction * len(train_ids))
    picks = np.random.default_rng(seed).choice(len(train_ids), size=k, replace=False)
    return {train_ids[i] for i in sorted(picks)}


def _entry_key(entry: str) -> str:
    """A list entry -> the scan key it names: a nuScenes sample token or KITTI "SS/NNNNNN"."""
    m = _KITTI_ENTRY.search(entry.replace("\\", "/"))
    return f"{m.group(1)}/{m.group(2)}" if m else entry


def read_labeled_list(path: Path, train_scans: list[ScanInfo]) -> set[str]:
    """Scan ids named by a LaserMix-style list file; every entry must be a train scan."""
    path = Path(path)
    if path.suffix.lower() in (".pkl", ".pickle"):  # LaserMix's mmdetection3d info files
        raise InputError(path, "is a pickle (mmdetection3d infos?): a labeled list is a text file of one nuScenes "
                               "sample token or KITTI scan path per line")
    entries = [ln.strip() for ln in read_text(path, "labeled list").splitlines() if ln.strip()]
    by_key = {s.id: s.id for s in train_scans} | {s.token: s.id for s in train_scans if s.token}
    unknown = [e for e in entries if _entry_key(e) not in by_key]
    if unknown:
        raise InputError(path, f"{len(unknown)} entries are not train scans of this dataset (first: {unknown[0]!r})")
    ids = {by_key[_entry_key(e)] for e in entries}
    if len(ids) < len(entries):  # two lists concatenated, say: fewer labeled scans than lines, not silently
        warnings.warn(SegprepWarning(f"{path}: {len(entries) - len(ids)} entries name a scan listed before; the "
                                     f"labeled subset has {len(ids)} scans, not {len(entries)}"), stacklevel=2)
    return ids


def labeled_ids(
    scans: list[ScanInfo], fraction: float | None = None, seed: int = 0, list_file: Path | None = None
) -> set[str]:
    """Ids of the labeled train scans. Without a fraction or list: every train scan with labels."""
    train = [s for s in scans if s.split == "train" and s.label is not None]
    if fraction is not None and list_file is not None:
        raise InputError(None, "give --labeled-fraction or --labeled-list, not both")
    if list_file is not None:
        return read_labeled_list(list_file, train)
    if fraction is not None:
        return draw_labeled([s.id for s in train], fraction, seed)
    return {s.id for s in train}
