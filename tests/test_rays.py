"""Group `rays`: coverage of the min cover, ray geometry, parallax, segment ids, bad input, sharding.

Synthetic nuScenes (2 scans x 6 cameras = 12 views, 400 x 225 images, ~33k points per scan) and
SemanticKITTI (2 views, ~127k points per scan), calibrated once per module; tests copy the stores.
Everything a test checks is recomputed here from the points and the stored arrays with the
plain formulas (Cylinder3D voxelisation, pinhole projection), not with segprep's fast paths.
"""

import os
import re
import shutil
import signal
import time
from pathlib import Path

import cli_process
import numpy as np
import pytest
from shared import tree_digest
import zarr

from segprep.cli.rays import format_rays_summary
from segprep.datasets import open_dataset
from segprep.errors import InputError
from segprep.geometry import invert_T, pose_T
from segprep.rays.bundle import pixel_directions, sample_points
from segprep.rays.cover import (
    Camera,
    CoarseSampling,
    Sampling,
    aimed_rays,
    greedy_cover,
    march,
    min_cover,
    project_points,
    traversals,
    visible_voxels,
)
from segprep.rays.run import _pack, _summary, run_rays, run_segments_only
from segprep.masks.store import masks_source_id
from segprep.rays.store import load_view_rays
from segprep.store import open_store
from segprep.store.calib import write_calibration
from segprep.store.summary import store_summary
from segprep.voxel_grid import VoxelGrid

NEAR, FAR, M = 2.3, 50.0, 458
CALIB = {"labeled_fraction": None, "split_seed": 0, "labeled_list": None}


# ---- helpers: the definitions, written out plainly --------------------------------------------

LO, HI, SIZE = np.array([0, -np.pi, -4.0]), np.array([50, np.pi, 2.0]), np.array([240, 180, 20])


def _polar(xyz):
    rho = np.sqrt(xyz[..., 0] ** 2 + xyz[..., 1] ** 2)
    phi = np.arctan2(xyz[..., 1], xyz[..., 0])
    phi = np.where(phi >= np.pi, phi - 2 * np.pi, phi)  # phi = pi wraps to -pi (segprep's one change)
    return np.stack([rho, phi, xyz[..., 2]], axis=-1)


def voxel_ids(xyz):
    """Voxel ids of (..., 3) POINTS: Cylinder3D's clipped bins."""
    idx = np.floor((np.clip(_polar(xyz), LO, HI) - LO) / ((HI - LO) / (SIZE - 1))).astype(np.int64)
    return (idx[..., 0] * 180 + idx[..., 1]) * 20 + idx[..., 2]


def sample_ids(xyz):
    """Voxel ids of (..., 3) ray SAMPLES: unclipped bins, -1 outside the grid."""
    idx = np.floor((_polar(xyz) - LO) / ((HI - LO) / (SIZE - 1))).astype(np.int64)
    inside = ((idx >= 0) & (idx < SIZE)).all(-1)
    return np.where(inside, (idx[..., 0] * 180 + idx[..., 1]) * 20 + idx[..., 2], -1)


