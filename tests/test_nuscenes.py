"""Synthetic nuScenes: the writer (layout, determinism, the official devkit) and the reader (values,
splits, the camera-time projection, bad input)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from segprep.datasets.nuscenes import CAMERAS, NuScenesReader
from segprep.errors import InputError
from segprep.geometry import invert_T, project, transform_points
from segprep.labels import NUSCENES_CATEGORIES, raw_to_train, synth_to_raw
from segprep.synth import nuscenes as W
from segprep.synth.groundtruth import read_image_gt
from segprep.synth.tokens import token

SCALE, SCANS, SEQUENCES, SEED = 0.25, 2, 2, 0
TABLES = ["attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility"]


@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("nuscenes")
    W.write_nuscenes(root, scans=SCANS, sequences=SEQUENCES, seed=SEED, image_scale=SCALE)
    return root


@pytest.fixture(scope="module")
def reader(ds) -> NuScenesReader:
    return NuScenesReader(ds)


def _table(root: Path, name: str) -> list[dict]:
    return json.loads((root / "v1.0-mini" / f"{name}.json").read_text())


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _copy(ds: Path, dst: Path) -> Path:
    shutil.copytree(ds, dst, ignore=shutil.ignore_patterns("segprep_gt"))
    return dst


# --- writer --------------------------------------------------------------------------------------

def test_writer_is_deterministic(ds, tmp_path):
    W.write_nuscenes(tmp_path, scans=SCANS, sequences=SEQUENCES, seed=SEED, image_scale=SCALE)
    a, b = _files(ds), _files(tmp_path)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []


def test_layout_and_tables(ds):
    for name in TABLES + ["lidarseg"]:
        rows = _table(ds, name)
        assert isinstance(rows, list) and rows, name
        assert all(len(r["token"]) > 0 for r in rows), name
    cats = _table(ds, "category")
    assert [c["name"] for c in cats] == NUSCENES_CATEGORIES
    assert [c["index"] for c in cats] == list(range(32))
    assert all(c["description"] for c in cats)
    assert len(_table(ds, "attribute")) == 8
    assert [v["level"] for v in _table(ds, "visibility")] == ["v0-40", "v40-60", "v60-80", "v80-100"]
    sensors = {s["channel"]: s["modality"] for s in _table(ds, "sensor")}
    assert sensors == {"LIDAR_TOP": "lidar", **{c: "camera" for c in CAMERAS}}
    assert (ds / "sweeps").is_dir() and not any((ds / "sweeps").iterdir())
    for m in _table(ds, "map"):
        assert (ds / m["filename"]).is_file()
    names = sorted(s["name"] for s in _table(ds, "scene"))
    assert names == ["scene-0061", "scene-0103"]
    sd = _table(ds, "sample_data")
    assert len({r["ego_pose_token"] for r in sd}) == len(sd)  # one ego pose per sample_data
    cams = [r for r in sd if r["fileformat"] == "jpg"]
    assert {(r["width"], r["height"]) for r in cams} == {(400, 225)}
    assert all(r["filename"].startswith("samples/CAM_") and "__CAM_" in r["filename"] for r in cams)
    lidar = [r for r in sd if r["fileformat"] == "pcd"]
    for r in lidar:
        assert (ds / r["filename"]).stat().st_size % 20 == 0
        assert (ds / "lidarseg" / "v1.0-mini" / f"{r['token']}_lidarseg.bin").is_file()
    anns = _table(ds, "sample_annotation")
    assert anns and all(len(a["size"]) == 3 and len(a["rotation"]) == 4 for a in anns)
    by_token = {a["token"]: a for a in anns}
    for inst in _table(ds, "instance"):
        chain, t = [], inst["first_annotation_token"]
        while t:
            chain.append(t)
            t = by_token[t]["next"]
        assert len(chain) == inst["nbr_annotations"] and chain[-1] == inst["last_annotation_token"]


def test_scene_limit(tmp_path):
    with pytest.raises(InputError, match="sequences must be in 1..10"):
        W.write_nuscenes(tmp_path, sequences=11)


def test_official_devkit_loads_it(ds, reader):
    pytest.importorskip("nuscenes")
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version="v1.0-mini", dataroot=str(ds), verbose=False)
    assert len(nusc.lidarseg) == SCANS * SEQUENCES
    assert len(nusc.sample) == SCANS * SEQUENCES
    # the devkit's own projection equals the reader's camera-time transform
    info = reader.scans[0]
    sample = nusc.get("sample", info.token)
    assert sample["data"]["LIDAR_TOP"] == info.id
    pts = reader.load(info).points
    for view in info.views[:2]:
        uv_dev, _, im = nusc.explorer.map_pointcloud_to_image(info.id, sample["data"][view.camera])
        assert im.size == (view.hw[1], view.hw[0])
        uv, z = project(view.K, transform_points(invert_T(view.T_lidar_cam), pts[:, :3].astype(np.float64)))
        H, Wd = view.hw
        keep = (z > 1.0) & (uv[:, 0] > 1) & (uv[:, 0] < Wd - 1) & (uv[:, 1] > 1) & (uv[:, 1] < H - 1)
        np.testing.assert_allclose(uv_dev[:2].T, uv[keep], atol=1e-3)
    _, colors, _ = nusc.explorer.map_pointcloud_to_image(info.id, sample["data"]["CAM_FRONT"], show_lidarseg=True)
    assert len(colors) > 100
    # boxes in the devkit's conventions (size w, l, h; yaw of the length axis) hold their LiDAR points
    # (points lie exactly on the surfaces, hence the 1 % margin)
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import points_in_box

    _, boxes, _ = nusc.get_sample_data(info.id)
    pc = LidarPointCloud.from_file(nusc.get_sample_data_path(info.id))
    hit = [b for b in boxes if nusc.get("sample_annotation", b.token)["num_lidar_pts"] > 0]
    assert len(hit) >= 3
    for b in hit:
        n = nusc.get("sample_annotation", b.token)["num_lidar_pts"]
        assert points_in_box(b, pc.points[:3], wlh_factor=1.01).sum() >= n


# --- reader --------------------------------------------------------------------------------------

def test_reader_returns_what_the_writer_wrote(ds, reader):
    assert reader.version == "v1.0-mini" and reader.split == "all" and reader.name == "nuscenes"
    assert len(reader.scans) == SCANS * SEQUENCES
    for k in range(SEQUENCES):
        world = W.make_world(SEED, k, SCANS)
        start = W.scene_start_us(SEED, k)
        infos = [s for s in reader.scans if s.token in {token("sample", SEED, k, i) for i in range(SCANS)}]
        assert len(infos) == SCANS
        for i, info in enumerate(infos):
            assert info.token == token("sample", SEED, k, i)
            assert info.timestamp_us == start + i * W.KEYFRAME_INTERVAL_US
            assert info.label == f"lidarseg/v1.0-mini/{info.id}_lidarseg.bin"
            T_world_ego_l = W.ego_T(world, W.t_seconds(info.timestamp_us, start))
            T_ego_lidar = W.sensor_T("LIDAR_TOP")
            if i == 0:  # the points themselves (one scan per sequence keeps the test fast)
                scan = world.lidar_scan(T_world_ego_l @ T_ego_lidar, W.LIDAR_ELEVATIONS_DEG, W.LIDAR_N_AZIMUTH,
                                        W.LIDAR_MAX_RANGE)
                got = reader.load(info)
                assert got.points.dtype == np.float32 and got.points.shape == (len(scan["points"]), 4)
                np.testing.assert_array_equal(got.points[:, :3], np.asarray(scan["points"], np.float32))
                np.testing.assert_array_equal(got.points[:, 3], np.round(np.asarray(scan["intensity"]) * 255))
                raw = synth_to_raw("nuscenes", scan["material"])
                assert got.raw_labels.dtype == np.int64
                np.testing.assert_array_equal(got.raw_labels, raw)
                np.testing.assert_array_equal(got.labels, raw_to_train("nuscenes", raw))
                assert reader.num_points(info) == reader.verify(info) == len(raw)
            assert [v.camera for v in info.views] == list(CAMERAS)
            offsets = [v.t_lidar_us - v.t_cam_us for v in info.views]
            assert all(0 < d <= 45_000 for d in offsets) and len(set(offsets)) == len(offsets)
            for v in info.views:
                assert v.t_lidar_us == info.timestamp_us
                assert v.t_cam_us == info.timestamp_us - W.camera_offset_us(v.camera)
                assert v.hw == (225, 400)
                np.testing.assert_allclose(v.K, W.camera_K(v.camera, SCALE), rtol=1e-12)
                T_world_ego_c = W.ego_T(world, W.t_seconds(v.t_cam_us, start))
                T_ego_cam = W.sensor_T(v.camera)
                expect = invert_T(T_ego_lidar) @ invert_T(T_world_ego_l) @ T_world_ego_c @ T_ego_cam
                np.testing.assert_allclose(v.T_lidar_cam, expect, atol=1e-9)
                np.testing.assert_allclose(v.T_lidar_cam_lidar_time, invert_T(T_ego_lidar) @ T_ego_cam, atol=1e-12)
                # ego motion between the two times: the camera-time pose is not the rig pose
                assert np.linalg.norm(v.T_lidar_cam[:3, 3] - v.T_lidar_cam_lidar_time[:3, 3]) > 0.01


def test_a_lidar_only_reader_reads_no_camera_or_sweep_record(tmp_path, ds, reader):
    """cameras=False (eval, predict, validation): the same scans without views, and the records of cameras and
    sweeps are dropped as the tables are parsed (trainval: 2.6 M sample_data and ego_pose records): here they
    are removed or broken, and only the reader that needs the cameras notices."""
    import dataclasses

    root = _copy(ds, tmp_path / "d")
    poses, data = root / "v1.0-mini" / "ego_pose.json", root / "v1.0-mini" / "sample_data.json"
    cameras = {r["token"] for r in _table(root, "calibrated_sensor") if r["camera_intrinsic"]}
    rows = _table(root, "sample_data")
    seen = {r["ego_pose_token"] for r in rows if r["calibrated_sensor_token"] in cameras}
    assert seen
    # a sweep's records (the synthetic data has none) lacking every field but the token: never looked at
    data.write_text(json.dumps(rows + [{"token": "sweep", "is_key_frame": False}]))
    poses.write_text(json.dumps([r for r in _table(root, "ego_pose") if r["token"] not in seen] + [{"token": "x"}]))
    expected = [dataclasses.replace(s, views=()) for s in reader.scans]
    assert NuScenesReader(root, cameras=False).scans == expected
    with pytest.raises(InputError, match="points to an unknown ego_pose"):
        NuScenesReader(root)
    del next(r for r in rows if r["calibrated_sensor_token"] in cameras)["filename"]
    data.write_text(json.dumps(rows))
    assert NuScenesReader(root, cameras=False).scans == expected
    with pytest.raises(InputError, match="lacks the field 'filename'"):
        NuScenesReader(root)
    # a record is dropped whole, not a part of one: a null record or one without a token is still refused
    for bad in (None, {"is_key_frame": False}):
        data.write_text(json.dumps(rows + [bad]))
        with pytest.raises(InputError, match="not a nuScenes table"):
            NuScenesReader(root, cameras=False)


def test_rig_is_the_real_one():
    T = W.sensor_T("LIDAR_TOP")
    np.testing.assert_allclose(T[:3, 3], [0.986, 0.0, 1.840], atol=0.01)
    assert np.degrees(np.arctan2(T[1, 0], T[0, 0])) == pytest.approx(-90, abs=1)  # lidar x points right
    yaws = {c: np.degrees(np.arctan2(W.sensor_T(c)[1, 2], W.sensor_T(c)[0, 2])) for c in CAMERAS}
    for cam, yaw in {"CAM_FRONT": 0, "CAM_FRONT_LEFT": 55, "CAM_FRONT_RIGHT": -55, "CAM_BACK_LEFT": 110,
                     "CAM_BACK_RIGHT": -110}.items():
        assert yaws[cam] == pytest.approx(yaw, abs=3)
    assert abs(yaws["CAM_BACK"]) == pytest.approx(180, abs=1)
    K = W.camera_K("CAM_FRONT", 1.0)
    assert (K[0, 0], K[0, 2], K[1, 2]) == pytest.approx((1266.4, 816.3, 491.5), abs=0.1)
    assert W.camera_K("CAM_BACK")[0, 0] == pytest.approx(809, abs=1)
    K = W.camera_K("CAM_FRONT", 0.3)  # 480 x 270: scaled by the actual size ratio
    assert K[0, 0] == pytest.approx(1266.417203046554 * 480 / 1600)


def test_split_selection(ds):
    def scenes(split, version=None):
        r = NuScenesReader(ds, version=version, split=split)
        return sorted({s.token for s in r.scans}), {s.split for s in r.scans}

    seq0 = sorted(token("sample", SEED, 0, i) for i in range(SCANS))
    seq1 = sorted(token("sample", SEED, 1, i) for i in range(SCANS))
    assert scenes("train") == (seq0, {"train"})  # scene-0061
    assert scenes("val") == (seq1, {"val"})  # scene-0103
    assert scenes("mini_train", "v1.0-mini") == (seq0, {"train"})
    assert scenes("mini_val", "v1.0-mini") == (seq1, {"val"})
    everything = NuScenesReader(ds, split="all").scans
    assert [s.timestamp_us for s in everything[:SCANS]] == sorted(s.timestamp_us for s in everything[:SCANS])
    assert {s.token for s in everything[:SCANS]} == set(seq0)  # scene-0061 sorts before scene-0103
    with pytest.raises(InputError, match="split 'test' does not belong to v1.0-mini"):
        NuScenesReader(ds, split="test")
    with pytest.raises(InputError, match="split 'bogus'"):
        NuScenesReader(ds, split="bogus")


# --- the projection: camera-time poses make LiDAR and images agree -------------------------------

def _agreement(ds: Path, reader: NuScenesReader, attr: str) -> dict:
    """Project every point into every view with `attr` (a View transform) and compare with the image GT.

    inside: points with depth > 1 m landing in a pixel whose GT has a surface; visible: those whose depth
    agrees with the GT depth (< 5 cm + 1 %); agreement: visible points whose raw label is the GT label;
    consistent: points both visible and label-consistent, as a fraction of inside."""
    visible = match = inside = 0
    errors = []
    for info in reader.scans:
        scan = reader.load(info)
        xyz = scan.points[:, :3].astype(np.float64)
        for v in info.views:
            gt = read_image_gt(ds, v.image)
            uv, z = project(v.K, transform_points(invert_T(getattr(v, attr)), xyz))
            H, Wd = v.hw
            ok = (z > 1.0) & (uv[:, 0] >= 0) & (uv[:, 0] < Wd) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
            col, row = np.floor(uv[ok, 0]).astype(int), np.floor(uv[ok, 1]).astype(int)
            gdepth, gsem, zz = gt["depth"][row, col], gt["semantic"][row, col], z[ok]
            hit = gdepth > 0
            inside += int(hit.sum())
            errors.append(np.abs(zz - gdepth)[hit])
            vis = hit & (np.abs(zz - gdepth) < 0.05 + 0.01 * zz)
            visible += int(vis.sum())
            match += int((gsem[vis] == scan.raw_labels[ok][vis]).sum())
    return {"agreement": match / visible, "visible": visible / inside, "consistent": match / inside,
            "median_depth_error": float(np.median(np.concatenate(errors))), "inside": inside}


def test_camera_time_projection_matches_the_images(ds, reader):
    cam = _agreement(ds, reader, "T_lidar_cam")
    rig = _agreement(ds, reader, "T_lidar_cam_lidar_time")
    print(f"\ncamera-time pose: {cam}\nlidar-time pose:  {rig}")
    assert cam["inside"] > 50_000
    # measured (seed 0, 2 scenes x 2 scans, 400x225): agreement 99.7 %, 93.6 % of the points visible
    # (the rest: LiDAR-camera parallax occlusion and far ground at grazing angles, where depth varies a
    # lot inside one 4x-downscaled pixel)
    assert cam["agreement"] >= 0.97
    assert cam["visible"] >= 0.88
    # Placing the cameras at the LiDAR time (ignoring the 3-43 ms of ego motion at 10 m/s) is measurably
    # worse. Among the points that still pass the depth test the labels agree almost as well (99.6 %: the
    # depth test rejects most misprojected points), so the loss shows as points that no longer agree with
    # the image at all: 86.6 % vs 93.2 % consistent, and a 1.6 cm vs 1.05 cm median depth error.
    assert rig["consistent"] <= cam["consistent"] - 0.03
    assert rig["median_depth_error"] >= 1.25 * cam["median_depth_error"]


# --- bad input -----------------------------------------------------------------------------------

def test_bad_roots(tmp_path, ds):
    with pytest.raises(InputError, match="does not exist"):
        NuScenesReader(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="is empty"):
        NuScenesReader(tmp_path / "empty")
    (tmp_path / "other" / "samples").mkdir(parents=True)
    with pytest.raises(InputError, match=r"no v1\.0-\* table folder") as e:
        NuScenesReader(tmp_path / "other")
    assert str(tmp_path / "other") in str(e.value)
    two = _copy(ds, tmp_path / "two")
    shutil.copytree(two / "v1.0-mini", two / "v1.0-trainval")
    with pytest.raises(InputError, match=r"several table folders \(v1\.0-mini, v1\.0-trainval\): pass --version"):
        NuScenesReader(two)
    assert len(NuScenesReader(two, version="v1.0-mini").scans) == SCANS * SEQUENCES
    # an archive extracted beside the tables (its blobs' folder) is not a version
    blobs = _copy(ds, tmp_path / "blobs")
    (blobs / "v1.0-trainval01_blobs" / "samples").mkdir(parents=True)
    assert NuScenesReader(blobs).version == "v1.0-mini"
    with pytest.raises(InputError, match="unknown nuScenes version"):
        NuScenesReader(ds, version="v2.0-mini")
    with pytest.raises(InputError, match="does not exist"):
        NuScenesReader(ds, version="v1.0-test")


@pytest.mark.parametrize("table", ["sample_data", "ego_pose", "calibrated_sensor", "scene"])
def test_missing_or_broken_table(tmp_path, ds, table):
    root = _copy(ds, tmp_path / "d")
    path = root / "v1.0-mini" / f"{table}.json"
    path.unlink()
    with pytest.raises(InputError, match=f"missing nuScenes table {table}.json") as e:
        NuScenesReader(root)
    assert e.value.path == str(path)
    path.write_text('[{"token": "a", ')
    with pytest.raises(InputError, match="not valid JSON") as e:
        NuScenesReader(root)
    assert e.value.path == str(path)
    path.write_text('{"token": "a"}')
    with pytest.raises(InputError, match="not a nuScenes table") as e:
        NuScenesReader(root)
    assert e.value.path == str(path)


def test_record_lacking_a_field(tmp_path, ds):
    root = _copy(ds, tmp_path / "d")
    path = root / "v1.0-mini" / "sample_data.json"
    rows = json.loads(path.read_text())
    del rows[3]["filename"]
    path.write_text(json.dumps(rows))
    with pytest.raises(InputError, match="lacks the field 'filename'") as e:
        NuScenesReader(root)
    assert e.value.path == str(path)


def _edit_calibrated(root: Path, edit) -> Path:
    path = root / "v1.0-mini" / "calibrated_sensor.json"
    rows = json.loads(path.read_text())
    edit(rows)
    path.write_text(json.dumps(rows))
    return path


def test_bad_calibration(tmp_path, ds):
    root = _copy(ds, tmp_path / "d")

    def zero_focal(rows):
        cam = next(r for r in rows if r["camera_intrinsic"])
        cam["camera_intrinsic"][0][0] = 0.0

    path = _edit_calibrated(root, zero_focal)
    with pytest.raises(InputError, match="focal length") as e:
        NuScenesReader(root)
    assert e.value.path == str(path)
    shutil.copy(ds / "v1.0-mini" / "calibrated_sensor.json", path)

    def scaled_quaternion(rows):
        rows[0]["rotation"] = [2 * q for q in rows[0]["rotation"]]

    _edit_calibrated(root, scaled_quaternion)
    with pytest.raises(InputError, match="not a unit quaternion") as e:
        NuScenesReader(root)
    assert e.value.path == str(path)


def test_bad_data_files(tmp_path, ds):
    root = _copy(ds, tmp_path / "d")
    r = NuScenesReader(root)
    info = r.scans[0]
    lidar = root / info.lidar
    good = lidar.read_bytes()

    lidar.write_bytes(good[:-7])  # truncated: not a multiple of 20 bytes
    for call in (r.num_points, r.verify, r.load):
        with pytest.raises(InputError, match="not a multiple of 20") as e:
            call(info)
        assert e.value.path == str(lidar)

    lidar.write_bytes(good[:-20])  # one point fewer than labels
    with pytest.raises(InputError, match="labels but") as e:
        r.load(info)
    assert e.value.path == str(root / info.label)
    lidar.write_bytes(good)

    labels = (root / info.label).read_bytes()
    (root / info.label).write_bytes(labels[:-1] + bytes([77]))  # no category 77: damaged, not "ignore"
    with pytest.raises(InputError, match=r"holds label 77, not a nuScenes-lidarseg category index \(0-31\)") as e:
        r.load(info)
    assert e.value.path == str(root / info.label)
    (root / info.label).write_bytes(labels)

    pts = np.frombuffer(good, np.float32).reshape(-1, 5).copy()
    pts[[5, 17, 99], 0] = np.nan
    pts[200, 3] = np.inf
    lidar.write_bytes(pts.tobytes())
    assert r.verify(info) == len(pts)  # sizes are fine ...
    with pytest.raises(InputError, match=r"4 of \d+ points have non-finite") as e:
        r.load(info)  # ... but the points are refused
    assert e.value.path == str(lidar)
    lidar.write_bytes(good)

    lidar.unlink()
    with pytest.raises(InputError, match="LiDAR file is missing"):
        r.verify(info)
    lidar.write_bytes(good)

    image = root / info.views[2].image
    image.unlink()
    with pytest.raises(InputError, match="image is missing") as e:
        r.verify(info)
    assert e.value.path == str(image)
    assert len(r.load(info).points) == len(pts)  # loading a scan is LiDAR only: eval / predict need no images
    image.write_bytes(b"\xff\xd8\xff\xe0\x00\x10JFIF")  # the APP0 segment promises 16 bytes: cut short
    with pytest.raises(InputError, match=r"truncated JPEG \(cut before its frame header\)") as e:
        r.verify(info)
    assert e.value.path == str(image)
    (root / info.label).unlink()
    with pytest.raises(InputError, match="label file is missing") as e:
        r.verify(info)
    assert e.value.path == str(root / info.label)


def test_category_table_must_use_lidarseg_indices(tmp_path, ds):
    root = _copy(ds, tmp_path / "d")
    path = root / "v1.0-mini" / "category.json"
    rows = json.loads(path.read_text())
    rows[24]["index"], rows[25]["index"] = 25, 24
    path.write_text(json.dumps(rows))
    with pytest.raises(InputError, match="not the nuScenes-lidarseg index") as e:
        NuScenesReader(root)
    assert e.value.path == str(path)


def test_unlabelled_without_lidarseg(tmp_path, ds):
    root = _copy(ds, tmp_path / "d")
    (root / "v1.0-mini" / "lidarseg.json").unlink()
    r = NuScenesReader(root)
    scan = r.load(r.scans[0])
    assert r.scans[0].label is None and scan.raw_labels is None and scan.labels is None


# --- numbers and encodings of the tables ---------------------------------------------------------

def _edit_keyframe(root: Path, table: str, field: str, value) -> tuple[Path, str]:
    """Set `field` of the first keyframe record (sample_data: of a LiDAR keyframe for a timestamp, of a camera
    keyframe for a height) to `value`, written as Python's json writes it (NaN, Infinity, 1e+30 ...)."""
    path = root / "v1.0-mini" / f"{table}.json"
    rows = json.loads(path.read_text())
    if table == "sample":
        rec = rows[0]
    else:
        want = "samples/LIDAR_TOP/" if field == "timestamp" else "samples/CAM_"
        rec = next(r for r in rows if r["is_key_frame"] and r["filename"].startswith(want))
    rec[field] = value
    path.write_text(json.dumps(rows))
    return path, rec["token"]


