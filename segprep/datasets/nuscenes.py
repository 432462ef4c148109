"""nuScenes (with nuScenes-lidarseg) reader. Parses the JSON tables itself; the devkit is not needed.

- Versions: v1.0-mini, v1.0-trainval (labelled through lidarseg.json when present) and v1.0-test
  (unlabelled). `version=None` picks the single `v1.0-*` table folder under the root.
- Splits (scene lists from nuscenes_splits.json, the devkit's `utils/splits.py`):
  v1.0-mini: all, mini_train, mini_val, train, val (the mini scenes are train/val scenes);
  v1.0-trainval: all, train, val; v1.0-test: all, test. Any other combination is an InputError.
- Scans are the LIDAR_TOP keyframes (one per sample), ordered by scene name, then timestamp.
  `ScanInfo.split` is the official split (train / val / test) of the scan's scene.
- Views: the sample's camera keyframes in the order of `CAMERAS` (absent cameras are skipped); none with
  `cameras=False`, which then reads no camera record. Sweeps and radars are never read: their records are
  dropped as the tables are parsed.
  `T_lidar_cam = inv(T_ego<-lidar) inv(T_global<-ego(t_lidar)) T_global<-ego(t_cam) T_ego<-cam` (what
  the devkit's `map_pointcloud_to_image` uses, inverted); `T_lidar_cam_lidar_time =
  inv(T_ego<-lidar) T_ego<-cam` (rig only, as if the camera fired at the LiDAR time).
- `load` returns points (N, 4) float32 x, y, z, intensity (the ring column is dropped), raw labels
  (int64 category index) and training labels (labels.raw_to_train).

Every problem with the input raises `segprep.errors.InputError(path, problem)`: a missing or empty
root, no or several table folders, a missing / non-UTF-8 / unparsable / malformed table (the file is named),
a timestamp that is not an integer (a fraction, NaN, Infinity) or not below 2^62 µs, an image height / width
outside 1..65535, a camera_intrinsic with a non-positive focal length, a non-unit rotation quaternion, a .pcd.bin whose
size is not a multiple of 20 bytes, a lidarseg file whose length differs from the point count, a
missing data file or table (or a directory in its place: segprep.errors.file_stat), a camera image that is
not a JPEG, is cut short or has another size than its sample_data (`verify`), and points with non-finite
coordinates or intensity: such scans are refused (not repaired), the message says how many points are non-finite.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

import numpy as np

from segprep.datasets.image_files import jpeg_size
from segprep.datasets.records import MAX_ABS_TIME_US, Scan, ScanInfo, View
from segprep.errors import InputError, file_stat, read_text
from segprep.geometry import invert_T, pose_T
from segprep.labels import NUSCENES_CATEGORIES, raw_to_train

VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
SPLITS_OF_VERSION = {
    "v1.0-mini": ("all", "mini_train", "mini_val", "train", "val"),
    "v1.0-trainval": ("all", "train", "val"),
    "v1.0-test": ("all", "test"),
}
LIDAR = "LIDAR_TOP"
CAMERAS = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")
POINT_BYTES = 5 * 4  # float32 x, y, z, intensity, ring
QUAT_TOL = 1e-3
_DROPPED = object()  # a record NuScenesReader._table discards as it parses
MAX_IMAGE_SIDE = 65535  # a JPEG frame header holds 16-bit sizes


@lru_cache(maxsize=1)
def official_splits() -> dict[str, list[str]]:
    """Scene names of each official split: train, val, test, mini_train, mini_val."""
    with open(Path(__file__).with_name("nuscenes_splits.json"), encoding="utf-8") as f:
        return json.load(f)


def _official_split_of() -> dict[str, str]:
    splits = official_splits()
    return {name: s for s in ("train", "val", "test") for name in splits[s]}


class NuScenesReader:
    """Scans of a nuScenes dataset at `root` (the devkit's dataroot)."""

    name = "nuscenes"

    def __init__(self, root, version: str | None = None, split: str = "all", cameras: bool = True,
                 scans: list[ScanInfo] | None = None):
        self.root = Path(root)
        self.cameras = cameras  # False: LiDAR only (every scan has views=(); the camera records are not read)
        if not self.root.is_dir():
            raise InputError(self.root, "nuScenes dataset root does not exist or is not a directory")
        if not any(self.root.iterdir()):
            raise InputError(self.root, "nuScenes dataset root is empty")
        self.version = self._pick_version(version)
        self.table_root = self.root / self.version
        allowed = SPLITS_OF_VERSION[self.version]
        if split not in allowed:
            raise InputError(None, f"split {split!r} does not belong to {self.version} (choose one of {', '.join(allowed)})")
        self.split = split
        if scans is None:
            self.scans: list[ScanInfo] = self._index()
            return
        self.scans = list(scans)  # e.g. a store's: their label files hold indices of this root's category table
        if any(s.label is not None for s in self.scans):
            self._check_categories(self._table("category"), self.table_root / "category.json")

    # --- tables ------------------------------------------------------------------------------------

    def _pick_version(self, version: str | None) -> str:
        # the versions' names only: extracted archives (v1.0-trainval01_blobs/, ...) are not table folders
        present = sorted(p.name for p in self.root.glob("v1.0-*") if p.is_dir() and p.name in VERSIONS)
        if version is None:
            if not present:
                raise InputError(self.root, "no v1.0-* table folder (expected v1.0-mini, v1.0-trainval or v1.0-test)")
            if len(present) > 1:
                raise InputError(self.root, f"several table folders ({', '.join(present)}): pass --version")
            version = present[0]
        if version not in VERSIONS:
            raise InputError(self.root / version, f"unknown nuScenes version {version!r} (expected one of {', '.join(VERSIONS)})")
        if version not in present:
            raise InputError(self.root / version, "table folder of this version does not exist")
        return version

    def _table(self, name: str, required: bool = True,
               drop: Callable[[dict], bool] | None = None) -> list[dict] | None:
        """The records of table `name`; those `drop` is true of are discarded as they are parsed (trainval's
        sample_data and ego_pose hold 2.6 M records each, most of them of sweeps segprep never reads)."""
        path = self.table_root / f"{name}.json"
        if not required and not path.exists():  # a directory named lidarseg.json is refused, not taken for absent
            return None
        file_stat(path, f"missing nuScenes table {name}.json")
        text = read_text(path, f"nuScenes table {name}.json")
        # object_hook sees every JSON object: only records (those with a token) are dropped, so that a malformed
        # table is still refused below
        hook = None if drop is None else lambda r: _DROPPED if "token" in r and drop(r) else r
        try:
            rows = json.loads(text, object_hook=hook)
        except json.JSONDecodeError as e:
            raise InputError(path, f"not valid JSON ({e})") from None
        del text  # the tables of v1.0-trainval run to hundreds of MB
        if drop is not None and isinstance(rows, list):
            rows = [r for r in rows if r is not _DROPPED]
        if not isinstance(rows, list) or not all(isinstance(r, dict) and "token" in r for r in rows):
            raise InputError(path, "not a nuScenes table (expected a JSON list of records, each with a token)")
        return rows

    def _index(self) -> list[ScanInfo]:
        paths = {n: self.table_root / f"{n}.json" for n in
                 ("scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose", "lidarseg", "category")}
        scenes = self._table("scene")
        samples = self._table("sample")
        calibrated = self._table("calibrated_sensor")
        sensors = self._table("sensor")
        _require(sensors, ("channel",), paths["sensor"])
        _require(calibrated, ("sensor_token",), paths["calibrated_sensor"])
        channel_of_sensor = {r["token"]: r["channel"] for r in sensors}
        cs_by_token = {r["token"]: r for r in calibrated}
        channels = {LIDAR, *CAMERAS} if self.cameras else {LIDAR}
        unread = {t for t, cs in cs_by_token.items()
                  if cs["sensor_token"] in channel_of_sensor and channel_of_sensor[cs["sensor_token"]] not in channels}
        # sweeps and the channels not read are dropped as they are parsed; what is kept is checked below
        sample_data = self._table("sample_data", drop=lambda r: ("is_key_frame" in r and not r["is_key_frame"]) or
                                  r.get("calibrated_sensor_token") in unread)
        lidarseg = self._table("lidarseg", required=False)
        if lidarseg is not None:
            self._check_categories(self._table("category"), paths["category"])

        _require(scenes, ("name",), paths["scene"])
        _require(samples, ("scene_token", "timestamp"), paths["sample"])
        _require(sample_data, ("sample_token", "ego_pose_token", "calibrated_sensor_token", "filename",
                               "is_key_frame", "timestamp"), paths["sample_data"])
        if lidarseg is not None:
            _require(lidarseg, ("sample_data_token", "filename"), paths["lidarseg"])

        scene_by_token = {r["token"]: r for r in scenes}
        sample_list = [(r["token"], r["scene_token"], _timestamp(r, paths["sample"], "sample")) for r in samples]
        # keyframe sample_data of each sample, by channel
        data_of: dict[str, dict[str, dict]] = {}
        for r in sample_data:  # keyframes only: the sweeps were dropped as they were parsed
            cs = cs_by_token.get(r["calibrated_sensor_token"])
            if cs is None:
                raise InputError(paths["sample_data"], f"sample_data {r['token']} points to an unknown calibrated_sensor")
            channel = channel_of_sensor.get(cs["sensor_token"])
            if channel is None:
                raise InputError(paths["calibrated_sensor"], f"calibrated_sensor {cs['token']} points to an unknown sensor")
            if channel in channels:
                _timestamp(r, paths["sample_data"], "sample_data")  # checked here: int() below cannot fail
                data_of.setdefault(r["sample_token"], {})[channel] = r
        del sample_data
        posed = {r["ego_pose_token"] for chans in data_of.values() for r in chans.values()}
        ego_poses = self._table("ego_pose", drop=lambda r: r.get("token") not in posed)
        _require(ego_poses, ("translation", "rotation"), paths["ego_pose"])
        pose_by_token = {r["token"]: r for r in ego_poses}
        label_of = {} if lidarseg is None else {r["sample_data_token"]: r["filename"] for r in lidarseg}

        # scene selection
        official = _official_split_of()
        wanted = None if self.split == "all" else set(official_splits()[self.split])
        scene_split: dict[str, str] = {}
        for tok, sc in scene_by_token.items():
            name = sc["name"]
            if wanted is not None and name not in wanted:
                continue
            if self.version == "v1.0-test":
                scene_split[tok] = "test"
            elif name in official:
                scene_split[tok] = official[name]
            else:
                raise InputError(paths["scene"], f"scene {name!r} is in none of the official nuScenes splits")

        picked = [s for s in sample_list if s[1] in scene_split]
        picked.sort(key=lambda s: (scene_by_token[s[1]]["name"], s[2]))

        # a rig's calibration serves all its scene's views (trainval: ~10k calibrated_sensor records, 238k views)
        @lru_cache(maxsize=None)
        def sensor_T(token: str) -> np.ndarray:
            return self._sensor_T(cs_by_token[token], paths["calibrated_sensor"])

        @lru_cache(maxsize=None)
        def intrinsic(token: str) -> np.ndarray:
            return self._intrinsic(cs_by_token[token], paths["calibrated_sensor"])

        scans = []
        for sample_token, scene_token, _ in picked:
            chans = data_of.get(sample_token, {})
            lidar = chans.get(LIDAR)
            if lidar is None:
                raise InputError(paths["sample_data"], f"sample {sample_token} has no LIDAR_TOP keyframe")
            T_ego_lidar = sensor_T(lidar["calibrated_sensor_token"])
            T_g_ego_l = self._pose_T(pose_by_token, lidar, paths)
            T_lidar_global = invert_T(T_ego_lidar) @ invert_T(T_g_ego_l)
            T_lidar_ego = invert_T(T_ego_lidar)
            views = []
            for cam in CAMERAS if self.cameras else ():
                sd = chans.get(cam)
                if sd is None:
                    continue
                K, T_ego_cam = intrinsic(sd["calibrated_sensor_token"]), sensor_T(sd["calibrated_sensor_token"])
                T_g_ego_c = self._pose_T(pose_by_token, sd, paths)
                hw = (_integer(sd.get("height")), _integer(sd.get("width")))
                if None in hw:
                    raise InputError(paths["sample_data"], f"sample_data {sd['token']} lacks a valid height / width "
                                                           f"({sd.get('height')!r}, {sd.get('width')!r})")
                if not (0 < hw[0] <= MAX_IMAGE_SIDE and 0 < hw[1] <= MAX_IMAGE_SIDE):
                    raise InputError(paths["sample_data"], f"sample_data {sd['token']} has image size "
                                                           f"{sd['width']!r}x{sd['height']!r} (each side must be 1..{MAX_IMAGE_SIDE})")
                views.append(View(
                    camera=cam, image=sd["filename"], hw=hw, K=K,
                    T_lidar_cam=T_lidar_global @ T_g_ego_c @ T_ego_cam,
                    T_lidar_cam_lidar_time=T_lidar_ego @ T_ego_cam,
                    t_cam_us=int(sd["timestamp"]), t_lidar_us=int(lidar["timestamp"])))
            scans.append(ScanInfo(
                id=lidar["token"], lidar=lidar["filename"], label=label_of.get(lidar["token"]),
                split=scene_split[scene_token], timestamp_us=int(lidar["timestamp"]), views=tuple(views),
                token=sample_token))
        return scans

    @staticmethod
    def _check_categories(categories: list[dict], path: Path) -> None:
        """lidarseg labels are category indices: the table must use the standard index order."""
        for r in categories:
            if "index" not in r or "name" not in r:
                raise InputError(path, "category records lack 'index' / 'name' (use the category.json of nuScenes-lidarseg)")
            i, name = r["index"], r["name"]
            if not isinstance(i, int) or not 0 <= i < len(NUSCENES_CATEGORIES) or NUSCENES_CATEGORIES[i] != name:
                raise InputError(path, f"category {name!r} has index {i!r}, not the nuScenes-lidarseg index")

    @staticmethod
    def _quat(rec: dict, path: Path, what: str) -> list[float]:
        q = rec.get("rotation")
        try:
            q = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError):
            q = np.zeros(0)
        if q.shape != (4,) or not np.all(np.isfinite(q)):
            raise InputError(path, f"{what} {rec.get('token')}: rotation is not a quaternion (w, x, y, z)")
        if abs(np.linalg.norm(q) - 1.0) > QUAT_TOL:
            raise InputError(path, f"{what} {rec.get('token')}: rotation is not a unit quaternion (norm {np.linalg.norm(q):.6g})")
        return q

    def _sensor_T(self, cs: dict, path: Path) -> np.ndarray:
        q = self._quat(cs, path, "calibrated_sensor")
        t = self._translation(cs, path, "calibrated_sensor")
        return pose_T(t, q)

    def _pose_T(self, poses: dict, sd: dict, paths: dict) -> np.ndarray:
        ep = poses.get(sd["ego_pose_token"])
        if ep is None:
            raise InputError(paths["sample_data"], f"sample_data {sd['token']} points to an unknown ego_pose")
        return pose_T(self._translation(ep, paths["ego_pose"], "ego_pose"), self._quat(ep, paths["ego_pose"], "ego_pose"))

    @staticmethod
    def _translation(rec: dict, path: Path, what: str) -> np.ndarray:
        try:
            t = np.asarray(rec.get("translation"), dtype=np.float64)
        except (TypeError, ValueError):
            t = np.zeros(0)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise InputError(path, f"{what} {rec.get('token')}: translation is not 3 finite numbers")
        return t

    @staticmethod
    def _intrinsic(cs: dict, path: Path) -> np.ndarray:
        try:
            K = np.asarray(cs.get("camera_intrinsic"), dtype=np.float64)
        except (TypeError, ValueError):
            K = np.zeros(0)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise InputError(path, f"calibrated_sensor {cs.get('token')}: camera_intrinsic is not a 3x3 matrix")
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise InputError(path, f"calibrated_sensor {cs.get('token')}: camera_intrinsic has focal length "
                                   f"fx={K[0, 0]:g}, fy={K[1, 1]:g} (must be > 0)")
        return K

    # --- data files --------------------------------------------------------------------------------

    def num_points(self, info: ScanInfo) -> int:
        """Point count of the scan, from the .pcd.bin file size (checked to be a multiple of 20 bytes)."""
        path = self.root / info.lidar
        size = file_stat(path, "LiDAR file is missing").st_size
        if size % POINT_BYTES:
            raise InputError(path, f"size {size} bytes is not a multiple of {POINT_BYTES} (float32 x 5 per point)")
        if size == 0:
            raise InputError(path, "LiDAR file is empty (0 points)")
        return size // POINT_BYTES

    def verify(self, info: ScanInfo) -> int:
        """Check the scan's LiDAR, label and image files without reading their data (image headers and end
        markers only, segprep.datasets.image_files); return the point count."""
        n = self.num_points(info)
        if info.label is not None:
            path = self.root / info.label
            size = file_stat(path, "lidarseg label file is missing").st_size
            if size != n:
                raise InputError(path, f"has {size} labels but {info.lidar} has {n} points")
        for v in info.views if self.cameras else ():
            path = self.root / v.image
            file_stat(path, f"{v.camera} image is missing")
            hw = jpeg_size(path)
            if hw != v.hw:
                raise InputError(path, f"image is {hw[1]}x{hw[0]}, sample_data says {v.hw[1]}x{v.hw[0]}")
        return n

    def load(self, info: ScanInfo) -> Scan:
        """Read the scan's points and labels (LiDAR only: its images are not needed); refuses non-finite points."""
        n = self.verify(dataclasses.replace(info, views=()))
        path = self.root / info.lidar
        data = np.fromfile(path, dtype=np.float32)
        if data.size != n * 5:  # changed since verify
            raise InputError(path, f"size is not {n} points")
        data = data.reshape(n, 5)
        points = np.ascontiguousarray(data[:, :4])
        bad = ~np.isfinite(points).all(axis=1)
        if bad.any():
            raise InputError(path, f"{int(bad.sum())} of {n} points have non-finite coordinates or intensity")
        raw = labels = None
        if info.label is not None:
            raw = np.fromfile(self.root / info.label, dtype=np.uint8).astype(np.int64)
            if raw.size != n:
                raise InputError(self.root / info.label, f"has {raw.size} labels but {info.lidar} has {n} points")
            if n and raw.max() >= len(NUSCENES_CATEGORIES):  # not a category: a damaged file, not "ignore"
                raise InputError(self.root / info.label, f"holds label {raw.max()}, not a nuScenes-lidarseg category "
                                                         f"index (0-{len(NUSCENES_CATEGORIES) - 1})")
            labels = raw_to_train("nuscenes", raw)
        return Scan(info=info, points=points, raw_labels=raw, labels=labels)


