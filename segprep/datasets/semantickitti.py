"""SemanticKITTI and ScribbleKITTI readers (KITTI odometry layout).

    root/sequences/SS/{velodyne/NNNNNN.bin, labels/NNNNNN.label, image_2/NNNNNN.png,
                       calib.txt, poses.txt, times.txt}     (+ scribbles/NNNNNN.label: ScribbleKITTI)

- Splits: train 00-07, 09, 10; val 08; test 11-21; "all" = every two-digit sequence folder present
  (sequences outside 00-21 count as test).
- Labels: SemanticKITTI reads labels/ wherever present (ScanInfo.label None where absent);
  ScribbleKITTI reads scribbles/ for TRAIN sequences (a train sequence without scribbles/ is an
  error) and labels/ for val; scribble raw 0 (unlabeled) maps to ignore.
- One View per scan: camera "image_2", K = P2[:, :3], T_lidar_cam = inv(Tr) · T_cam0<-cam2 with
  T_cam0<-cam2 = [I | -t2], t2 = K2^-1 P2[:, 3] (so the projection equals KITTI's P2 · Tr · X);
  the camera fires with the LiDAR (t_cam_us = t_lidar_us) and T_lidar_cam_lidar_time = T_lidar_cam.
  (H, W) come from the first PNG header of each sequence (verify() checks every image's header).
- poses.txt is optional (not needed by the records); when present its line count must match the
  scans. `lidar_poses(sequence)` returns LiDAR-frame poses Tr^-1 · P · Tr.
- times.txt: seconds per scan (KITTI's 0.000000e+00, 1.036594e-01, ...), stored as int64 microseconds; any
  sign or order is accepted (nothing relies on it), |t| must be below records.MAX_ABS_TIME_US. The values
  of calib.txt, poses.txt and times.txt must be finite (NaN, inf, or past float64 like 1e400, is refused
  with its line); the text files must be UTF-8 (segprep.errors.read_text).
- Bad input raises segprep.errors.InputError(path, problem), a directory where a file should be too
  (segprep.errors.file_stat). Points that are not finite (NaN or
  inf) are refused by load(), not dropped: dropping would silently misalign them with the labels.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from segprep.errors import InputError, file_stat, read_text
from segprep.geometry import RIGID_TOL, invert_T, is_rotation, make_T
from segprep.labels import raw_to_train
from segprep.datasets.image_files import png_size
from segprep.datasets.records import MAX_ABS_TIME_US, Scan, ScanInfo, View

TRAIN_SEQUENCES = ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10")
VAL_SEQUENCES = ("08",)
SPLITS = ("train", "val", "test", "all")
CAMERA = "image_2"
_POINT_BYTES = 16


def sequence_split(sequence: str) -> str:
    if sequence in TRAIN_SEQUENCES:
        return "train"
    if sequence in VAL_SEQUENCES:
        return "val"
    return "test"


CALIB_KEYS = ("P0", "P1", "P2", "P3", "Tr")


def read_calib(path: Path) -> dict[str, np.ndarray]:
    """calib.txt -> {"P0".."P3", "Tr": (3, 4)}, the keys present ("Tr_velo_to_cam", KITTI object's name, read as
    "Tr"). Other keys (R0_rect, Tr_imu_to_velo, KITTI raw's calib_time, ...) and '#' comments are skipped; a
    matrix given twice is refused: which one holds would be a guess."""
    file_stat(path, "calibration file missing")
    out, line_of = {}, {}
    for n, line in enumerate(read_text(path, "calibration file").splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        key, sep, rest = line.partition(":")
        key = key.strip()
        if not sep:
            raise InputError(path, f"line {n}: expected 'KEY: 12 numbers'")
        written, key = key, "Tr" if key == "Tr_velo_to_cam" else key
        if key not in CALIB_KEYS:
            continue
        if key in line_of:
            name = key if written == key else f"{written} (= {key})"
            raise InputError(path, f"line {n}: {name} given again (first on line {line_of[key]})")
        line_of[key] = n
        try:
            vals = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise InputError(path, f"line {n} ({key}): not a list of numbers") from None
        if vals.size != 12:
            raise InputError(path, f"{key} has {vals.size} numbers, expected 12 (3x4 row-major)")
        if not np.all(np.isfinite(vals)):
            bad = rest.split()[int(np.argmin(np.isfinite(vals)))]
            raise InputError(path, f"line {n}: {key} has a non-finite value ({bad!r})")
        out[key] = vals.reshape(3, 4)
    return out


class SemanticKittiReader:
    """Scans of a SemanticKITTI dataset root (the folder holding sequences/)."""

    name = "semantickitti"
    label_dir = "labels"

    def __init__(self, root, version: str | None = None, split: str = "all", cameras: bool = True,
                 scans: list[ScanInfo] | None = None):
        self.root = Path(root)
        if version is not None:  # a --version given for KITTI would be ignored: refused instead
            raise InputError(None, f"SemanticKITTI has no versions (--version is for nuScenes), got {version!r}")
        self.version = None
        self.cameras = cameras  # False: LiDAR only (no image_2 needed; every scan has views=())
        if split not in SPLITS:
            raise InputError(None, f"unknown split {split!r} for {self.name} (expected one of {', '.join(SPLITS)})")
        self.split = split
        if not self.root.is_dir():
            raise InputError(self.root, f"{self.name} dataset root missing")
        seq_root = self.root / "sequences"
        if not seq_root.is_dir():
            if not any(self.root.iterdir()):
                raise InputError(self.root, f"{self.name} dataset root is empty")
            raise InputError(self.root, "no sequences/ folder (expected sequences/SS/velodyne/*.bin)")
        self._calib: dict[str, dict[str, np.ndarray]] = {}
        if scans is not None:
            self.scans: list[ScanInfo] = list(scans)
            return
        present = sorted(p.name for p in seq_root.iterdir() if p.is_dir() and re.fullmatch(r"\d\d", p.name))
        if not present:
            raise InputError(seq_root, "no sequence folders (expected two-digit names: 00, 01, ...)")
        wanted = [s for s in present if split == "all" or sequence_split(s) == split]
        self.scans = []
        for seq in wanted:
            self.scans.extend(self._sequence(seq))

    # --- index -------------------------------------------------------------------------------
    def _label_dir(self, seq: str) -> str:
        return self.label_dir

    def _sequence(self, seq: str) -> list[ScanInfo]:
        d = self.root / "sequences" / seq
        rel = f"sequences/{seq}"
        velo = d / "velodyne"
        if not velo.is_dir():
            raise InputError(velo, "velodyne/ folder missing")
        names = sorted(f[:-4] for f in os.listdir(velo) if f.endswith(".bin"))
        if not names:
            raise InputError(velo, "no .bin scans")
        expected = [f"{i:06d}" for i in range(len(names))]
        if names != expected:
            bad = next(n for n, e in zip(names, expected) if n != e)
            raise InputError(velo, f"scans must be numbered 000000..{len(names) - 1:06d} without gaps (found {bad}.bin)")

        calib = self._read_sequence_calib(d / "calib.txt")
        self._calib[seq] = calib
        times_us = self._read_times(d / "times.txt", len(names))
        if (d / "poses.txt").exists():
            self._read_lines(d / "poses.txt", len(names), 12, "pose")

        if self.cameras:
            img_dir = d / CAMERA
            images = set(os.listdir(img_dir)) if img_dir.is_dir() else set()
            for n in names:
                if f"{n}.png" not in images:
                    hint = (f"; {seq} is a test sequence, which --split train or val does not read"
                            if sequence_split(seq) == "test" and self.split == "all" else "")
                    raise InputError(img_dir / f"{n}.png", f"image missing (every scan needs its {CAMERA} image{hint})")
            hw = png_size(img_dir / f"{names[0]}.png")
            P2, Tr = calib["P2"], calib["Tr"]
            K = P2[:, :3].copy()
            t2 = np.linalg.solve(K, P2[:, 3])
            T_lidar_cam = invert_T(make_T(Tr[:, :3], Tr[:, 3])) @ make_T(np.eye(3), -t2)

        split = sequence_split(seq)
        ldir = self._label_dir(seq)
        labels = set(os.listdir(d / ldir)) if ldir and (d / ldir).is_dir() else set()
        out = []
        for n, t_us in zip(names, times_us.tolist()):
            views = (View(camera=CAMERA, image=f"{rel}/{CAMERA}/{n}.png", hw=hw, K=K, T_lidar_cam=T_lidar_cam,
                          T_lidar_cam_lidar_time=T_lidar_cam, t_cam_us=t_us, t_lidar_us=t_us),) if self.cameras else ()
            label = f"{rel}/{ldir}/{n}.label" if f"{n}.label" in labels else None
            out.append(ScanInfo(id=f"{seq}/{n}", lidar=f"{rel}/velodyne/{n}.bin", label=label, split=split,
                                timestamp_us=t_us, views=views, token=""))
        return out

    @staticmethod
    def _read_sequence_calib(path: Path) -> dict[str, np.ndarray]:
        calib = read_calib(path)
        for key in ("P2", "Tr"):
            if key not in calib:
                raise InputError(path, f"no {key} line (calib.txt needs P2 and Tr)")
        P2, Tr = calib["P2"], calib["Tr"]
        if P2[0, 0] == 0 or P2[1, 1] == 0 or P2[2, 2] == 0 or abs(np.linalg.det(P2[:, :3])) < 1e-12:
            raise InputError(path, f"P2 is not a camera matrix (fx={P2[0, 0]:g}, fy={P2[1, 1]:g}, P2[2,2]={P2[2, 2]:g})")
        with np.errstate(over="ignore", invalid="ignore"):  # a huge Tr: the message says inf, not a RuntimeWarning
            if not is_rotation(Tr[:, :3], tol=RIGID_TOL):  # as the store checks T_lidar_cam
                err = np.abs(Tr[:, :3] @ Tr[:, :3].T - np.eye(3)).max()
                det = np.linalg.det(Tr[:, :3])
                det_text = f"{det:.4f}" if abs(det) < 1e4 else f"{det:.3g}"  # not 300 digits for a Tr of 1e300
                raise InputError(path, f"Tr rotation is not orthonormal (max |R R^T - I| = {err:.2e}, det = {det_text})")
        return calib

    @staticmethod
    def _read_table(path: Path, n_scans: int, n_cols: int, what: str) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """(n_scans, n_cols) finite float64 values of a one-row-per-scan text file, their text, and the file's
        line number of each row (blank lines are skipped, so messages count the file's lines, not the rows)."""
        file_stat(path, "file missing")
        rows = [(n, ln.split()) for n, ln in enumerate(read_text(path).splitlines(), 1) if ln.strip()]
        if len(rows) != n_scans:
            raise InputError(path, f"{len(rows)} line(s) for {n_scans} scan(s) in velodyne/")
        line_of = [n for n, _ in rows]
        for n, r in rows:
            if len(r) != n_cols:
                raise InputError(path, f"line {n}: expected {n_cols} number(s), found {len(r)}")
        text = np.array([r for _, r in rows], dtype=str)
        try:
            arr = text.astype(np.float64)
        except ValueError:
            for n, r in rows:  # only to name the line (numpy parses text with float(): the same values)
                for v in r:
                    try:
                        float(v)
                    except ValueError:
                        raise InputError(path, f"line {n}: not a number ({v!r})") from None
            raise InputError(path, "not a table of numbers") from None
        bad = np.argwhere(~np.isfinite(arr))  # NaN / inf, or a value past float64 (1e400): nothing to place a scan by
        if bad.size:
            i, j = bad[0]
            raise InputError(path, f"line {line_of[i]}: {what} is not finite ({str(text[i, j])!r})")
        return arr, text, line_of

    @classmethod
    def _read_lines(cls, path: Path, n_scans: int, n_cols: int, what: str) -> np.ndarray:
        return cls._read_table(path, n_scans, n_cols, what)[0]

    @classmethod
    def _read_times(cls, path: Path, n_scans: int) -> np.ndarray:
        """times.txt (seconds, one per scan) -> (n_scans,) int64 microseconds. Only the range is checked: nothing
        relies on the times' sign or order (each is its scan's timestamp, and its camera's: the same)."""
        arr, text, line_of = cls._read_table(path, n_scans, 1, "time")
        us = arr[:, 0] * 1e6
        far = np.flatnonzero(np.abs(us) >= MAX_ABS_TIME_US)
        if far.size:
            i = far[0]
            raise InputError(path, f"line {line_of[i]}: time is out of range ({str(text[i, 0])!r} s; |t| must be "
                                   f"below {MAX_ABS_TIME_US / 1e6:.3g} s)")
        return np.rint(us).astype(np.int64)  # rint rounds half to even, as round() did

    # --- data --------------------------------------------------------------------------------
    def calib(self, sequence: str) -> dict[str, np.ndarray]:
        """The parsed calib.txt of a sequence: {"P0".."P3", "Tr": (3, 4)}."""
        if sequence not in self._calib:  # a reader given its scans has read no calib.txt yet
            self._calib[sequence] = self._read_sequence_calib(self.root / "sequences" / sequence / "calib.txt")
        return self._calib[sequence]

    def lidar_poses(self, sequence: str) -> np.ndarray:
        """(n, 4, 4) LiDAR-frame poses T_lidar0<-lidar_k = Tr^-1 · P_k · Tr from poses.txt."""
        d = self.root / "sequences" / sequence
        n = sum(1 for f in os.listdir(d / "velodyne") if f.endswith(".bin"))  # the sequence's, whatever scans were given
        P = self._read_lines(d / "poses.txt", n, 12, "pose").reshape(n, 3, 4)
        Tr = self.calib(sequence)["Tr"]
        Tr4 = make_T(Tr[:, :3], Tr[:, 3])
        P4 = np.tile(np.eye(4), (n, 1, 1))
        P4[:, :3] = P
        return invert_T(Tr4) @ P4 @ Tr4

    def _path(self, rel: str) -> Path:
        return self.root / rel

    def num_points(self, info: ScanInfo) -> int:
        path = self._path(info.lidar)
        size = file_stat(path, "point cloud missing").st_size
        if size % _POINT_BYTES:
            raise InputError(path, f"size {size} bytes is not a multiple of {_POINT_BYTES} (float32 x, y, z, remission)")
        if size == 0:
            raise InputError(path, "point cloud is empty (0 points)")
        return size // _POINT_BYTES

    def verify(self, info: ScanInfo) -> int:
        """Check the scan's LiDAR, label and image files without reading their data (image headers and end
        markers only, segprep.datasets.image_files); the point count."""
        n = self.num_points(info)
        if info.label is not None:
            self._check_label_size(self._path(info.label), n)
        for v in info.views:
            hw = png_size(self._path(v.image))
            if hw != v.hw:
                raise InputError(self._path(v.image), f"image is {hw[1]}x{hw[0]}, the sequence's first image is {v.hw[1]}x{v.hw[0]}")
        return n

    @staticmethod
    def _check_label_size(path: Path, n: int) -> None:
        size = file_stat(path, "label file missing").st_size
        if size != 4 * n:
            got = f"{size // 4} labels" if size % 4 == 0 else f"{size} bytes (not a multiple of 4)"
            raise InputError(path, f"{got} for {n} points")

    def load(self, info: ScanInfo) -> Scan:
        n = self.num_points(info)
        path = self._path(info.lidar)
        points = np.fromfile(path, dtype=np.float32).reshape(n, 4)
        bad = int(np.count_nonzero(~np.isfinite(points).all(axis=1)))
        if bad:
            raise InputError(path, f"{bad} point(s) with non-finite values (NaN/inf); refusing the scan")
        raw = labels = None
        if info.label is not None:
            lpath = self._path(info.label)
            self._check_label_size(lpath, n)
            raw = (np.fromfile(lpath, dtype=np.uint32) & 0xFFFF).astype(np.int64)
            labels = raw_to_train(self.name, raw)
        return Scan(info=info, points=points, raw_labels=raw, labels=labels)


class ScribbleKittiReader(SemanticKittiReader):
    """ScribbleKITTI: train sequences' labels from scribbles/, val from labels/ (test: none)."""

    name = "scribblekitti"

    def _label_dir(self, seq: str) -> str:
        if sequence_split(seq) == "train":
            d = self.root / "sequences" / seq / "scribbles"
            if not d.is_dir():
                raise InputError(d, "ScribbleKITTI train sequence without scribbles/ folder")
            return "scribbles"
        return "labels"
