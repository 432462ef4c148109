"""The synthetic world: exact ray casting, render/cast agreement, LiDAR on surfaces, ego drive, scene layout."""

from __future__ import annotations

import numpy as np
import pytest

from segprep.geometry import (
    invert_T,
    make_T,
    project,
    rot_z,
    transform_points,
)
from segprep.labels import SYNTH_MATERIALS
from segprep.rays.bundle import pixel_directions
from segprep.synth.raycast import Caster
from segprep.synth.scene import EGO_D, KERB_D, KERB_H, ROAD_HALF, Road, Scene, _Builder
from segprep.synth.world import World

M = {m: i for i, m in enumerate(SYNTH_MATERIALS)}
R_EGO_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera looking along ego +x
NUSC_BEAMS = np.linspace(-30.0, 10.0, 32)
THINGS = ("car", "truck", "pedestrian", "pole", "traffic_sign", "traffic_cone", "barrier")


@pytest.fixture(scope="module")
def world():
    return World(seed=3, duration_s=20.0)


def _camera(world, t_s=4.0, yaw=0.0, scale=0.1):
    K = np.array([[1266.0, 0.0, 816.0], [0.0, 1266.0, 491.0], [0.0, 0.0, 1.0]])
    K[:2] *= scale
    T = world.ego_pose(t_s) @ make_T(rot_z(yaw) @ R_EGO_CAM, [1.5, 0.0, 1.6])
    return T, K, int(900 * scale), int(1600 * scale)


def _lidar_pose(world, t_s):
    return world.ego_pose(t_s) @ make_T(np.eye(3), [0.9, 0.0, 1.84])


# --- exact intersections on a hand-made scene ------------------------------------------
@pytest.fixture(scope="module")
def toy():
    """A straight-ish road (huge radius) with a yawed box, a cylinder, a cone and a sphere."""
    road = Road(1e6)
    b = _Builder(road)
    grey = (0.5, 0.5, 0.5)
    b.add("car", 20.0, 0.0, 0.0, np.pi / 6, [("box", (0, 0, 0), (4.0, 2.0, 1.5), grey)])
    b.add("pole", 40.0, 0.0, 0.0, 0.0, [("frustum", (0, 0, 0), (5.0, 0.5, 0.5), grey)])
    b.add("traffic_cone", 60.0, 0.0, 0.0, 0.0, [("frustum", (0, 0, 0), (1.0, 0.5, 0.0001), grey)])
    b.add("vegetation", 80.0, 0.0, 3.0, 0.0, [("ellipsoid", (0, 0, 0), (2.0, 2.0), grey)])
    empty = np.zeros((0, 2))
    return Caster(Scene(road, b.build(), b.instances, {1: empty, -1: empty}))


def _cast(caster, o, d):
    o, d = np.atleast_2d(np.asarray(o, float)), np.atleast_2d(np.asarray(d, float))
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    t, prim, face = caster.cast(o, d)
    surf = caster.resolve(tuple(o.T), *d.T, t, prim, face)
    return t, surf.material, surf.instance, np.column_stack(surf.normal)


def test_cast_box_faces(toy):
    box = toy.scene.instances[0]  # 4 x 2 x 1.5, yawed ~30 deg
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    n_side = np.array([s, -c, 0.0])  # the box's local -y in the world
    t, mat, inst, nrm = _cast(toy, box.center + 5.0 * n_side, -n_side)
    assert t[0] == pytest.approx(4.0, abs=1e-9)
    np.testing.assert_allclose(nrm[0], n_side, atol=1e-12)
    assert mat[0] == M["car"] and inst[0] == 1
    n_end = np.array([c, s, 0.0])  # local +x, hit off-centre and obliquely
    o = box.center + 10.0 * n_end + 0.3 * np.array([-s, c, 0.0])
    t, _, _, nrm = _cast(toy, o, -n_end - 0.1 * np.array([-s, c, 0.0]))
    assert t[0] == pytest.approx(8.0 * np.sqrt(1.01), abs=1e-9) and np.allclose(nrm[0], n_end)
    t, _, _, nrm = _cast(toy, box.center + [0.2, 0.1, 10.0], [0, 0, -1])
    assert t[0] == pytest.approx(10.0 - 0.75) and np.allclose(nrm[0], [0, 0, 1])


