"""Write a synthetic nuScenes v1.0-mini dataset (with nuScenes-lidarseg) from the synthetic world.

The layout, tables and file formats are the real ones (nuscenes-devkit `docs/schema_nuscenes.md`), so
the official devkit loads the result and `NuScenesExplorer.map_pointcloud_to_image` runs on it:

    out/v1.0-mini/{attribute,calibrated_sensor,category,ego_pose,instance,log,map,sample,
                   sample_annotation,sample_data,scene,sensor,visibility,lidarseg}.json
    out/samples/LIDAR_TOP/<log>__LIDAR_TOP__<us>.pcd.bin   float32 x 5: x, y, z, intensity 0-255, ring
    out/samples/CAM_*/<log>__CAM_*__<us>.jpg               JPEG (quality 90), BGR on disk as cv2 writes it
    out/lidarseg/v1.0-mini/<lidar sample_data token>_lidarseg.bin   uint8 raw category index per point
    out/maps/<map token>.png                                 placeholder semantic-prior mask
    out/sweeps/                                              empty (keyframes only)
    out/segprep_gt/samples/CAM_*/<name>.{semantic,instance,depth}.png   ground truth (synth.groundtruth)

Rig: the real n015 calibration (LIDAR_TOP at [0.986, 0, 1.840], yaw -90 deg; the six cameras with their
real translations, rotations and intrinsics). Timing: keyframes at 2 Hz, scan k of a scene at
t = k * 0.5 s after the scene start. The LiDAR sweeps clockwise (seen from above) in 50 ms and ends
its sweep at azimuth `SWEEP_END_YAW_DEG` at the keyframe timestamp; a camera is triggered when the
sweep passes the centre of its field of view, so it lies 2.7 ms (CAM_BACK_RIGHT) ... 43.0 ms
(CAM_BACK) before the LiDAR keyframe. Every camera is rendered at ego_pose(t_cam) @ T_ego_cam and its
sample_data has its own ego_pose row. The world's frame is the global frame.

Everything is derived from the arguments: same arguments -> byte-identical files.
"""

from __future__ import annotations

import json
import math
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np

from segprep.errors import InputError
from segprep.geometry import pose_T, rot_to_quat, rot_z
from segprep.labels import NUSCENES_CATEGORIES, SYNTH_MATERIALS, synth_to_raw
from segprep.synth.groundtruth import write_image_gt
from segprep.synth.tokens import token

VERSION = "v1.0-mini"
KEYFRAME_INTERVAL_US = 500_000  # 2 Hz
LIDAR_PERIOD_US = 50_000  # 20 Hz
SWEEP_END_YAW_DEG = -130.0  # the sweep ends between CAM_BACK_RIGHT and CAM_BACK
LIDAR_ELEVATIONS_DEG = np.linspace(-30.0, 10.0, 32)
LIDAR_N_AZIMUTH = 1090
LIDAR_MAX_RANGE = 70.0
ANNOTATION_RADIUS = 50.0  # boxes within this distance (xy) of the ego at the keyframe
JPEG_QUALITY = 90
IMAGE_W, IMAGE_H = 1600, 900
SPEED_MPS = 10.0

LIDAR = "LIDAR_TOP"
CAMERAS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT"]

# The real n015 (singapore) calibration: translation (m), rotation (w, x, y, z) sensor -> ego,
# and for cameras the 1600x900 intrinsics (fx, fy, cx, cy).
RIG = {
    "LIDAR_TOP": ([0.985793, 0.0, 1.84019],
                  [0.706749235646644, -0.015300993788500868, 0.01739745181256607, -0.7070846669051719], None),
    "CAM_FRONT": ([1.70079118954, 0.0159456324149, 1.51095763913],
                  [0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755],
                  (1266.417203046554, 1266.417203046554, 816.2670197447984, 491.50706579294757)),
    "CAM_FRONT_RIGHT": ([1.5508477543, -0.493404796419, 1.49574800619],
                        [0.2060347966337182, -0.2026940577919598, 0.6824507824531167, -0.6713610884174485],
                        (1260.8474446004698, 1260.8474446004698, 807.968244525554, 495.3344268742088)),
    "CAM_BACK_RIGHT": ([1.0148780988, -0.480568219723, 1.56239545128],
                       [0.12280980120078765, -0.132400842670559, -0.7004305821388234, 0.690496031265798],
                       (1259.5137405846733, 1259.5137405846733, 807.2529053838625, 501.19579884916527)),
    "CAM_BACK": ([0.0283260309358, 0.00345136761476, 1.57910346144],
                 [0.5037872666382278, -0.49740249788611096, -0.4941850223835201, 0.5045496097725578],
                 (809.2209905677063, 809.2209905677063, 829.2196003259838, 481.77842384512485)),
    "CAM_BACK_LEFT": ([1.03569100218, 0.484795032713, 1.59097014818],
                      [0.6924185592174665, -0.7031619420114925, -0.11648342771943819, 0.11203317912370753],
                      (1256.7414812095406, 1256.7414812095406, 792.1125740759628, 492.7757465151356)),
    "CAM_FRONT_LEFT": ([1.52387798135, 0.494631336551, 1.50932822144],
                       [0.6757265034669446, -0.6736266522251881, 0.21214015046209478, -0.21122827103904068],
                       (1272.5979470598488, 1272.5979470598488, 826.6154927353808, 479.75165386361925)),
}