def seen_points(points, K, T, hw):
    """Points inside the image, in front of the camera, distance from the camera centre in [near, far]."""
    Tinv = np.linalg.inv(T)
    xc = points[:, :3] @ Tinv[:3, :3].T + Tinv[:3, 3]
    uvw = xc @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:]
    dist = np.linalg.norm(points[:, :3] - T[:3, 3], axis=1)
    h, w = hw
    ok = (xc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return ok & (dist >= NEAR) & (dist <= FAR), uv


def digest(store: Path, group="rays") -> str:
    """sha256 over every file (relative path and bytes) of one group directory."""
    return tree_digest(Path(store) / group)


def temp_files(store: Path) -> list[Path]:
    return [p for p in (Path(store) / "rays").rglob("*") if ".segprep-tmp-" in p.name]


def cli(*args, env=None, wait=True):
    env = {**os.environ, **(env or {})}
    return cli_process.run(args, env=env, timeout=120) if wait else cli_process.start(args, env=env)


def rays_cli(store, root, *extra, dataset="nuscenes", **kw):
    return cli("rays", "--dataset", dataset, "--root", root, "--store", store, "--views-per-shard", 2, *extra, **kw)


def one_error_line(r) -> str:
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in r.stderr, r.stderr
    return lines[0]


def add_masks(store, root, n_segments=150, per_shard=4, mode="create"):
    from segprep.masks.run import run_masks
    from segprep.masks.slic_generator import SlicMaskGenerator

    run_masks(store, root, SlicMaskGenerator(n_segments=n_segments), views_per_shard=per_shard, mode=mode)


# ---- fixtures -------------------------------------------------------------------------------

def _make(base: Path, fmt: str):
    from segprep.synth import synthesize

    root = synthesize(fmt, base / fmt, scans=2, image_scale=0.25)
    write_calibration(open_dataset(fmt, root), base / f"{fmt}.zarr", set(), CALIB)
    return root, base / f"{fmt}.zarr"


@pytest.fixture(scope="module")
def nus(tmp_path_factory):
    return _make(tmp_path_factory.mktemp("rays"), "nuscenes")


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    return _make(tmp_path_factory.mktemp("rays"), "semantickitti")


@pytest.fixture
def store(nus, tmp_path):
    shutil.copytree(nus[1], tmp_path / "s.zarr")
    return tmp_path / "s.zarr"


@pytest.fixture(scope="module")
def reference(nus, tmp_path_factory):
    """One uninterrupted single-process run, without and with masks: (store paths, digests of rays/)."""
    root, calib = nus
    base = tmp_path_factory.mktemp("reference")
    plain, masked = base / "plain.zarr", base / "masked.zarr"
    shutil.copytree(calib, plain)
    summary = run_rays(plain, root, views_per_shard=2)
    shutil.copytree(calib, masked)
    add_masks(masked, root)
    run_rays(masked, root, views_per_shard=2)
    return {"plain": plain, "masked": masked, "summary": summary,
            "plain_digest": digest(plain), "masked_digest": digest(masked)}


# ---- coverage -------------------------------------------------------------------------------

def _check_coverage(store: Path, root: Path, fmt: str) -> tuple[int, int]:
    g = open_store(store)
    views, rays = g["views"], g["rays"]
    reader = open_dataset(fmt, root)
    total_rays = total_seen = 0
    for i in range(views.attrs["count"]):
        K, T, hw = views["K"][i], views["T_lidar_cam"][i], tuple(views["hw"][i])
        pts = reader.load(reader.scans[int(views["scan_index"][i])]).points.astype(np.float64)
        seen, _ = seen_points(pts, K, T, hw)
        visible = np.unique(voxel_ids(pts[seen, :3]))
        b = load_view_rays(rays, i)
        traversed = np.unique(sample_ids(sample_points(b.origin, b.directions, NEAR, FAR, M)))
        missing = np.setdiff1d(visible, traversed)
        assert len(missing) == 0, f"view {i}: {len(missing)} of {len(visible)} visible voxels not traversed"
        # the margin: evaluated in float32 throughout (as on a GPU), the rays still cover every visible voxel
        t32 = np.linspace(NEAR, FAR, M).astype(np.float32)
        pos32 = b.origin.astype(np.float32) + t32[None, :, None] * b.directions[:, None, :]
        q = np.stack([np.hypot(pos32[..., 0], pos32[..., 1]), np.arctan2(pos32[..., 1], pos32[..., 0]),
                      pos32[..., 2]], -1)
        idx = np.floor((q - LO.astype(np.float32)) / ((HI - LO) / (SIZE - 1)).astype(np.float32)).astype(np.int64)
        idx[..., 1] %= 179
        ok = ((idx >= 0) & (idx < SIZE)).all(-1)
        ids32 = ((idx[..., 0] * 180 + idx[..., 1]) * 20 + idx[..., 2])[ok]
        assert len(np.setdiff1d(visible, ids32)) == 0, f"view {i}: float32 re-evaluation loses voxels"
        assert rays["visible_voxels"][i] == rays["covered_voxels"][i] == len(visible)
        total_rays += len(b)
        total_seen += int(seen.sum())
    return total_rays, total_seen


def test_min_cover_traverses_every_visible_voxel_nuscenes(reference, nus):
    n_rays, n_seen = _check_coverage(reference["plain"], nus[0], "nuscenes")
    ratio = n_rays / n_seen
    print(f"\nnuScenes: {n_rays} rays for {n_seen} seen points: ratio {ratio:.3f}")
    assert ratio <= 0.2  # measured 0.107 on this data
    s = reference["summary"]
    assert s["processed"] == 12 and s["covered_total"] == s["visible_total"] and s["worst_coverage"] == 1.0


def test_min_cover_traverses_every_visible_voxel_kitti(kitti, tmp_path):
    root, calib = kitti
    shutil.copytree(calib, tmp_path / "k.zarr")
    s = run_rays(tmp_path / "k.zarr", root, views_per_shard=1)
    n_rays, n_seen = _check_coverage(tmp_path / "k.zarr", root, "semantickitti")
    ratio = n_rays / n_seen
    print(f"\nSemanticKITTI: {n_rays} rays for {n_seen} seen points: ratio {ratio:.3f}")
    assert ratio <= 0.1 and s["processed"] == 2  # measured 0.043


def test_fast_traversal_equals_marching_every_sample(nus):
    """The broad/narrow phase finds exactly the (ray, visible voxel) pairs that marching all M samples finds."""
    root, calib = nus
    g = open_store(calib)
    v = g["views"]
    reader = open_dataset("nuscenes", root)
    sampling = Sampling(VoxelGrid.preset("nuscenes"))
    for i in (1, 4):
        cam = Camera(v["K"][i], v["T_lidar_cam"][i], tuple(v["hw"][i]))
        pts = reader.load(reader.scans[int(v["scan_index"][i])]).points
        vis, seen, uv, _ = visible_voxels(pts, cam, sampling)
        rng = np.random.default_rng(i)
        uv_rays = np.concatenate([uv[seen][::3], rng.uniform([0, 0], [cam.hw[1], cam.hw[0]], (300, 2))])
        uv32 = uv_rays.astype(np.float32)
        d32 = pixel_directions(cam.K, cam.T_lidar_cam, uv32.astype(np.float64)).astype(np.float32)
        r, vpos, _ = traversals(cam.origin, d32, uv32, cam, vis, sampling)
        ids = march(cam.origin, d32, sampling)
        lut = np.full(sampling.grid.n_voxels + 1, -1)  # id -1 (outside) reads the last entry
        lut[vis] = np.arange(len(vis))
        rr, mm = np.nonzero(lut[ids] >= 0)
        brute = np.unique(rr * len(vis) + lut[ids[rr, mm]])
        np.testing.assert_array_equal(np.unique(r * len(vis) + vpos), brute)
        np.testing.assert_array_equal(ids, sample_ids(sample_points(cam.origin, d32, NEAR, FAR, M)))


def test_aimed_rays_reach_a_voxel_point_rays_miss():
    """A voxel whose only point sits on a face: the ray through the point steps over it; an aimed one does not."""
    grid = VoxelGrid.preset("nuscenes")
    sampling = Sampling(grid)
    K = np.array([[300.0, 0, 200], [0, 300.0, 112], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)  # camera looks along +x
    cam = Camera(K, T, (225, 400))
    lin = grid.linear_id(np.array([80, 89, 12]))
    lo, _ = grid.voxel_bounds(grid.unravel(np.array([lin])))
    corner = np.array([[lo[0, 0] + 1e-7, lo[0, 1] + 1e-7, lo[0, 2] + 1e-7]])
    point = np.stack([corner[:, 0] * np.cos(corner[:, 1]), corner[:, 0] * np.sin(corner[:, 1]), corner[:, 2]], 1)
    seen_uv = (point @ T[:3, :3]) @ K.T
    point_ray = pixel_directions(K, T, (seen_uv[:, :2] / seen_uv[:, 2:]).astype(np.float32).astype(np.float64))
    _, _, ok = traversals(cam.origin, point_ray.astype(np.float32), seen_uv[:, :2] / seen_uv[:, 2:], cam,
                          np.array([lin]), sampling, pairs=(np.zeros(1, np.int64), np.zeros(1, np.int64)))
    assert not ok.any()  # the point's own ray runs along the phi face, inside the margin
    uv32, d32, unreachable = aimed_rays(np.array([lin]), point, np.array([lin]), cam, sampling)
    assert len(unreachable) == 0
    r, _, ok = traversals(cam.origin, d32, uv32, cam, np.array([lin]), sampling,
                          pairs=(np.arange(len(d32)), np.zeros(len(d32), np.int64)))
    assert ok.all() and 1 <= len(r) <= 3
    assert lin in sample_ids(sample_points(cam.origin, d32, NEAR, FAR, M))
    # a top-layer voxel whose point stands 4 m above the LiDAR, far above the layer's cell [2, 2.316) m:
    # its own ray crosses z = 2..2.3 m closer to the camera, in other rho bins; an aimed ray reaches the cell
    top_point = np.array([[16.8, 0.0, 4.0]])
    top = int(voxel_ids(top_point)[0])
    assert grid.unravel(np.array([top]))[0].tolist() == [80, 89, 19]
    assert top not in sample_ids(sample_points(cam.origin, top_point / np.linalg.norm(top_point), NEAR, FAR, M))
    _, d32, unreachable = aimed_rays(np.array([top]), top_point, np.array([top]), cam, sampling)
    assert top in sample_ids(sample_points(cam.origin, d32, NEAR, FAR, M)) and len(unreachable) == 0


def test_a_seen_voxel_whose_cell_lies_outside_the_image_is_left_uncovered_not_an_error():
    """nuScenes' CAM_FRONT (scene-0061's calibration, pitched): a facade point 6.6 m up projects 0.3 px inside the
    right edge, but the top layer's cell [2, 2.316) m it is clipped into lies 4-70 px outside: no ray reaches it.
    The view's other voxels are still covered; the unreachable one is counted, not raised."""
    K = np.array([[1266.417203046554, 0.0, 816.2670197447984], [0.0, 1266.417203046554, 491.50706579294757],
                  [0.0, 0.0, 1.0]])
    T_ego_lidar = pose_T([0.985793, 0.0, 1.84019], [0.706749235646644, -0.015300993788500868, 0.01739745181256607,
                                                     -0.7070846669051719])
    T_ego_cam = pose_T([1.70079118954, 0.0159456324149, 1.51095763913], [0.4998015430569128, -0.5030316162024876,
                                                                          0.4997798114386805, -0.49737083824542755])
    cam = Camera(K, invert_T(T_ego_lidar) @ T_ego_cam, (900, 1600))
    sampling = Sampling(VoxelGrid.preset("nuscenes"))
    high = np.array([[12.017, 20.227, 6.582]])
    uv, _, seen = project_points(high, cam, NEAR, FAR)
    assert seen.all() and 1599 < uv[0, 0] < 1600
    # the same point's vertical, lower down, and points across the image: all reachable
    rng = np.random.default_rng(0)
    low = np.array([[12.017, 20.227, 0.5]])
    spread = pixel_directions(K, cam.T_lidar_cam, rng.uniform([0, 0], [1600, 900], (200, 2)))
    spread = cam.origin + spread * rng.uniform(3, 45, (200, 1))
    pts = np.concatenate([high, low, spread])
    top = int(voxel_ids(high)[0])
    assert SIZE[2] - 1 == VoxelGrid.preset("nuscenes").unravel(np.array([top]))[0, 2]
    vr = min_cover(pts, cam, sampling)
    vis, _, _, _ = visible_voxels(pts, cam, sampling)
    traversed = np.unique(sample_ids(sample_points(vr.origin, vr.directions, NEAR, FAR, M)))
    assert top in vis and top not in traversed
    assert vr.stats["unreachable"] == 1 and vr.visible == len(vis) and vr.covered == len(vis) - 1
    np.testing.assert_array_equal(np.setdiff1d(vis, traversed), [top])
    # the closing summary counts it
    n = len(vr.uv)
    data = {"uv": np.zeros((1, n, 2), np.float32), "direction": np.zeros((1, n, 3), np.float32),
            "origin": np.zeros((1, 3)), "count": np.zeros(1, np.int32), "visible_voxels": np.zeros(1, np.int32),
            "covered_voxels": np.zeros(1, np.int32)}
    view = _pack(data, 0, vr, n, None, None, 0, 0, cam.hw)
    s = _summary("s.zarr", (0, 1), "min-cover", [view], 0, 1, 1, 1, 0.1, 0.1, 0.2, False, 0)
    assert s["unreachable_total"] == 1 and s["covered_total"] == s["visible_total"] - 1
    assert ("1 visible voxel no ray through the image can traverse (points seen, cell outside the view), left "
            "uncovered") in format_rays_summary(s)
    # the user's own sampling: an unreachable cell is still no error, a cell no sample distance reaches is one
    assert min_cover(pts, cam, Sampling(VoxelGrid.preset("nuscenes"), samples=600)).stats["unreachable"] == 1
    with pytest.raises(CoarseSampling, match="m apart\\) miss it"):
        min_cover(pts, cam, Sampling(VoxelGrid.preset("nuscenes"), samples=40))


def test_greedy_cover_small_instance():
    # voxels 0..4; ray 0 covers {0, 1, 2}, ray 1 {2, 3}, ray 2 {3, 4}, ray 3 {0}, ray 4 {4}
    pairs = [(0, 0), (0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4), (3, 0), (4, 4)]
    r, v = (np.array(x) for x in zip(*pairs))
    assert sorted(greedy_cover(r, v, 5, 5)) == [0, 2]
    # redundant picks are pruned: a forced pick makes the greedy's first choice unnecessary
    pairs = [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (2, 2), (2, 3)]
    r, v = (np.array(x) for x in zip(*pairs))
    picks = greedy_cover(r, v, 3, 4)
    assert 2 in picks and len(picks) == 2
    # the greedy's first pick (ray 0, 3 voxels) becomes redundant once rays 1 and 2 are in: pruned
    pairs = [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (1, 1), (1, 4), (2, 2), (2, 3), (2, 5), (3, 4), (4, 5)]
    r, v = (np.array(x) for x in zip(*pairs))
    assert sorted(greedy_cover(r, v, 5, 6)) == [1, 2]


def test_a_point_is_seen_by_its_distance_from_the_camera_not_its_depth():
    """near / far bound the distance along the ray (the samples' t; schemas/rays.schema.json): a point 2.2 m
    deep but 2.42 m away is seen with near 2.3; one 2.2 m straight ahead is not."""
    cam = Camera(np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]]), np.eye(4), (100, 100))
    points = np.array([[0, 0, 2.2], [0, 0, 2.4], [1.0, 0, 2.2], [0, 0, 50.1], [0, 0, -3.0], [0, 0, 49.9]])
    uv, dist, seen = project_points(points, cam, near=2.3, far=50.0)
    assert seen.tolist() == [False, True, True, False, False, True]
    np.testing.assert_allclose(dist[2], np.sqrt(1 + 2.2 ** 2))
    np.testing.assert_allclose(uv[2], [50 + 100 / 2.2, 50])