def test_cast_cylinder_cone_sphere(toy):
    pole, cone, ball = (toy.scene.instances[k].center for k in (1, 2, 3))
    t, mat, inst, nrm = _cast(toy, [pole + [-10.0, 0, 0], pole + [0, 0, 6.5], ball + [-10.0, 0, 0]],
                              [[1, 0, 0], [0, 0, -1], [1, 0, 0]])
    np.testing.assert_allclose(t, [10.0 - 0.5, 4.0, 10.0 - 2.0], atol=1e-9)
    np.testing.assert_allclose(nrm, [[-1, 0, 0], [0, 0, 1], [-1, 0, 0]], atol=1e-12)
    assert list(mat) == [M["pole"], M["pole"], M["vegetation"]] and list(inst) == [2, 2, 4]
    # cone (r 0.5 at its base to ~0 at 1 m): a horizontal ray at mid-height meets it at radius ~0.25
    t, _, inst, nrm = _cast(toy, cone + [-10.0, 0, 0], [1, 0, 0])
    assert inst[0] == 3 and t[0] == pytest.approx(10.0 - 0.25, abs=1e-4)
    np.testing.assert_allclose(nrm[0], np.array([-1, 0, 0.5]) / np.sqrt(1.25), atol=1e-4)
    # sphere hit off-centre: normal = (p - c) / r
    t, _, _, nrm = _cast(toy, ball + [-10.0, 1.0, 0.0], [1, 0, 0])
    assert t[0] == pytest.approx(10.0 - np.sqrt(3.0))
    np.testing.assert_allclose(nrm[0], [-np.sqrt(3) / 2, 0.5, 0.0], atol=1e-12)


def test_cast_ground_kerb_and_misses(toy):
    t, mat, inst, nrm = _cast(toy, [[5.0, 1.0, 2.0], [5.0, 8.0, 2.0], [5.0, 0.0, 0.05], [5.0, 0.0, 2.0], [5.0, 0.0, 2.0]],
                              [[0, 0, -1], [0, 0, -1], [0, 1, 0], [0, 0, 1], [0, 1, 0.01]])
    np.testing.assert_allclose(t[:3], [2.0, 2.0 - KERB_H, KERB_D], atol=1e-4)
    assert list(mat[:3]) == [M["road"], M["sidewalk"], M["sidewalk"]]
    np.testing.assert_allclose(nrm[:3], [[0, 0, 1], [0, 0, 1], [0, -1, 0]], atol=1e-4)
    assert np.all(np.isinf(t[3:])) and np.all(mat[3:] == -1) and np.all(inst == 0) and np.all(nrm[3:] == 0)


def test_cast_multi_origin_matches_single_origin(world):
    rng = np.random.default_rng(0)
    T = _lidar_pose(world, 3.0)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    single = world.cast(np.broadcast_to(T[:3, 3], d.shape), d)
    # 100 distinct origins along each ray (start 0.5 m before the shared one) take the brute-force path
    o = T[:3, 3] - 0.5 * d
    many = world.cast(o, d)
    np.testing.assert_allclose(many.t - 0.5, single.t, atol=1e-9)
    assert np.array_equal(many.material, single.material) and np.array_equal(many.instance, single.instance)


# --- the generated world -------------------------------------------------------------------
def test_render_agrees_with_cast(world):
    T, K, h, w = _camera(world, yaw=0.6)
    img = world.render(T, K, h, w)
    jj, ii = np.mgrid[0:h, 0:w]
    d = pixel_directions(K, T, np.column_stack([ii.ravel() + 0.5, jj.ravel() + 0.5]))
    o = np.broadcast_to(T[:3, 3], d.shape)
    hits = world.cast(o, d)
    assert np.mean(img["material"].ravel() == hits.material) > 0.995
    assert np.mean(img["instance"].ravel() == hits.instance) > 0.995
    z = hits.t * (d @ T[:3, 2])  # z-depth of the cast hits
    both = np.isfinite(hits.t) & (img["depth"].ravel() > 0)
    np.testing.assert_allclose(img["depth"].ravel()[both], z[both], rtol=1e-5)
    assert np.array_equal(img["depth"].ravel() == 0, hits.material == -1)
    assert len(set(np.unique(img["material"])) - {-1}) >= 8
    assert img["rgb"].shape == (h, w, 3) and img["rgb"].dtype == np.uint8
    assert img["depth"].dtype == np.float32 and img["material"].dtype == np.int16 and img["instance"].dtype == np.int32