# Real v1.0-mini scene names, in the order sequences use them: mini_train's scene-0061 and
# mini_val's scene-0103 first (so a 2-sequence dataset has one train and one val scene), then
# the other mini_val scene, then the rest of mini_train. Log names are in the real style.
SCENES = [
    ("scene-0061", "n015-2018-07-24-11-22-45+0800", "singapore-onenorth"),
    ("scene-0103", "n008-2018-08-01-15-16-36-0400", "boston-seaport"),
    ("scene-0553", "n008-2018-08-28-16-43-51-0400", "boston-seaport"),
    ("scene-0916", "n015-2018-10-08-15-36-50+0800", "singapore-queenstown"),
    ("scene-0655", "n015-2018-10-02-10-50-40+0800", "singapore-queenstown"),
    ("scene-0757", "n008-2018-08-30-15-16-55-0400", "boston-seaport"),
    ("scene-0796", "n015-2018-10-02-10-56-37+0800", "singapore-queenstown"),
    ("scene-1077", "n015-2018-11-21-19-38-26+0800", "singapore-hollandvillage"),
    ("scene-1094", "n015-2018-11-21-19-38-26+0800", "singapore-hollandvillage"),
    ("scene-1100", "n015-2018-11-21-19-38-26+0800", "singapore-hollandvillage"),
]
MAX_SEQUENCES = len(SCENES)

CATEGORY_DESCRIPTIONS = [
    ("Any lidar return that does not correspond to a physical object, such as dust, vapor, noise, fog, "
    "raindrops, smoke and reflections."),
    "All animals, e.g. cats, rats, dogs, deer, birds.",
    "Adult subcategory.",
    "Child subcategory.",
    "Construction worker",
    ("A small electric or self-propelled vehicle, e.g. skateboard, segway, or scooters, on which the person "
    "typically travels in a upright position. Driver and (if applicable) rider should be included in the "
    "bounding box along with the vehicle."),
    "Police officer.",
    "Strollers. If a person is in the stroller, include in the annotation.",
    "Wheelchairs. If a person is in the wheelchair, include in the annotation.",
    ("Temporary road barrier placed in the scene in order to redirect traffic. Commonly used at construction "
    "sites. This includes concrete barrier, metal barrier and water barrier. No fences."),
    ("Movable object that is left on the driveable surface that is too large to be driven over safely, "
    "e.g tree branch, full trash bag etc."),
    ("Objects that a pedestrian may push or pull. For example dolleys, wheel barrows, garbage-bins, or "
    "shopping carts."),
    "All types of traffic cone.",
    ("Area or device intended to park or secure the bicycles in a row. It includes all the bikes parked in "
    "it and any empty slots that are intended for parking bikes."),
    ("Human or electric powered 2-wheeled vehicle designed to travel at lower speeds either on road "
    "surface, sidewalks or bike paths."),
    "Bendy bus subcategory. Annotate each section of the bendy bus individually.",
    "Rigid bus subcategory.",
    ("Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, wagons, vans, mini-vans, SUVs "
    "and jeeps. If the vehicle is designed to carry more than 10 people use vehicle.bus. If it is "
    "primarily designed to haul cargo use vehicle.truck."),
    ("Vehicles primarily designed for construction. Typically very slow moving or stationary. Cranes and "
    "extremities of construction vehicles are only included in annotations if they interfere with "
    "traffic. Trucks used to haul rocks or building materials are considered vehicle.truck rather than "
    "construction vehicles."),
    "All types of ambulances.",
    "All types of police vehicles including police bicycles and motorcycles.",
    ("Gasoline or electric powered 2-wheeled vehicle designed to move rapidly (at the speed of standard "
    "cars) on the road surface. This category includes all motorcycles, vespas and scooters."),
    "Any vehicle trailer, both for trucks, cars and bikes.",
    ("Vehicles primarily designed to haul cargo including pick-ups, lorrys, trucks and semi-tractors. "
    "Trailers hauled after a semi-tractor should be labeled as vehicle.trailer"),
    "All paved or unpaved surfaces that a car can drive on with no concern of traffic rules.",
    ("All other forms of horizontal ground-level structures that do not belong to any of driveable_surface, "
    "curb, sidewalk and terrain. Includes elevated parts of traffic islands, delimiters, rail tracks, "
    "stairs with at most 3 steps and larger bodies of water (lakes, rivers)."),
    ("Sidewalk, pedestrian walkways, bike paths, etc. Part of the ground designated for pedestrians or "
    "cyclists. Sidewalks do **not** have to be next to a road."),
    ("Natural horizontal surfaces such as ground level horizontal vegetation (< 20 cm tall), grass, rolling "
    "hills, soil, sand and gravel."),
    ("Includes man-made structures but not limited to: buildings, walls, guard rails, fences, poles, "
    "drainages, hydrants, flags, banners, street signs, electric circuit boxes, traffic lights, parking "
    "meters and stairs with more than 3 steps."),
    ("Points in the background that are not distinguishable, or objects that do not match any of the above "
    "labels."),
    ("Any vegetation in the frame that is higher than the ground, including bushes, plants, potted plants, "
    "trees, etc. Only tall grass (> 20cm) is part of this, ground level grass is part of `terrain`."),
    ("The vehicle on which the cameras, radar and lidar are mounted, that is sometimes visible at the "
    "bottom of the image."),
]