# ---- ray geometry ---------------------------------------------------------------------------

def test_directions_origins_and_pixels(reference):
    g = open_store(reference["plain"])
    views, rays = g["views"], g["rays"]
    assert rays.attrs["parameters"] == {"mode": "min-cover", "stride": None, "near": 2.3, "far": 50.0, "samples": 458,
                                        "grid": [240, 180, 20], "range": [0.0, -np.pi, -4.0, 50.0, np.pi, 2.0],
                                        "margin": 0.001}
    assert rays.attrs["capacity"] == int(g["scans"]["num_points"][...].max())
    for i in range(views.attrs["count"]):
        K, T = views["K"][i], views["T_lidar_cam"][i]
        h, w = views["hw"][i]
        b = load_view_rays(rays, i)
        np.testing.assert_array_equal(b.origin, T[:3, 3])
        d = b.directions.astype(np.float64)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
        Tinv = np.linalg.inv(T)
        far_pt = b.origin + 10.0 * d
        xc = far_pt @ Tinv[:3, :3].T + Tinv[:3, 3]
        uv = (xc @ K.T)[:, :2] / xc[:, 2:]
        assert (xc[:, 2] > 0).all()
        np.testing.assert_allclose(uv, b.uv, atol=2e-3)
        assert (b.uv[:, 0] >= 0).all() and (b.uv[:, 0] < w).all() and (b.uv[:, 1] >= 0).all() and (b.uv[:, 1] < h).all()
        n = int(rays["count"][i])
        assert np.isnan(rays["uv"][i, n:]).all() and (rays["segment"][i, n:] == 0).all()


