"""Plain records the dataset readers return (Pointcept style: data, no behaviour)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# The bound on a timestamp readers accept (|t| < 2^62 µs, ~146,000 years): the store keeps int64 microseconds,
# and the difference of two timestamps (parallax's dt_us) must fit int64 too.
MAX_ABS_TIME_US = 2**62


@dataclass(frozen=True)
class View:
    """One camera image of a scan.

    `T_lidar_cam` (4, 4) maps camera-frame points to the LiDAR frame at the LiDAR's timestamp,
    with the camera placed where it was at its own capture time (ego motion between the two
    times included). `T_lidar_cam_lidar_time` is the plain projection's transform, which places
    the camera at the LiDAR time (rig extrinsics only); for KITTI the two are equal.
    """

    camera: str
    image: str  # path relative to the dataset root
    hw: tuple[int, int]  # (H, W)
    K: np.ndarray  # (3, 3)
    T_lidar_cam: np.ndarray  # (4, 4)
    T_lidar_cam_lidar_time: np.ndarray  # (4, 4)
    t_cam_us: int
    t_lidar_us: int


@dataclass(frozen=True)
class ScanInfo:
    """One LiDAR scan: where its files are and what cameras saw it. Points are read on demand."""

    id: str  # nuScenes LIDAR_TOP sample_data token, KITTI "SS/NNNNNN"
    lidar: str  # path relative to the dataset root
    label: str | None  # path relative to the root of the training labels, None when unlabeled
    split: str  # train | val | test
    timestamp_us: int
    views: tuple[View, ...] = field(default_factory=tuple)
    token: str = ""  # nuScenes sample token (what LaserMix lists name); "" for KITTI


@dataclass
class Scan:
    """A scan with its data loaded."""

    info: ScanInfo
    points: np.ndarray  # (N, 4) float32: x, y, z (LiDAR frame, metres), intensity
    raw_labels: np.ndarray | None  # (N,) int64 raw dataset labels, None when unlabeled
    labels: np.ndarray | None  # (N,) uint8 training classes with labels.IGNORE, None when unlabeled