def _integer(v) -> int | None:
    """A JSON number or numeric string as an int; None for anything else: a fraction (no silent truncation),
    NaN / Infinity (JSON literals Python's json accepts, or 1e400), a bool, a list ..."""
    if isinstance(v, bool):
        return None
    try:
        i = int(v)
    except (TypeError, ValueError, OverflowError):
        return None
    return None if isinstance(v, float) and i != v else i


def _timestamp(rec: dict, path: Path, what: str) -> int:
    """The record's timestamp (microseconds): an integer within records.MAX_ABS_TIME_US."""
    t = _integer(rec["timestamp"])
    if t is None:
        raise InputError(path, f"{what} {rec['token']}: timestamp {rec['timestamp']!r} is not an integer (microseconds)")
    if abs(t) >= MAX_ABS_TIME_US:
        raise InputError(path, f"{what} {rec['token']}: timestamp {rec['timestamp']!r} is out of range "
                               f"(|t| must be below 2^62 microseconds)")
    return t


def _require(rows: list[dict], fields: tuple[str, ...], path: Path) -> None:
    """Every record of the table has `fields` (so later look-ups cannot fail)."""
    for r in rows:
        for f in fields:
            if f not in r:
                raise InputError(path, f"record {r['token']} lacks the field {f!r}")