def test_camera_time_pose_beats_lidar_time_pose(nus):
    """Where a point is really seen: the synthetic world's own camera pose at the image's capture time
    (the pose the image was rendered from, recomputed from the writer's plan, not from the store).
    The ray through that pixel passes much closer to the point from views/T_lidar_cam than from the
    plain projection's T_lidar_cam_lidar_time."""
    from segprep.synth import nuscenes as plan

    root, calib = nus
    g = open_store(calib)
    v = g["views"]
    reader = open_dataset("nuscenes", root)
    world = plan.make_world(0, 0, 2)
    start = plan.scene_start_us(0, 0)
    dist = {"cam": [], "lidar": []}
    for i in range(v.attrs["count"]):
        K, hw = v["K"][i], tuple(v["hw"][i])
        T_world_cam = plan.ego_T(world, plan.t_seconds(int(v["t_cam_us"][i]), start)) @ plan.sensor_T(str(v["camera"][i]))
        T_world_lidar = plan.ego_T(world, plan.t_seconds(int(v["t_lidar_us"][i]), start)) @ plan.sensor_T(plan.LIDAR)
        truth = np.linalg.inv(T_world_lidar) @ T_world_cam
        pts = reader.load(reader.scans[int(v["scan_index"][i])]).points[:, :3].astype(np.float64)
        seen, uv = seen_points(pts, K, truth, hw)
        centre = np.floor(uv[seen]) + 0.5  # the pixel the point is seen in
        p = pts[seen]
        for name, T in (("cam", v["T_lidar_cam"][i]), ("lidar", v["T_lidar_cam_lidar_time"][i])):
            d = pixel_directions(K, T, centre)
            rel = p - T[:3, 3]
            dist[name].append(np.linalg.norm(rel - (rel * d).sum(1, keepdims=True) * d, axis=1))
    cam, lidar = np.concatenate(dist["cam"]), np.concatenate(dist["lidar"])
    print(f"\ndistance from the point to the ray through its pixel: median {np.median(cam):.3f} m (camera-time "
          f"pose) vs {np.median(lidar):.3f} m (LiDAR-time pose), mean {cam.mean():.3f} vs {lidar.mean():.3f}")
    assert np.median(cam) < 0.25 * np.median(lidar) and cam.mean() < 0.25 * lidar.mean()
    assert np.median(cam) < 0.05  # half a pixel's footprint


# ---- segment ids ----------------------------------------------------------------------------

def test_segment_ids_are_the_mask_map(reference):
    g = open_store(reference["masked"])
    rays, masks, hw = g["rays"], g["masks"], g["views"]["hw"][...]
    sid = masks_source_id(masks)
    assert (rays["masks_source"][...] == sid).all() and sid > 0
    nonzero = 0
    for i in range(len(hw)):
        b = load_view_rays(rays, i)
        seg = masks["segments"][i][: hw[i, 0], : hw[i, 1]]
        want = seg[np.floor(b.uv[:, 1]).astype(int), np.floor(b.uv[:, 0]).astype(int)]
        np.testing.assert_array_equal(b.segment, want)
        nonzero += int((b.segment > 0).sum())
    assert nonzero > 0


def test_training_reads_the_rays_without_their_pixels(reference):
    """uv is no training input: load_views_rays(uv=False) never reads that column (a third of the read; here from
    arrays without it, as the training dataset opens them) and gives the same directions and segments."""
    from segprep.rays.store import RAY_COLUMNS, load_views_rays

    rays = open_store(reference["masked"])["rays"]
    without_uv = {name: rays[name] for name in RAY_COLUMNS if name != "uv"}
    views = [0, 1, 2]
    for full, lean in zip(load_views_rays(rays, views), load_views_rays(without_uv, views, uv=False)):
        assert lean.uv is None and len(lean) == len(full) > 0
        np.testing.assert_array_equal(lean.directions, full.directions)
        np.testing.assert_array_equal(lean.segment, full.segment)
        np.testing.assert_array_equal(lean.origin, full.origin)


def test_no_masks_then_segments_only_is_byte_identical(reference, nus, store):
    root = nus[0]
    r = rays_cli(store, root)
    assert r.returncode == 0, r.stderr
    assert "the store has no masks yet" in r.stdout and "rays per view mean" in r.stdout
    assert "coverage: " in r.stdout and "(100.0 %)" in r.stdout
    assert digest(store) == reference["plain_digest"]
    r = cli("inspect", store)
    assert re.search(r"rays\s+12 rows\s+complete 12/12 \(100.0 %\)", r.stdout), r.stdout
    assert "segment ids of finished views: 0 from the store's masks, 12 none" in r.stdout
    again = cli("rays", "--dataset", "nuscenes", "--root", root, "--store", store, "--resume")  # the group's 2/shard
    assert again.returncode == 0 and "0 views processed, 12 skipped" in again.stdout, again.stderr
    assert re.search(r"coverage (\d+)/\1 visible voxels traversed \(100.0 %\)", r.stdout), r.stdout
    g = open_store(store)
    assert not g["rays"]["segment"][...].any() and not g["rays"]["masks_source"][...].any()
    add_masks(store, root)
    r = cli("rays", "--dataset", "nuscenes", "--store", store, "--segments-only")
    assert r.returncode == 0, r.stderr
    assert "12 views filled from masks" in r.stdout
    assert digest(store) == reference["masked_digest"]
    assert store_summary(open_store(store))["groups"]["rays"]["segments"] == {"store_masks": 12, "other_masks": 0,
                                                                             "none": 0}
    s = run_segments_only(store)  # nothing left to do
    assert s["filled"] == 0 and s["unchanged"] == 12 and s["shards_written"] == 0


