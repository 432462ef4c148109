"""Synthetic SemanticKITTI / ScribbleKITTI datasets in the real odometry layout.

    write_kitti(out, scans=2, sequences=1, seed=0, image_scale=1.0, scribbles=False)

writes into the existing, empty directory `out`:

    sequences/SS/velodyne/NNNNNN.bin    float32 x 4 (x, y, z, remission in [0, 1]), velodyne frame
    sequences/SS/labels/NNNNNN.label    uint32: raw semantic | instance << 16 (every sequence)
    sequences/SS/scribbles/NNNNNN.label (scribbles=True, train sequences only) same format, raw 0
                                        (unlabeled) except for ~8 % of the points in scribble runs
    sequences/SS/image_2/NNNNNN.png     RGB camera 2, rendered at the LiDAR time
    sequences/SS/calib.txt              P0..P3, Tr (odometry format, the real sequence's values)
    sequences/SS/poses.txt              cam0 pose of each scan relative to cam0 of scan 0
    sequences/SS/times.txt              seconds
    segprep_gt/...                      per-image ground truth (see synth.groundtruth)

Sensor model: a Velodyne HDL-64-like LiDAR (64 beams, +3 deg .. -25 deg, 2000 azimuth steps,
80 m) mounted 1.73 m above the ground, velodyne frame x forward, y left, z up; scans at 10 Hz
(scan k at t = 0.1 k s), ego-motion compensated (every point in the LiDAR frame at t). The camera
fires when the LiDAR looks forward, so image_2 is rendered at the LiDAR time. Points are written
ring by ring (top beam first), each ring in increasing azimuth atan2(y, x) from the rear.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from segprep.errors import InputError
from segprep.geometry import invert_T, make_T
from segprep.labels import IGNORE, raw_to_train, synth_to_raw
from segprep.synth.groundtruth import write_image_gt

# k-th synthetic sequence -> its name (k=0 train, k=1 val, then the other train sequences, 03 last)
SEQUENCE_ORDER = ["00", "08", "01", "02", "04", "05", "06", "07", "09", "10", "03"]

SCAN_PERIOD_S = 0.1
LIDAR_HEIGHT_M = 1.73
ELEVATIONS_DEG = np.linspace(3.0, -25.0, 64)
N_AZIMUTH = 2000
MAX_RANGE_M = 80.0
SCRIBBLE_FRACTION = 0.0806  # ScribbleKITTI: 8.06 % of the points are labeled
THING_RAW_MAX = 40  # KITTI raw labels below 40 (vehicles, persons) carry instance ids

class _RealCalibration(NamedTuple):
    """One recording day's calib.txt of KITTI odometry: K shared by P0..P3, their 4th columns, Tr (3, 4)
    velodyne -> cam0, and image_2's (W, H)."""

    K: np.ndarray
    P_col4: dict[str, np.ndarray]
    Tr: np.ndarray
    size: tuple[int, int]


# The real values (calib.txt of KITTI odometry), so that sequences differ as on disk: a reader that
# calibrated one sequence with another's file would project points metres off.
_CALIB_00_02 = _RealCalibration(  # sequences 00-02 and 13-21
    np.array([[718.856, 0.0, 607.1928], [0.0, 718.856, 185.2157], [0.0, 0.0, 1.0]]),
    {"P0": np.zeros(3), "P1": np.array([-386.1448, 0.0, 0.0]), "P2": np.array([45.38225, -0.1130887, 0.003779761]),
     "P3": np.array([-337.2877, 2.369057, 0.004915215])},
    np.array([[4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
              [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
              [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01]]),
    (1241, 376))
_CALIB_03 = _RealCalibration(
    np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]]),
    {"P0": np.zeros(3), "P1": np.array([-387.5744, 0.0, 0.0]), "P2": np.array([44.85728, 0.2163791, 0.002745884]),
     "P3": np.array([-339.5242, 2.199936, 0.002729905])},
    np.array([[2.347736981471e-04, -9.999441545438e-01, -1.056347781105e-02, -2.796816941295e-03],
              [1.044940741659e-02, 1.056535364138e-02, -9.998895741176e-01, -7.510879138296e-02],
              [9.999453885620e-01, 1.243653783865e-04, 1.045130299567e-02, -2.721327964059e-01]]),
    (1242, 375))