def test_render_deterministic(world):
    T, K, h, w = _camera(world, t_s=7.0, scale=0.08)
    a, b = world.render(T, K, h, w), World(seed=3, duration_s=20.0).render(T, K, h, w)
    for k in a:
        assert np.array_equal(a[k], b[k])
    c = World(seed=4, duration_s=20.0).render(T, K, h, w)
    assert not np.array_equal(a["rgb"], c["rgb"]) and not np.array_equal(a["material"], c["material"])


def test_lidar_points_lie_on_surfaces(world):
    T = _lidar_pose(world, 6.0)
    scan = world.lidar_scan(T, NUSC_BEAMS, 360, 70.0)
    p = scan["points"]
    r = np.linalg.norm(p, axis=1)
    assert np.all((r > 1.0) & (r < 70.0))
    pw = transform_points(T, p)
    d = (pw - T[:3, 3]) / r[:, None]
    hits = world.cast(np.broadcast_to(T[:3, 3], d.shape), d)
    same = hits.material == scan["material"]
    assert same.mean() > 0.995
    np.testing.assert_allclose(hits.t[same], r[same], rtol=1e-9)
    assert np.mean(hits.instance == scan["instance"]) > 0.995
    i = scan["intensity"]
    assert i.dtype == np.float64 and np.all((i >= 0) & (i <= 1)) and i.std() > 0.02
    assert scan["ring"].dtype == np.int32 and scan["ring"].min() == 0 and scan["ring"].max() == 31
    # azimuth-major order, starting at lidar +x and turning counter-clockwise
    az = np.unwrap(np.arctan2(p[:, 1], p[:, 0]))
    assert abs(az[0]) < 0.02 and np.all(np.diff(az) > -1e-9)


def test_lidar_deterministic_and_point_counts(world):
    T = _lidar_pose(world, 2.0)
    a = world.lidar_scan(T, NUSC_BEAMS, 1090, 70.0)
    b = world.lidar_scan(T, NUSC_BEAMS, 1090, 70.0)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert 0.75 * 34000 < len(a["points"]) < 1.25 * 34000
    kitti = world.lidar_scan(world.ego_pose(2.0) @ make_T(np.eye(3), [0.8, 0.0, 1.73]),
                             np.linspace(-25.0, 3.0, 64), 2000, 120.0)
    assert 0.75 * 120000 < len(kitti["points"]) < 1.25 * 120000


@pytest.mark.parametrize("t_s", [0.0, 7.3, 13.1, 20.0])
def test_lidar_class_coverage(world, t_s):
    scan = world.lidar_scan(_lidar_pose(world, t_s), NUSC_BEAMS, 1090, 70.0)
    names = {SYNTH_MATERIALS[m] for m in np.unique(scan["material"])}
    assert len(names) >= 10
    assert set(THINGS) <= names


def test_ego_pose_drives_the_lane(world):
    ts = np.linspace(0.0, 20.0, 21)
    poses = np.stack([world.ego_pose(t) for t in ts])
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    np.testing.assert_allclose(step, 10.0, rtol=1e-4)  # chords of a gentle arc at 10 m/s
    yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    assert np.all(np.diff(yaw) > 0.01)  # left curve: yaw rate ~ v / R
    assert np.allclose(poses[:, 2, 3], 0.0) and np.allclose(poses[:, :3, 2], [0, 0, 1])
    _, d = world.road.to_sd(poses[:, 0, 3], poses[:, 1, 3])
    np.testing.assert_allclose(d, EGO_D, atol=1e-9)
    down = world.cast(poses[:, :3, 3] + [0, 0, 3.0], np.tile([0.0, 0.0, -1.0], (len(ts), 1)))
    assert np.all(down.material == M["road"]) and np.allclose(down.t, 3.0)


def _instance_sd_boxes(world):
    """(N, 6) (s0, s1, d0, d1, z0, z1) road-coordinate bounds of every instance box."""
    out = []
    for inst in world.instances:
        w, ln, h = inst.size
        c, s = np.cos(inst.yaw), np.sin(inst.yaw)
        loc = np.array([[a * ln / 2, b * w / 2] for a in (-1, 1) for b in (-1, 1)])
        xy = inst.center[:2] + loc @ np.array([[c, s], [-s, c]])
        ss, dd = world.road.to_sd(xy[:, 0], xy[:, 1])
        out.append([ss.min(), ss.max(), dd.min(), dd.max(), inst.center[2] - h / 2, inst.center[2] + h / 2])
    return np.array(out)