def test_segments_only_leaves_a_shard_another_process_holds_to_it(reference, nus, store):
    from segprep.errors import SegprepWarning
    from segprep.file_lock import FileLock

    root = nus[0]
    assert rays_cli(store, root).returncode == 0
    add_masks(store, root)
    lock = FileLock(store / ".segprep" / "locks" / "rays.shard-000000.lock")
    assert lock.acquire(exclusive=True, blocking=False)  # as a writer of shard 0 holds it
    try:
        with pytest.warns(SegprepWarning, match="shard 0 .* is being written by pid"):
            s = run_segments_only(store)
    finally:
        lock.release()
    assert s["shards_left_to_others"] == 1 and s["filled"] == 12 - 2 and s["unchanged"] == 0
    assert run_segments_only(store)["filled"] == 2  # the holder let go: done now
    assert digest(store) == reference["masked_digest"]


def test_stride_rays(nus, tmp_path):
    root, calib = nus
    shutil.copytree(calib, tmp_path / "s.zarr")
    r = rays_cli(tmp_path / "s.zarr", root, "--stride", 16)
    assert r.returncode == 0, r.stderr
    g = open_store(tmp_path / "s.zarr")
    rays, views = g["rays"], g["views"]
    assert rays.attrs["parameters"]["mode"] == "stride" and rays.attrs["parameters"]["stride"] == 16
    h, w = views["hw"][0]
    cols, rows = np.arange(7, w, 16) + 0.5, np.arange(7, h, 16) + 0.5
    assert rays.attrs["capacity"] == len(cols) * len(rows)
    reader = open_dataset("nuscenes", root)
    for i in (0, 3):
        b = load_view_rays(rays, i)
        vv, uu = np.meshgrid(rows, cols, indexing="ij")
        np.testing.assert_array_equal(b.uv, np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float32))
        pts = reader.load(reader.scans[int(views["scan_index"][i])]).points.astype(np.float64)
        seen, _ = seen_points(pts, views["K"][i], views["T_lidar_cam"][i], (h, w))
        visible = np.unique(voxel_ids(pts[seen, :3]))
        traversed = np.intersect1d(visible, sample_ids(sample_points(b.origin, b.directions, NEAR, FAR, M)))
        assert b.visible == len(visible) and b.covered == len(traversed) < len(visible)


# ---- bad input: one line, exit code 2, nothing written --------------------------------------

def test_rays_read_the_stores_scans_and_parse_no_dataset_table(reference, nus, store, monkeypatch):
    """rays takes the scans from the store's scans table: nuScenes trainval's JSON tables (~20 s, ~2.3 GiB in
    each of the processes a sharded job starts, benchmarks/bench_index.py) are never parsed; the rays are
    the same bytes."""
    from segprep.datasets.nuscenes import NuScenesReader

    def no_tables(self, *args, **kwargs):
        raise AssertionError("the dataset's tables were read")

    monkeypatch.setattr(NuScenesReader, "_index", no_tables)
    monkeypatch.setattr(NuScenesReader, "_table", no_tables)
    run_rays(store, nus[0], views_per_shard=2)
    assert digest(store) == reference["plain_digest"]


def test_bad_root_without_the_stores_scans_writes_nothing(reference, nus, store, tmp_path):
    """Another dataset root (here: one whose LiDAR files are elsewhere) is refused before the group is created
    or an --overwrite empties it, naming the store's first scan's file."""
    other = tmp_path / "other"
    shutil.copytree(nus[0], other, ignore=shutil.ignore_patterns("*.pcd.bin"))
    done = tmp_path / "done.zarr"
    shutil.copytree(reference["plain"], done)
    first = str(open_store(store)["scans"]["lidar"][0])
    for target, extra in ((store, ()), (done, ("--overwrite",))):
        line = one_error_line(rays_cli(target, other, *extra))
        assert line == (f"error: {other / first}: LiDAR file is missing (a scan of the store: is {other} the "
                        "dataset the store was made from?)")
    assert not (store / "rays").exists() and digest(done) == reference["plain_digest"]
    (other / first).mkdir(parents=True)  # a directory in the file's place
    assert one_error_line(rays_cli(store, other)) == f"error: {other / first}: is a directory, not a file"


def test_a_bad_scan_of_a_later_shard_is_refused_before_an_overwrite_replaces_the_rays(reference, nus, tmp_path):
    """Every scan the run reads is checked (its size, no read) before the group is created or replaced: a scan
    truncated since calib, in the last shard, leaves a finished group whole."""
    root = tmp_path / "root"
    shutil.copytree(nus[0], root)
    done = tmp_path / "done.zarr"
    shutil.copytree(reference["plain"], done)
    last = root / str(open_store(done)["scans"]["lidar"][-1])
    os.truncate(last, last.stat().st_size - 20)
    for extra in (("--overwrite",), ("--overwrite", "--stride", 8), ("--overwrite", "--shard", "1/2")):
        line = one_error_line(rays_cli(done, root, *extra))
        assert line.startswith(f"error: {last}: ") and "the store's scans table says" in line, line
        assert digest(done) == reference["plain_digest"]
    # a resume of the finished group reads no scan, so it is not stopped by it
    assert rays_cli(done, root, "--resume").returncode == 0 and digest(done) == reference["plain_digest"]


def test_bad_store_without_views(nus, store):
    shutil.rmtree(store / "views")
    line = one_error_line(rays_cli(store, nus[0]))
    assert str(store) in line and "views" in line
    assert not (store / "rays").exists()


def test_bad_masks_of_another_dataset(nus, kitti, store, tmp_path):
    shutil.copytree(kitti[1], tmp_path / "k.zarr")
    add_masks(tmp_path / "k.zarr", kitti[0], per_shard=1)
    shutil.copytree(tmp_path / "k.zarr" / "masks", store / "masks")
    line = one_error_line(rays_cli(store, nus[0]))
    assert line == (f"error: {store / 'masks'}: was computed for other views than the store's (another dataset, split "
                    "or calibration); recompute it with `segprep masks --overwrite`")
    assert not (store / "rays").exists()


def _edit_rays_attrs(**changes):
    def edit(rays):
        attrs = dict(rays.attrs)
        for k, v in changes.items():
            if k in attrs:
                attrs[k] = v
            else:
                attrs["parameters"] = {**attrs["parameters"], k: v}
        rays.attrs.update(attrs)
    return edit


def _edit_rays_row(array: str, value):
    def edit(rays):
        rows = rays[array][...]
        rows[0] = value(rows[0])
        rays[array][...] = rows
    return edit