ATTRIBUTES = [
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move."),
    ("vehicle.parked", "Vehicle is stationary (usually for longer duration) with no immediate intent to move."),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
]

VISIBILITY = [
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
]

# raw category index (first dotted part) -> attribute of a static world's object
_ATTRIBUTE_OF = {"vehicle": "vehicle.parked", "human": "pedestrian.standing"}
_CYCLES = {"vehicle.bicycle", "vehicle.motorcycle"}


# --- the plan: what the writer uses, exposed so tests can recompute it ------------------------------

def camera_offset_us(channel: str) -> int:
    """How long before the LiDAR keyframe timestamp the camera `channel` fires (microseconds)."""
    R = pose_T(RIG[channel][0], RIG[channel][1])[:3, :3]
    yaw = math.degrees(math.atan2(R[1, 2], R[0, 2]))  # optical axis (camera z) in the ego frame
    swept = (yaw - SWEEP_END_YAW_DEG) % 360.0  # clockwise sweep passed this yaw `swept` degrees ago
    return int(round(LIDAR_PERIOD_US * swept / 360.0))


def sensor_T(channel: str) -> np.ndarray:
    """(4, 4) T_ego_sensor of the rig."""
    return pose_T(RIG[channel][0], RIG[channel][1])


def image_size(image_scale: float) -> tuple[int, int]:
    """(W, H) of the written images."""
    return int(round(IMAGE_W * image_scale)), int(round(IMAGE_H * image_scale))


def camera_K(channel: str, image_scale: float = 1.0) -> np.ndarray:
    """(3, 3) intrinsics of `channel` for the written image size (scaled by the actual size ratio)."""
    fx, fy, cx, cy = RIG[channel][2]
    W, H = image_size(image_scale)
    sx, sy = W / IMAGE_W, H / IMAGE_H
    return np.array([[fx * sx, 0.0, cx * sx], [0.0, fy * sy, cy * sy], [0.0, 0.0, 1.0]])


def world_seed(seed: int, sequence: int) -> int:
    return int(token("nuscenes-world", seed, sequence)[:8], 16)


def scene_duration_s(scans: int) -> float:
    return max(scans - 1, 0) * KEYFRAME_INTERVAL_US / 1e6 + 0.5


def make_world(seed: int, sequence: int, scans: int):
    """The World sequence `sequence` of `write_nuscenes(seed=seed, scans=scans)` is rendered from."""
    from segprep.synth.world import World

    return World(world_seed(seed, sequence), scene_duration_s(scans), speed_mps=SPEED_MPS)