@pytest.mark.parametrize(
    "table, field, value, problem",
    [
        ("sample", "timestamp", float("inf"), "timestamp inf is not an integer (microseconds)"),
        ("sample", "timestamp", float("nan"), "timestamp nan is not an integer (microseconds)"),
        ("sample", "timestamp", 1e30, "timestamp 1e+30 is out of range (|t| must be below 2^62 microseconds)"),
        ("sample_data", "timestamp", float("-inf"), "timestamp -inf is not an integer (microseconds)"),
        ("sample_data", "timestamp", 1e30, "timestamp 1e+30 is out of range (|t| must be below 2^62 microseconds)"),
        ("sample_data", "timestamp", 2**62, f"timestamp {2**62} is out of range (|t| must be below 2^62 microseconds)"),
        ("sample_data", "timestamp", 1532402927647951.5, "timestamp 1532402927647951.5 is not an integer (microseconds)"),
        ("sample_data", "timestamp", True, "timestamp True is not an integer (microseconds)"),
        ("sample_data", "height", float("inf"), "lacks a valid height / width (inf, "),
        ("sample_data", "height", 225.5, "lacks a valid height / width (225.5, "),
        ("sample_data", "height", 1e30, "has image size "),
        ("sample_data", "height", 65536, "has image size "),
    ],
)
def test_non_integer_or_absurd_numbers_refused(tmp_path, ds, table, field, value, problem):
    root = _copy(ds, tmp_path / "d")
    path, tok = _edit_keyframe(root, table, field, value)
    with pytest.raises(InputError) as e:
        NuScenesReader(root)
    assert e.value.path == str(path)
    assert f"{table} {tok}" in e.value.problem and problem in e.value.problem, e.value.problem
    if field == "height":
        assert "1..65535" in e.value.problem or "lacks" in e.value.problem