def _edit_rays_count(value):
    return _edit_rays_row("count", lambda _: value)


@pytest.mark.parametrize("edit, problem, at", [
    (_edit_rays_attrs(samples=10**9), r"rays/attributes/parameters/samples: 1000000000 is greater than the maximum",
     "open"),
    (_edit_rays_attrs(far=1.0), r"rays: parameters: need 0 <= near < far, got near=2.3, far=1.0", "open"),
    (_edit_rays_attrs(far=float("nan")), r"rays: parameters: need 0 <= near < far, got near=2.3, far=nan", "open"),
    (_edit_rays_attrs(range=[0, 3.2, -4, 50, -3.2, 2]), r"rays: parameters: grid range needs finite min < max", "open"),
    (_edit_rays_attrs(capacity=12), r"rays/uv: is \[12, \d+, 2\], its group's attributes and the views' image "
                                    r"sizes give \[12, 12, 2\]", "open"),
    (_edit_rays_count(40000), r"rays: view 0: count 40000 outside 0\.\.\d+ \(the group's capacity\)", "read"),
    (_edit_rays_count(-5), r"rays: view 0: count -5 outside 0\.\.\d+", "read"),
    (_edit_rays_row("direction", lambda d: np.where(np.arange(len(d))[:, None] == 3, 0.0, d)),
     r"rays: view 0 has a direction that is not a unit vector", "read"),
    (_edit_rays_row("direction", lambda d: np.where(np.arange(len(d))[:, None] == 3, np.nan, d)),
     r"rays: view 0 has a direction that is not a unit vector", "read"),
    (_edit_rays_row("origin", lambda o: o * np.inf), r"rays: view 0 has a non-finite origin", "read"),
], ids=["samples huge", "far below near", "far nan", "range inverted", "capacity", "count above", "count negative",
        "zero direction", "nan direction", "inf origin"])
def test_rays_that_an_edit_made_unusable_are_refused_naming_the_group(reference, tmp_path, edit, problem, at):
    """Parameters the rays cannot have been computed with (training would hold rays x 10^9 samples), arrays not of
    the capacity's shape, a count that would read fill values as rays: one error naming the group, not a crash or
    a silent run on fill values."""
    store = tmp_path / "s.zarr"
    shutil.copytree(reference["plain"], store)
    edit(zarr.open_group(str(store / "rays"), mode="r+"))
    with pytest.raises(InputError, match=problem):
        top = open_store(store, reads=("rays",))
        assert at == "read", "opened"
        load_view_rays(top["rays"], 0)


@pytest.mark.parametrize("group, store_masks", [("masks", False), ("rays", False), ("rays", True)])
def test_a_resume_of_a_group_made_for_other_views_says_so(nus, kitti, store, tmp_path, group, store_masks):
    """--resume on a group copied from a store of other views (2 KITTI views here, 12 in the store) is refused as
    such: before, the resumed rows were matched against the group's `done` (a numpy broadcast error, exit 1), or,
    beside the store's own masks, the rays' segment ids were said to be stale."""
    foreign = tmp_path / "k.zarr"
    shutil.copytree(kitti[1], foreign)
    add_masks(foreign, kitti[0], per_shard=1)
    if group == "rays":
        run_rays(foreign, kitti[0], views_per_shard=1)
    if store_masks:
        add_masks(store, nus[0])
    shutil.copytree(foreign / group, store / group)
    before = digest(store, group)
    args = (["masks", "--dataset", "nuscenes", "--root", nus[0], "--store", store, "--generator", "slic"]
            if group == "masks" else ["rays", "--dataset", "nuscenes", "--root", nus[0], "--store", store])
    line = one_error_line(cli(*args, "--resume"))
    assert line.startswith(f"error: {store / group}: was computed for other views than the store's (another "
                           "dataset, split or calibration)"), line
    assert digest(store, group) == before


@pytest.mark.parametrize("when", ["while the scans are checked", "before the lock directory is made",
                                  "between the group's creation and its lock",
                                  "between the group's creation and its lock, into a store with locks"])
def test_a_store_replaced_while_the_job_starts_is_refused(nus, store, tmp_path, monkeypatch, when):
    """A `calib --overwrite` swap before the rays group's locks keep it off (the job has read the old store's
    views and calibration): refused, naming the store, wherever it lands; nothing is written into the store now
    at the path (a lock file at most), and the rerun works."""
    import segprep.rays.run as rays_run
    import segprep.store.sharded as sharded

    other = tmp_path / "other.zarr"
    shutil.copytree(store, other)
    if when.endswith("with locks"):  # a store jobs ran on: the job's use lock is taken, then the check refuses
        (other / ".segprep" / "locks").mkdir(parents=True)
    before = tree_digest(other)

    def replace():
        os.rename(store, tmp_path / "old.zarr")
        os.rename(other, store)

    def then_replace(function):
        return lambda *a, **k: (function(*a, **k), replace())[0]

    if when == "while the scans are checked":
        monkeypatch.setattr(rays_run, "rows_to_compute", then_replace(rays_run.rows_to_compute))
    elif when == "before the lock directory is made":
        monkeypatch.setattr(sharded, "_lock_dir", lambda s, real=sharded._lock_dir: (replace(), real(s))[1])
    else:
        monkeypatch.setattr(sharded.ShardedGroup, "_create", staticmethod(then_replace(sharded.ShardedGroup._create)))
    with pytest.raises(InputError, match=r"s.zarr: was replaced \(a `segprep calib --overwrite`\?\) while this job "
                                         r"read it, before it began to write: rerun the job on the new store"):
        run_rays(store, nus[0], views_per_shard=2)
    monkeypatch.undo()
    assert tree_digest(store) == before and not (store / "rays").exists()
    run_rays(store, nus[0], views_per_shard=2)
    assert open_store(store)["rays"]["done"][...].all()


def test_bad_masks_with_other_parameters(nus, store):
    root = nus[0]
    add_masks(store, root)
    assert rays_cli(store, root, "--shard", "0/2").returncode == 0
    before = digest(store)
    add_masks(store, root, n_segments=100, mode="overwrite")
    line = one_error_line(rays_cli(store, root, "--resume"))
    assert "finished views hold segment ids of other masks (another generator or parameters)" in line
    assert digest(store) == before
    seg = store_summary(open_store(store))["groups"]["rays"]["segments"]  # inspect tells them stale too
    assert seg == {"store_masks": 0, "other_masks": 6, "none": 0}
    assert "6 of other masks (stale: refill them with `segprep rays --segments-only`)" in cli("inspect", store).stdout