def _log_epoch_s(logfile: str) -> int:
    """n015-2018-07-24-11-22-45+0800 -> Unix seconds of that local time."""
    stamp = logfile.split("-", 1)[1]
    return int(datetime.strptime(stamp, "%Y-%m-%d-%H-%M-%S%z").timestamp())


def scene_start_us(seed: int, sequence: int) -> int:
    """Timestamp (us) of t = 0 of sequence `sequence` (its first LiDAR keyframe)."""
    _, logfile, _ = SCENES[sequence]
    jitter = int(token("nuscenes-start", seed, sequence)[:8], 16) % 1_000_000
    return _log_epoch_s(logfile) * 1_000_000 + (300 + 30 * sequence) * 1_000_000 + jitter


def t_seconds(timestamp_us: int, start_us: int) -> float:
    """World time of a timestamp (the writer renders at exactly this time)."""
    return (timestamp_us - start_us) / 1e6


def ego_T(world, t_s: float) -> np.ndarray:
    """T_world_ego at t as stored in ego_pose.json (rotation through the stored quaternion)."""
    T = np.asarray(world.ego_pose(t_s), dtype=np.float64)
    return pose_T(T[:3, 3], rot_to_quat(T[:3, :3]))


# --- writing ---------------------------------------------------------------------------------------

def _f(values) -> list[float]:
    return [float(v) for v in np.asarray(values, dtype=np.float64).ravel()]


def _dump(path: Path, rows: list[dict]) -> None:
    # the real tables are json.dump(..., indent=0)
    path.write_text(json.dumps(rows, indent=0, ensure_ascii=False) + "\n", encoding="utf-8")


def _placeholder_map() -> np.ndarray:
    """Small semantic-prior mask (255 = driveable / sidewalk)."""
    m = np.zeros((200, 200), dtype=np.uint8)
    m[80:120, :] = 255
    m[:, 90:110] = 255
    return m