def test_instances_do_not_overlap_and_keep_the_ego_lane_free(world):
    assert [i.id for i in world.instances] == list(range(1, len(world.instances) + 1))
    box = _instance_sd_boxes(world)
    assert np.all((box[:, 3] < -ROAD_HALF) | (box[:, 2] > 0.0))  # nothing in the ego (right) lane
    lo, hi = box[:, 0::2], box[:, 1::2]
    overlap = np.all((lo[:, None] < hi[None] - 1e-3) & (lo[None] < hi[:, None] - 1e-3), axis=2)
    np.fill_diagonal(overlap, False)
    mats = np.array([i.material for i in world.instances])
    xy = np.array([i.center[:2] for i in world.instances])
    plant = np.isin(mats, ["trunk", "vegetation"])
    same_tree = plant[:, None] & plant[None] & (np.linalg.norm(xy[:, None] - xy[None], axis=2) < 1e-6)  # trunk in crown
    bad = np.argwhere(overlap & ~same_tree)
    assert len(bad) == 0, [(world.instances[a].material, world.instances[b].material) for a, b in bad[:5]]


def test_every_ego_position_has_every_class_nearby(world):
    centers = np.array([i.center for i in world.instances])
    mats = np.array([i.material for i in world.instances])
    for t in np.linspace(0.0, 20.0, 41):
        p = world.ego_pose(t)[:3, 3]
        near = set(mats[np.linalg.norm(centers[:, :2] - p[:2], axis=1) < 40.0])
        assert set(THINGS) | {"vegetation", "building"} <= near, (t, set(THINGS) - near)


def test_instance_boxes_contain_their_points(world):
    T = _lidar_pose(world, 9.0)
    scan = world.lidar_scan(T, NUSC_BEAMS, 1090, 70.0)
    pw = transform_points(T, scan["points"])
    for iid in np.unique(scan["instance"][scan["instance"] > 0]):
        inst = world.instances[iid - 1]
        sel = scan["instance"] == iid
        assert np.all(scan["material"][sel] == M[inst.material])
        v = pw[sel] - inst.center
        c, s = np.cos(inst.yaw), np.sin(inst.yaw)
        local = np.column_stack([c * v[:, 0] + s * v[:, 1], c * v[:, 1] - s * v[:, 0], v[:, 2]])
        half = np.array([inst.size[1], inst.size[0], inst.size[2]]) / 2
        assert np.all(np.abs(local) <= half + 1e-6), inst


def test_lidar_projects_onto_same_class_pixels(world):
    """Parallax from a 0.7 m baseline and 45 ms of ego motion: visible points keep their class."""
    T_l = _lidar_pose(world, 5.0)
    scan = world.lidar_scan(T_l, NUSC_BEAMS, 1090, 70.0)
    pw = transform_points(T_l, scan["points"])
    for yaw in (0.0, 1.0, np.pi):
        T_c, K, h, w = _camera(world, t_s=5.045, yaw=yaw, scale=0.25)
        img = world.render(T_c, K, h, w)
        uv, z = project(K, transform_points(invert_T(T_c), pw))
        ok = (z > 0.5) & np.all((uv >= 0) & (uv < [w, h]), axis=1)
        i, j = np.floor(uv[ok]).astype(int).T
        visible = np.abs(img["depth"][j, i] - z[ok]) < 0.05 * z[ok] + 0.1  # not occluded from the camera
        assert ok.sum() > 1000 and visible.mean() > 0.9
        assert np.mean(img["material"][j, i][visible] == scan["material"][ok][visible]) > 0.98


def test_empty_outputs_keep_their_shapes_and_dtypes(world):
    scan = world.lidar_scan(_lidar_pose(world, 1.0), NUSC_BEAMS, 90, 1.0)  # nothing within 1 m
    assert scan["points"].shape == (0, 3) and scan["intensity"].shape == (0,)
    assert scan["ring"].dtype == np.int32 and scan["material"].dtype == np.int16 and scan["instance"].dtype == np.int32
    T, K, h, w = _camera(world, scale=0.05)
    up = T @ make_T(np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]), [0, 0, 0])  # looking straight up: all sky
    img = world.render(up, K, h, w)
    assert np.all(img["material"] == -1) and np.all(img["depth"] == 0) and np.all(img["instance"] == 0)
    hits = world.cast(np.zeros((0, 3)), np.zeros((0, 3)))
    assert hits.t.shape == (0,) and hits.normal.shape == (0, 3)