def test_bad_views_whose_size_disagrees_with_the_masks(nus, store):
    root = nus[0]
    add_masks(store, root)
    views = zarr.open_group(str(store / "views"), mode="r+")
    hw = views["hw"][...]
    hw[0] = hw[0] - 1  # one image "changed size" since the masks were made
    views["hw"][...] = hw
    line = one_error_line(rays_cli(store, root))
    assert line.startswith(f"error: {store / 'masks'}: was computed for other views than the store's"), line
    hw[:] = hw[1] // 2  # every image is smaller: the mask maps have the wrong size
    views["hw"][...] = hw
    assert one_error_line(rays_cli(store, root)) == line
    assert not (store / "rays").exists()


def test_bad_options(nus, store):
    root = nus[0]
    r = rays_cli(store, root, "--min-cover", "--stride", 4)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "not both" in r.stderr
    line = one_error_line(cli("rays", "--dataset", "nuscenes", "--store", store, "--segments-only"))
    assert line == f"error: {store}: has no rays group (run `segprep rays` first)"
    for extra in (("--samples", 458), ("--near", 2.3), ("--far", 40), ("--root", root)):  # would be ignored
        r = cli("rays", "--dataset", "nuscenes", "--store", store, "--segments-only", *extra)
        assert r.returncode == 2 and "--segments-only keeps the rays as they are" in r.stderr, r.stderr
    for kwargs, problem in (({"near": 60.0}, "need 0 <= near < far"),
                            ({"samples": 1}, "need 2 to 10000 samples per ray, got 1"),
                            ({"samples": 10001}, "need 2 to 10000 samples"),
                            ({"method": "stride", "stride": 0}, "positive pixel step")):
        with pytest.raises(InputError, match=problem):
            run_rays(store, root, **kwargs)
    with pytest.raises(InputError, match="store holds dataset 'nuscenes', not 'semantickitti'"):
        run_rays(store, root, dataset="semantickitti")
    with pytest.raises(InputError, match="does not exist"):
        run_rays(store, store)  # not a dataset root
    with pytest.raises(InputError, match=r"--stride 100000 leaves no pixel of view \d+'s 400 x 225 image"):
        run_rays(store, root, method="stride", stride=100000)
    assert not (store / "rays").exists()
    # sampling the user chose too coarse for the voxels: one line, exit 2. Samples 2.5 m apart fail on the first view,
    # which is tried before the group is created or replaced: an --overwrite keeps the old group. (45-50 m: few
    # visible voxels, a quick test; --samples 3 over the whole range takes a minute to find no ray for them.)
    coarse = ("--near", 45, "--far", 50, "--samples", 3)
    line = one_error_line(rays_cli(store, root, *coarse))
    assert "cannot be traversed by any ray of the image" in line and "(2.5 m apart) miss it; sample the voxels" in line
    assert not (store / "rays").exists()
    assert rays_cli(store, root).returncode == 0
    before = digest(store)
    assert "(2.5 m apart) miss it" in one_error_line(rays_cli(store, root, *coarse, "--overwrite"))
    assert digest(store) == before
    # --resume with them: the group's other parameters are the problem, not the sampling
    assert one_error_line(rays_cli(store, root, *coarse, "--resume")) == (
        f"error: {store / 'rays'}: was made with near=2.3, this run has near=45.0; run with the same parameters to "
        "continue it, or use --overwrite to recompute it")
    assert digest(store) == before
    # a grid finer than the samples can reach (cells 0.05 m thick, samples 0.1 m apart): the same, before the
    # group is replaced
    line = one_error_line(rays_cli(store, root, "--grid", "960,720,80", "--overwrite"))
    assert "cannot be traversed by any ray of the image" in line and "or use a coarser --grid" in line
    assert digest(store) == before
    # samples beyond the grid, where only a few clipped voxels of some views are missed: found at that view
    line = one_error_line(rays_cli(store, root, "--near", 60, "--far", 70, "--overwrite"))
    assert "cannot be traversed by any ray of the image" in line and "miss it; sample the voxels' range" in line


# ---- sharding, interruption, determinism ----------------------------------------------------