def write_nuscenes(out: Path, scans: int = 2, sequences: int = 1, seed: int = 0, image_scale: float = 1.0) -> None:
    """Write a synthetic nuScenes v1.0-mini dataset into the existing, empty directory `out`.

    `sequences` scenes (at most 10, named after real v1.0-mini scenes: scene-0061 (train),
    scene-0103 (val), scene-0553, scene-0916, then the rest of mini_train) of `scans` keyframes each.
    `image_scale` s writes round(1600 s) x round(900 s) images with intrinsics scaled to match.
    """
    out = Path(out)
    if not 1 <= sequences <= MAX_SEQUENCES:
        raise InputError(None, f"sequences must be in 1..{MAX_SEQUENCES} (the v1.0-mini scene names), got {sequences}")
    if scans < 1:
        raise InputError(None, f"scans must be >= 1, got {scans}")
    if not 0 < image_scale < math.inf:
        raise InputError(None, f"image_scale must be a finite number > 0, got {image_scale}")
    if seed < 0:  # as write_kitti, which cannot seed numpy with one
        raise InputError(None, f"seed must be >= 0, got {seed}")
    W, H = image_size(image_scale)
    if W < 1 or H < 1:
        raise InputError(None, f"image_scale {image_scale} gives an empty image")

    tables: dict[str, list[dict]] = {name: [] for name in (
        "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
        "sample_annotation", "sample_data", "scene", "sensor", "visibility", "lidarseg")}

    for d in ("v1.0-mini", f"lidarseg/{VERSION}", "maps", "sweeps", f"samples/{LIDAR}",
              *(f"samples/{c}" for c in CAMERAS)):
        (out / d).mkdir(parents=True, exist_ok=True)

    # static tables
    cat_tokens = [token("category", name) for name in NUSCENES_CATEGORIES]
    tables["category"] = [
        {"token": cat_tokens[i], "name": name, "description": CATEGORY_DESCRIPTIONS[i], "index": i}
        for i, name in enumerate(NUSCENES_CATEGORIES)]
    attr_tokens = {name: token("attribute", name) for name, _ in ATTRIBUTES}
    tables["attribute"] = [{"token": attr_tokens[n], "name": n, "description": d} for n, d in ATTRIBUTES]
    tables["visibility"] = [{"description": d, "token": t, "level": lv} for t, lv, d in VISIBILITY]
    sensor_tokens = {ch: token("sensor", ch) for ch in [LIDAR, *CAMERAS]}
    tables["sensor"] = [{"token": sensor_tokens[ch], "channel": ch, "modality": "lidar" if ch == LIDAR else "camera"}
                        for ch in [LIDAR, *CAMERAS]]

    logs: dict[str, dict] = {}
    maps: dict[str, dict] = {}
    lut = synth_to_raw("nuscenes", np.arange(len(SYNTH_MATERIALS)))

    for k in range(sequences):
        scene_name, logfile, location = SCENES[k]
        if logfile not in logs:
            logs[logfile] = {"token": token("log", seed, logfile), "logfile": logfile, "vehicle": logfile[:4],
                             "date_captured": logfile[5:15], "location": location}
            tables["log"].append(logs[logfile])
        log_token = logs[logfile]["token"]
        if location not in maps:
            map_token = token("map", seed, location)
            maps[location] = {"category": "semantic_prior", "token": map_token,
                              "filename": f"maps/{map_token}.png", "log_tokens": []}
            tables["map"].append(maps[location])
        if log_token not in maps[location]["log_tokens"]:
            maps[location]["log_tokens"].append(log_token)

        world = make_world(seed, k, scans)
        start_us = scene_start_us(seed, k)
        scene_token = token("scene", seed, k)

        # calibrated sensors of this scene
        cs_tokens = {}
        for ch in [LIDAR, *CAMERAS]:
            cs_tokens[ch] = token("calibrated_sensor", seed, k, ch)
            trans, rot, _ = RIG[ch]
            tables["calibrated_sensor"].append({
                "token": cs_tokens[ch], "sensor_token": sensor_tokens[ch], "translation": _f(trans),
                "rotation": _f(rot),
                "camera_intrinsic": [] if ch == LIDAR else [_f(r) for r in camera_K(ch, image_scale)]})

        sample_tokens = [token("sample", seed, k, i) for i in range(scans)]
        sd_tokens = {ch: [token("sample_data", seed, k, i, ch) for i in range(scans)] for ch in [LIDAR, *CAMERAS]}
        ann_tracks: dict[int, list[dict]] = {}  # instance id -> its annotation rows, in sample order
        inst_category: dict[int, int] = {}

        for i in range(scans):
            ts_lidar = start_us + i * KEYFRAME_INTERVAL_US
            tables["sample"].append({
                "token": sample_tokens[i], "timestamp": ts_lidar,
                "prev": sample_tokens[i - 1] if i > 0 else "",
                "next": sample_tokens[i + 1] if i + 1 < scans else "", "scene_token": scene_token})

            for ch in [LIDAR, *CAMERAS]:
                ts = ts_lidar if ch == LIDAR else ts_lidar - camera_offset_us(ch)
                T_world_ego = ego_T(world, t_seconds(ts, start_us))
                T_world_sensor = T_world_ego @ sensor_T(ch)
                ep_token = token("ego_pose", seed, k, i, ch)
                tables["ego_pose"].append({
                    "token": ep_token, "timestamp": ts, "rotation": _f(rot_to_quat(T_world_ego[:3, :3])),
                    "translation": _f(T_world_ego[:3, 3])})
                ext = "pcd.bin" if ch == LIDAR else "jpg"
                filename = f"samples/{ch}/{logfile}__{ch}__{ts}.{ext}"
                sd = {"token": sd_tokens[ch][i], "sample_token": sample_tokens[i], "ego_pose_token": ep_token,
                      "calibrated_sensor_token": cs_tokens[ch], "timestamp": ts,
                      "fileformat": "pcd" if ch == LIDAR else "jpg", "is_key_frame": True,
                      "height": 0 if ch == LIDAR else H, "width": 0 if ch == LIDAR else W,
                      "filename": filename,
                      "prev": sd_tokens[ch][i - 1] if i > 0 else "",
                      "next": sd_tokens[ch][i + 1] if i + 1 < scans else ""}
                tables["sample_data"].append(sd)

                if ch == LIDAR:
                    scan = world.lidar_scan(T_world_sensor, LIDAR_ELEVATIONS_DEG, LIDAR_N_AZIMUTH, LIDAR_MAX_RANGE)
                    pts = np.asarray(scan["points"], dtype=np.float32).reshape(-1, 3)
                    n = len(pts)
                    data = np.empty((n, 5), dtype=np.float32)
                    data[:, :3] = pts
                    data[:, 3] = np.round(np.clip(np.asarray(scan["intensity"], dtype=np.float64), 0, 1) * 255)
                    data[:, 4] = np.asarray(scan["ring"])
                    (out / filename).write_bytes(data.tobytes())
                    raw = lut[np.asarray(scan["material"], dtype=np.int64)].astype(np.uint8)
                    seg_name = f"lidarseg/{VERSION}/{sd['token']}_lidarseg.bin"
                    (out / seg_name).write_bytes(raw.tobytes())
                    # the devkit looks lidarseg records up by the lidar sample_data token
                    tables["lidarseg"].append({"token": sd["token"], "sample_data_token": sd["token"],
                                               "filename": seg_name})
                    _annotate(world, T_world_ego, np.asarray(scan["instance"]), lut, i, sample_tokens[i],
                              seed, k, ann_tracks, inst_category)
                else:
                    K = camera_K(ch, image_scale)
                    render = world.render(T_world_sensor, K, H, W)
                    bgr = cv2.cvtColor(np.ascontiguousarray(render["rgb"]), cv2.COLOR_RGB2BGR)
                    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                    if not ok:
                        raise OSError(f"could not encode {filename}")
                    (out / filename).write_bytes(buf.tobytes())
                    write_image_gt(out, filename, "nuscenes", render)

        # instances and their annotation chains
        for inst_id in sorted(ann_tracks):
            rows = ann_tracks[inst_id]
            inst_token = token("instance", seed, k, inst_id)
            for j, row in enumerate(rows):
                row["instance_token"] = inst_token
                row["prev"] = rows[j - 1]["token"] if j > 0 else ""
                row["next"] = rows[j + 1]["token"] if j + 1 < len(rows) else ""
            tables["instance"].append({
                "token": inst_token, "category_token": cat_tokens[inst_category[inst_id]],
                "nbr_annotations": len(rows), "first_annotation_token": rows[0]["token"],
                "last_annotation_token": rows[-1]["token"]})
        anns = [r for rows in ann_tracks.values() for r in rows]
        anns.sort(key=lambda r: (sample_tokens.index(r["sample_token"]), r["instance_token"]))
        for r in anns:
            tables["sample_annotation"].append({key: r[key] for key in (
                "token", "sample_token", "instance_token", "visibility_token", "attribute_tokens", "translation",
                "size", "rotation", "prev", "next", "num_lidar_pts", "num_radar_pts")})

        tables["scene"].append({
            "token": scene_token, "log_token": log_token, "nbr_samples": scans,
            "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1], "name": scene_name,
            "description": f"segprep synthetic street, seed {seed}, sequence {k}"})

    placeholder = _placeholder_map()
    for m in tables["map"]:
        if not cv2.imwrite(str(out / m["filename"]), placeholder):
            raise OSError(f"could not write {out / m['filename']}")
    for name, rows in tables.items():
        _dump(out / VERSION / f"{name}.json", rows)