_CALIB_04_12 = _RealCalibration(
    np.array([[707.0912, 0.0, 601.8873], [0.0, 707.0912, 183.1104], [0.0, 0.0, 1.0]]),
    {"P0": np.zeros(3), "P1": np.array([-379.8145, 0.0, 0.0]), "P2": np.array([46.88783, 0.1178601, 0.006203223]),
     "P3": np.array([-333.4597, 1.93013, 0.003318498])},
    np.array([[-1.857739385241e-03, -9.999659513510e-01, -8.039975204516e-03, -4.784029760483e-03],
              [-6.481465826011e-03, 8.051860151134e-03, -9.999466081774e-01, -7.337429464231e-02],
              [9.999773098287e-01, -1.805528627661e-03, -6.496203536139e-03, -3.339968064433e-01]]),
    (1226, 370))


def _real_calibration(sequence: str) -> _RealCalibration:
    """The real calibration of a KITTI odometry sequence ("00".."21")."""
    s = int(sequence)
    return _CALIB_03 if s == 3 else _CALIB_04_12 if 4 <= s <= 12 else _CALIB_00_02


def image_size(sequence: str) -> tuple[int, int]:
    """(W, H) of image_2 in the real sequence."""
    return _real_calibration(sequence).size


def calibration(sequence: str, image_scale: float = 1.0) -> tuple[dict[str, np.ndarray], np.ndarray, tuple[int, int]]:
    """({"P0".."P3": (3, 4)}, Tr (4, 4) velodyne -> cam0 with its rotation made exactly orthonormal, (W, H)) of
    a synthetic sequence at `image_scale`."""
    real = _real_calibration(sequence)
    W0, H0 = real.size
    W, H = max(1, int(round(W0 * image_scale))), max(1, int(round(H0 * image_scale)))
    S = np.diag([W / W0, H / H0, 1.0])
    P = {k: S @ np.concatenate([real.K, col[:, None]], axis=1) for k, col in real.P_col4.items()}
    U, _, Vt = np.linalg.svd(real.Tr[:, :3])
    return P, make_T(U @ Vt, real.Tr[:, 3]), (W, H)


def _fmt(values, fmt: str) -> str:
    return " ".join(fmt % v for v in np.asarray(values, dtype=np.float64).ravel() + 0.0)  # no "-0"


def _sequence_seed(seed: int, k: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(k), 0x4B495454]).generate_state(1)[0])