@pytest.mark.parametrize("value", [2**62 - 1, -(2**62 - 1), "1532402927647951", 1532402927647951.0])
def test_integer_timestamps_in_range_accepted(tmp_path, ds, value):
    root = _copy(ds, tmp_path / "d")
    _, tok = _edit_keyframe(root, "sample_data", "timestamp", value)
    scan = next(s for s in NuScenesReader(root).scans if s.id == tok)
    assert scan.timestamp_us == int(value) and type(scan.timestamp_us) is int
    assert all(v.t_lidar_us == int(value) for v in scan.views)


def test_table_that_is_not_utf8_refused_naming_the_byte(tmp_path, ds):
    root = _copy(ds, tmp_path / "d")
    path = root / "v1.0-mini" / "sample.json"
    data = path.read_bytes()
    data = data.replace(b"}, {", b"},\n{")  # one record a line, so that the line number means something
    at = data.index(b"\n", len(data) // 2) + 5
    path.write_bytes(data[:at] + b"\xfe" + data[at:])
    line = data[:at].count(b"\n") + 1
    assert line > 1
    with pytest.raises(InputError) as e:
        NuScenesReader(root)
    assert e.value.path == str(path)
    assert e.value.problem == f"not UTF-8 text (byte 0xfe at offset {at}, line {line})"


def test_table_with_a_byte_order_mark_read(tmp_path, ds, reader):
    root = _copy(ds, tmp_path / "d")
    for name in ("sample", "sample_data", "scene"):
        path = root / "v1.0-mini" / f"{name}.json"
        path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert [(s.id, s.timestamp_us) for s in NuScenesReader(root).scans] == [(s.id, s.timestamp_us) for s in reader.scans]


@pytest.mark.parametrize("what", ["lidar", "label", "image", "sample.json", "lidarseg.json"])
def test_a_directory_in_place_of_a_file(tmp_path, ds, what):
    """A directory where a data file or table should be is told as such (before: its st_size, 4096 bytes, was
    "not a multiple of 20" or 4096 labels, an image "is missing", a table "missing", lidarseg.json absent)."""
    root = _copy(ds, tmp_path / "d")
    info = NuScenesReader(root).scans[0]
    rel = {"lidar": info.lidar, "label": info.label, "image": info.views[0].image,
           "sample.json": "v1.0-mini/sample.json", "lidarseg.json": "v1.0-mini/lidarseg.json"}[what]
    path = root / rel
    path.unlink()
    path.mkdir()
    with pytest.raises(InputError) as e:
        r = NuScenesReader(root)
        r.verify(info)
    assert (e.value.path, e.value.problem) == (str(path), "is a directory, not a file")
    if what in ("lidar", "label"):
        with pytest.raises(InputError, match="is a directory, not a file"):
            r.load(info)