def test_two_shards_at_once_equal_one_process(reference, nus, store):
    procs = [rays_cli(store, nus[0], "--shard", f"{k}/2", wait=False) for k in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    assert digest(store) == reference["plain_digest"] and not temp_files(store)


def test_masks_are_not_replaced_under_a_running_rays_job(nus, store):
    root = nus[0]
    add_masks(store, root)
    p = rays_cli(store, root, env={"SEGPREP_RAYS_SHARD_DELAY": "1"}, wait=False)
    t0 = time.monotonic()
    while not (store / "rays" / "done" / "c" / "0").exists():  # the job is at work, copying segment ids
        assert p.poll() is None, p.communicate()
        assert time.monotonic() - t0 < 60
        time.sleep(0.01)
    with pytest.raises(InputError, match="is in use by another segprep process"):
        add_masks(store, root, n_segments=100, mode="overwrite")
    _, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    add_masks(store, root, n_segments=100, mode="overwrite")  # the job is over: replaced now


def _stop_at_call(monkeypatch, module, name, k, error):
    """Make module.name raise `error` on its k-th call (as a signal handler or bad input would)."""
    calls, real = [], getattr(module, name)

    def stopping(*args, **kw):
        calls.append(1)
        if len(calls) == k:
            raise error
        return real(*args, **kw)

    monkeypatch.setattr(module, name, stopping)


def test_a_stop_mid_shard_keeps_the_views_that_shard_finished(nus, store, monkeypatch):
    """A scheduler's SIGTERM during view 9 (shard 1 of views 6-11): views 0-8 are kept. The masks are then
    replaced: --segments-only refills the 9 finished views (shard 1's 3 others are not computed), --resume
    computes those 3, and the store is the uninterrupted one computed on the new masks."""
    import segprep.rays.run as rays_run
    from segprep.interrupts import Stopped

    root = nus[0]
    ref = store.parent / "ref.zarr"
    shutil.copytree(store, ref)
    add_masks(ref, root, n_segments=100)
    run_rays(ref, root, views_per_shard=6)
    add_masks(store, root)
    _stop_at_call(monkeypatch, rays_run, "min_cover", 10, Stopped(signal.SIGTERM))
    with pytest.raises(Stopped):
        run_rays(store, root, views_per_shard=6)
    monkeypatch.undo()
    assert zarr.open_group(str(store / "rays"), mode="r")["done"][...].tolist() == [True] * 9 + [False] * 3
    add_masks(store, root, n_segments=100, mode="overwrite")
    with pytest.raises(InputError, match="segments-only"):  # finished views with the old masks' segment ids
        run_rays(store, root, mode="resume")
    s = run_segments_only(store)
    assert (s["filled"], s["not_computed"], s["shards_written"]) == (9, 3, 2)
    s = run_rays(store, root, mode="resume")
    assert (s["processed"], s["skipped"]) == (3, 9)
    assert digest(store) == digest(ref) and not temp_files(store)


def test_sigkill_then_resume_is_byte_identical(reference, nus, store):
    p = rays_cli(store, nus[0], env={"SEGPREP_RAYS_SHARD_DELAY": "0.5"}, wait=False)
    flag = store / "rays" / "done" / "c" / "1"
    t0 = time.monotonic()
    while not flag.exists():
        assert p.poll() is None, p.communicate()
        assert time.monotonic() - t0 < 60
        time.sleep(0.01)
    p.send_signal(signal.SIGKILL)
    p.wait()
    done = zarr.open_group(str(store / "rays"), mode="r")["done"][...]
    assert 4 <= done.sum() < 12
    r = rays_cli(store, nus[0], "--resume")
    assert r.returncode == 0, r.stderr
    assert f"{12 - done.sum()} views processed, {done.sum()} skipped" in r.stdout
    assert digest(store) == reference["plain_digest"] and not temp_files(store)
    r = rays_cli(store, nus[0])
    assert "already exists (use --resume" in one_error_line(r)
    line = one_error_line(rays_cli(store, nus[0], "--resume", "--near", 3))  # other ray parameters
    assert line.endswith("rays: was made with near=2.3, this run has near=3.0; run with the same parameters to "
                         "continue it, or use --overwrite to recompute it")
    assert digest(store) == reference["plain_digest"]


# ---- parallax report ------------------------------------------------------------------------

def test_parallax_report(nus, kitti):
    from segprep.parallax import camera_summary, parallax_report

    rep = parallax_report(nus[1], nus[0])
    assert len(rep["camera"]) == 12
    assert ((rep["dt_us"] >= 0) & (rep["dt_us"] <= 45_000)).all() and rep["dt_us"].max() > 20_000
    speed = rep["displacement_m"][rep["dt_us"] > 5000] / (rep["dt_us"][rep["dt_us"] > 5000] * 1e-6)
    assert ((speed > 5) & (speed < 20)).all()  # the synthetic ego drives at about 10 m/s
    assert (rep["shift_px"] > 0).all() and (rep["points"] > 100).all()
    rows = camera_summary(rep)
    assert [r["camera"] for r in rows][:2] == ["CAM_FRONT_LEFT", "CAM_FRONT"] and len(rows) == 6
    rep = parallax_report(kitti[1], kitti[0])
    assert (rep["dt_us"] == 0).all() and (rep["displacement_m"] == 0).all() and (rep["shift_px"] == 0).all()
    r = cli("parallax", "--dataset", "nuscenes", "--root", nus[0], "--store", nus[1], "--summary-only")
    assert r.returncode == 0, r.stderr
    assert "CAM_BACK" in r.stdout and "shift median (px)" in r.stdout
    import json

    for extra, keys in ((), ["cameras", "views"]), (("--summary-only",), ["cameras"]):
        r = cli("parallax", "--dataset", "nuscenes", "--root", nus[0], "--store", nus[1], "--json", *extra)
        assert r.returncode == 0, r.stderr
        doc = json.loads(r.stdout)
        assert sorted(doc) == keys and len(doc["cameras"]) == 6 and len(doc.get("views", [None] * 12)) == 12
    # a range no point lies in: no shift, null in strict JSON (not NaN)
    r = cli("parallax", "--dataset", "nuscenes", "--root", nus[0], "--store", nus[1], "--json", "--far", 2.31)
    doc = json.loads(r.stdout, parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    assert r.returncode == 0 and {v["shift_px"] for v in doc["views"]} == {None}
    assert {c["shift_px_median"] for c in doc["cameras"]} == {None} and doc["views"][0]["points"] == 0
    for near, far in ((50, 2), (-5, 10), (2, "nan")):
        line = one_error_line(cli("parallax", "--dataset", "nuscenes", "--root", nus[0], "--store", nus[1],
                                  "--near", near, "--far", far))
        assert line == f"error: need 0 <= near < far, got near={float(near)}, far={float(far)}", line


def test_distance_bounds_are_the_cells_exact_distance_range():
    """distance_bounds against a dense lattice of each cell: every lattice distance inside the bounds, and the
    bounds attained up to the lattice spacing (cells of the nuScenes grid, near and far, across phi = +-pi)."""
    from segprep.rays.cover import distance_bounds
    from segprep.voxel_grid import cylindrical_to_cartesian

    grid = VoxelGrid.preset("nuscenes")
    rng = np.random.default_rng(0)
    idx = np.stack([rng.integers(0, 240, 300), rng.integers(0, 180, 300), rng.integers(0, 20, 300)], 1)
    idx[:20, 0] = rng.integers(0, 12, 20)  # cells around the camera: the nearest point is inside a face
    idx[20:30, 1] = [0, 179] * 5  # at the phi seam
    lo, hi = grid.voxel_bounds(idx)
    f = np.linspace(0, 1, 21)
    lattice = np.stack(np.meshgrid(f, f, f, indexing="ij"), -1).reshape(-1, 3)
    for origin in (np.array([1.2, -0.4, -0.3]), np.array([-0.9, 0.1, 0.5]), np.zeros(3)):
        d_min, d_max = distance_bounds(origin, lo, hi)
        pts = cylindrical_to_cartesian(lo[:, None] + lattice[None] * (hi - lo)[:, None])
        d = np.linalg.norm(pts - origin, axis=-1)
        assert np.all(d >= d_min[:, None] - 1e-9) and np.all(d <= d_max[:, None] + 1e-9)
        spacing = np.linalg.norm((hi - lo) * [1, 50, 1], axis=1) / 20  # a lattice step, phi as arc at 50 m
        assert np.all(d.min(1) - d_min <= spacing) and np.all(d_max - d.max(1) <= spacing)
    # a phi bin as wide as the circle (--grid N,2,M): the nearest point may lie half a turn from the cell's start
    wide = VoxelGrid((10, 2, 4), (0.0, -np.pi, -4.0), (50.0, np.pi, 2.0))
    lo, hi = wide.voxel_bounds(np.array([[0, 0, 1], [3, 0, 2]]))
    origin = np.array([0.0, 1.5, -0.2])
    d_min, d_max = distance_bounds(origin, lo, hi)
    d = np.linalg.norm(cylindrical_to_cartesian(lo[:, None] + lattice[None] * (hi - lo)[:, None]) - origin, axis=-1)
    assert np.all(d >= d_min[:, None] - 1e-9) and np.all(d <= d_max[:, None] + 1e-9)