def _scan_order(points: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """Permutation writing the scan ring by ring from the top beam down (the world's ring 0 is the
    lowest beam), each ring by increasing azimuth atan2(y, x), starting behind the sensor."""
    az = np.arctan2(points[:, 1], points[:, 0])
    return np.lexsort((az, -np.asarray(ring, dtype=np.int64)))


def scribble_mask(raw: np.ndarray, ring: np.ndarray, rng: np.random.Generator,
                  fraction: float = SCRIBBLE_FRACTION) -> np.ndarray:
    """(N,) bool: simulated annotator scribbles over a scan stored in scan order (ring by ring).

    Scribbles are contiguous runs of consecutive points on one ring that stay inside one
    same-label segment (an annotator's stroke crossing a surface); labels without a training
    class (unlabeled, other-object, ...) are never scribbled. Runs are drawn at random from the
    segments until `fraction` of the points is covered.
    """
    n = len(raw)
    mask = np.zeros(n, dtype=bool)
    if n == 0:
        return mask
    brk = np.flatnonzero((raw[1:] != raw[:-1]) | (ring[1:] != ring[:-1])) + 1
    starts = np.concatenate([[0], brk])
    lengths = np.diff(np.concatenate([starts, [n]]))
    ok = (lengths >= 3) & (raw_to_train("scribblekitti", raw[starts]) != IGNORE)
    starts, lengths = starts[ok], lengths[ok]
    if len(starts) == 0:
        return mask
    target = int(round(fraction * n))
    # a stroke covers 10-30 % of its segment (at least 2 points, at most 150), away from the edges
    run = np.clip((lengths * rng.uniform(0.1, 0.3, len(lengths))).astype(np.int64), 2, 150)
    run = np.minimum(run, lengths - 2)
    off = 1 + (rng.random(len(lengths)) * (lengths - 2 - run + 1)).astype(np.int64)
    order = rng.permutation(len(starts))
    covered = np.cumsum(run[order])
    take = order[: int(np.searchsorted(covered, target)) + 1]
    first = starts[take] + off[take]
    edges = np.zeros(n + 1, dtype=np.int64)  # +1 where a stroke starts, -1 after it ends
    np.add.at(edges, first, 1)
    np.add.at(edges, first + run[take], -1)
    return np.cumsum(edges[:n]) > 0


def write_kitti(out: Path, scans: int = 2, sequences: int = 1, seed: int = 0,
                image_scale: float = 1.0, scribbles: bool = False) -> None:
    """Write a synthetic SemanticKITTI (scribbles=True: ScribbleKITTI) dataset into `out`."""
    from segprep.synth.world import World  # imported late: written in parallel

    out = Path(out)
    if not 1 <= sequences <= len(SEQUENCE_ORDER):
        raise InputError(None, f"sequences must be in 1..{len(SEQUENCE_ORDER)}, got {sequences}")
    if scans < 1:
        raise InputError(None, f"scans must be >= 1, got {scans}")
    if not 0 < image_scale < math.inf:
        raise InputError(None, f"image_scale must be a finite number > 0, got {image_scale}")
    if seed < 0:  # numpy seeds non-negative integers only
        raise InputError(None, f"seed must be >= 0, got {seed}")
    dataset = "scribblekitti" if scribbles else "semantickitti"
    T_ego_lidar = make_T(np.eye(3), [0.0, 0.0, LIDAR_HEIGHT_M])

    for k in range(sequences):
        seq = SEQUENCE_ORDER[k]
        train = seq != "08"
        P, Tr, (W, H) = calibration(seq, image_scale)
        K2 = P["P2"][:, :3]
        t2 = np.linalg.solve(K2, P["P2"][:, 3])
        T_cam0_cam2 = make_T(np.eye(3), -t2)
        T_lidar_cam2 = invert_T(Tr) @ T_cam0_cam2

        d = out / "sequences" / seq
        dirs = ["velodyne", "labels", "image_2"] + (["scribbles"] if scribbles and train else [])
        for sub in dirs:
            (d / sub).mkdir(parents=True, exist_ok=True)
        with open(d / "calib.txt", "w") as f:
            for key in ("P0", "P1", "P2", "P3"):
                f.write(f"{key}: {_fmt(P[key], '%.12e')}\n")
            f.write(f"Tr: {_fmt(Tr[:3], '%.12e')}\n")

        world = World(seed=_sequence_seed(seed, k), duration_s=scans * SCAN_PERIOD_S)
        rng = np.random.default_rng(_sequence_seed(seed, k) ^ 0x5C)
        times, poses = [], []
        T_world_cam0_first = None
        for i in range(scans):
            t = i * SCAN_PERIOD_S
            name = f"{i:06d}"
            T_world_lidar = world.ego_pose(t) @ T_ego_lidar
            T_world_cam0 = T_world_lidar @ invert_T(Tr)
            if T_world_cam0_first is None:
                T_world_cam0_first = T_world_cam0
            poses.append(np.eye(4) if i == 0 else invert_T(T_world_cam0_first) @ T_world_cam0)
            times.append(t)

            scan = world.lidar_scan(T_world_lidar, ELEVATIONS_DEG, N_AZIMUTH, MAX_RANGE_M)
            pts = np.asarray(scan["points"], dtype=np.float64)
            ring = np.asarray(scan["ring"], dtype=np.int64)
            order = _scan_order(pts, ring)
            pts, ring = pts[order], ring[order]
            raw = synth_to_raw(dataset, np.asarray(scan["material"])[order])
            inst = np.asarray(scan["instance"], dtype=np.int64)[order] & 0xFFFF
            inst = np.where(raw < THING_RAW_MAX, inst, 0)
            label = (raw.astype(np.uint32) & 0xFFFF) | (inst.astype(np.uint32) << 16)
            bin_ = np.empty((len(pts), 4), dtype=np.float32)
            bin_[:, :3] = pts
            bin_[:, 3] = np.clip(np.asarray(scan["intensity"], dtype=np.float32)[order], 0.0, 1.0)
            bin_.tofile(d / "velodyne" / f"{name}.bin")
            label.tofile(d / "labels" / f"{name}.label")
            if scribbles and train:
                mask = scribble_mask(raw, ring, rng)
                np.where(mask, label, np.uint32(0)).astype(np.uint32).tofile(d / "scribbles" / f"{name}.label")

            render = world.render(T_world_lidar @ T_lidar_cam2, K2, H, W)
            image_rel = f"sequences/{seq}/image_2/{name}.png"
            if not cv2.imwrite(str(out / image_rel), cv2.cvtColor(render["rgb"], cv2.COLOR_RGB2BGR)):
                raise OSError(f"could not write {out / image_rel}")
            write_image_gt(out, image_rel, dataset, render)

        with open(d / "poses.txt", "w") as f:
            for p in poses:
                f.write(_fmt(p[:3], "%e") + "\n")
        with open(d / "times.txt", "w") as f:
            for t in times:
                f.write("%e\n" % t)