def _annotate(world, T_world_ego, lidar_instance, lut, i, sample_token, seed, k, tracks, inst_category):
    """Add a sample_annotation row (without its chain fields) for each object near the ego."""
    ego_xy = T_world_ego[:2, 3]
    ids, counts = np.unique(lidar_instance[lidar_instance > 0], return_counts=True)
    pts_of = dict(zip(ids.tolist(), counts.tolist(), strict=True))
    for inst in world.instances:
        raw = int(lut[SYNTH_MATERIALS.index(inst.material)])
        if not 1 <= raw <= 23:  # only "thing" categories are annotated with boxes in nuScenes
            continue
        center = np.asarray(inst.center, dtype=np.float64)
        if np.hypot(*(center[:2] - ego_xy)) > ANNOTATION_RADIUS:
            continue
        n = int(pts_of.get(int(inst.id), 0))
        name = NUSCENES_CATEGORIES[raw]
        if name in _CYCLES:
            attrs = ["cycle.without_rider"]
        else:
            attrs = [_ATTRIBUTE_OF[name.split(".")[0]]] if name.split(".")[0] in _ATTRIBUTE_OF else []
        # visibility: lidar-based proxy (the world is static; an object hit by the LiDAR counts as visible)
        vis = "4" if n >= 10 else ("2" if n > 0 else "1")
        inst_category[inst.id] = raw
        tracks.setdefault(inst.id, []).append({
            "token": token("sample_annotation", seed, k, i, inst.id), "sample_token": sample_token,
            "visibility_token": vis, "attribute_tokens": [token("attribute", a) for a in attrs],
            "translation": _f(center), "size": _f(inst.size),
            "rotation": _f(rot_to_quat(rot_z(float(inst.yaw)))), "num_lidar_pts": n, "num_radar_pts": 0})
