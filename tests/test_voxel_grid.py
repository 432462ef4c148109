"""The cylindrical voxel grid: Cylinder3D's formula (off-by-one interval), phi wrap, clipping, centres."""

import numpy as np
import pytest

from segprep.voxel_grid import (
    VoxelGrid,
    cartesian_to_cylindrical,
    cylindrical_to_cartesian,
)

G = VoxelGrid.preset("nuscenes")


def cylinder3d_index(xyz):
    """Cylinder3D's voxelisation, as in xinge008/Cylinder3D dataloader/dataset_semantickitti.py."""
    rho = np.sqrt(xyz[:, 0] ** 2 + xyz[:, 1] ** 2)
    phi = np.arctan2(xyz[:, 1], xyz[:, 0])
    xyz_pol = np.stack((rho, phi, xyz[:, 2]), axis=1)
    max_bound, min_bound = np.asarray([50, np.pi, 2]), np.asarray([0, -np.pi, -4])
    intervals = (max_bound - min_bound) / (np.asarray([240, 180, 20]) - 1)
    return np.floor((np.clip(xyz_pol, min_bound, max_bound) - min_bound) / intervals).astype(int)


def test_presets_and_interval_off_by_one():
    for name in ("nuscenes", "semantickitti", "scribblekitti"):
        g = VoxelGrid.preset(name)
        assert g.size == (240, 180, 20) and g.lo == (0.0, -np.pi, -4.0) and g.hi == (50.0, np.pi, 2.0)
    np.testing.assert_allclose(G.interval, [50 / 239, 2 * np.pi / 179, 6 / 19])
    assert G.periodic_phi and G.phi_period_bins == 179 and G.n_voxels == 240 * 180 * 20
    # the last bin starts exactly at max: only clipped values land there
    assert G.voxel_index(np.array([[50.0, 0.0, 2.0]])).tolist() == [[239, 89, 19]]
    below = 50.0 - 1e-9, 0.0, 2.0 - 1e-9
    assert G.voxel_index(np.array([below])).tolist() == [[238, 89, 18]]
    assert G.voxel_index(np.array([[50 / 239 * 10.5, 0, -4 + 6 / 19 * 3.5]]))[0, [0, 2]].tolist() == [10, 3]


def test_matches_cylinder3d_on_random_points():
    rng = np.random.default_rng(0)
    xyz = np.concatenate([rng.uniform(-60, 60, (20000, 2)), rng.uniform(-6, 5, (20000, 1))], axis=1)
    ours = G.point_voxels(xyz)
    ref = cylinder3d_index(xyz)
    np.testing.assert_array_equal(ours, ref)
    np.testing.assert_array_equal(G.unravel(G.linear_id(ref)), ref)
    assert (G.linear_id(ref) == (ref[:, 0] * 180 + ref[:, 1]) * 20 + ref[:, 2]).all()


def test_points_are_clipped_samples_are_not():
    cyl = np.array([[100.0, 0.1, 10.0], [0.0, 0.1, -10.0], [70.0, 0.1, -4.0]])
    assert G.voxel_index(cyl)[:, [0, 2]].tolist() == [[239, 19], [0, 0], [239, 0]]
    # ray samples: the unclipped bin, inside the grid's cells [lo, hi + interval) only
    rho = np.array([12.0, 12.0, 12.0, 50.1, 50.3, 12.0, 12.0])
    z = np.array([1.9, 2.1, 3.0, 0.0, 0.0, -4.05, -3.9])
    ids = G.sample_ids(rho, np.full(7, 0.3), z)
    assert ids[2] == ids[4] == ids[5] == -1
    idx = G.unravel(ids[[0, 1, 3, 6]])
    assert idx[:, 2].tolist() == [18, 19, 12, 0] and idx[2, 0] == 239
    # where both are inside [lo, hi) the two agree
    pts = np.stack([np.full(5, 7.0), np.linspace(-3, 3, 5), np.linspace(-3.9, 1.9, 5)], 1)
    np.testing.assert_array_equal(G.sample_ids(*pts.T), G.linear_id(G.voxel_index(pts)))
    xyz = np.array([[0.0, 12.0, 2.1], [0.0, 12.0, 3.0]])
    assert G.cartesian_sample_ids(xyz)[1] == -1 and (G.point_voxels(xyz)[0] == G.point_voxels(xyz)[1]).all()


def test_phi_wraps():
    # phi = pi (y = +0, x < 0) wraps to bin 0; Cylinder3D would use the otherwise empty bin 179
    assert G.voxel_index(cartesian_to_cylindrical(np.array([[-5.0, 0.0, 0.0]])))[0, 1] == 0
    assert G.voxel_index(cartesian_to_cylindrical(np.array([[-5.0, -0.0, 0.0]])))[0, 1] == 0
    assert G.voxel_index(np.array([[5.0, -np.pi + 1e-9, 0.0]]))[0, 1] == 0
    assert G.voxel_index(np.array([[5.0, np.pi - 1e-9, 0.0]]))[0, 1] == 178
    # angles outside the window wrap around, they are not clipped
    np.testing.assert_array_equal(G.voxel_index(np.array([[5.0, 3 * np.pi - 0.01, 0.0]])),
                                  G.voxel_index(np.array([[5.0, np.pi - 0.01, 0.0]])))
    # a grid over [0, 2 pi) bins negative atan2 angles where they belong
    g = VoxelGrid((240, 180, 20), (0, 0, -4), (50, 2 * np.pi, 2))
    assert g.periodic_phi
    assert g.voxel_index(np.array([[5.0, -0.5 * np.pi, 0.0]]))[0, 1] == int(1.5 * np.pi / g.interval[1])
    # a front-only grid clips phi like the other axes
    front = VoxelGrid((240, 90, 20), (0, -np.pi / 2, -4), (50, np.pi / 2, 2))
    assert not front.periodic_phi
    assert front.voxel_index(np.array([[5.0, -3.0, 0.0], [5.0, 3.0, 0.0]]))[:, 1].tolist() == [0, 89]
    # the brief's --range example spans a bit more than 2 pi: still periodic
    assert VoxelGrid((240, 180, 20), (0, -3.1416, -4), (50, 3.1416, 2)).periodic_phi


def test_centres_round_trip():
    idx = np.stack(np.meshgrid(np.arange(240), np.arange(179), np.arange(20), indexing="ij"), -1).reshape(-1, 3)
    np.testing.assert_array_equal(G.voxel_index(G.voxel_centre(idx)), idx)
    xyz = cylindrical_to_cartesian(G.voxel_centre(idx))
    np.testing.assert_array_equal(G.point_voxels(xyz), idx)
    # centres are Cylinder3D's voxel_centers: (idx + 0.5) * interval + min
    np.testing.assert_allclose(G.voxel_centre(np.array([[0, 0, 0]])), [[25 / 239, -np.pi + np.pi / 179, -4 + 3 / 19]])
    # bin 179, the off-by-one's extra phi bin, is never used: its centre wraps into bin 0
    assert G.voxel_index(G.voxel_centre(np.array([[5, 179, 5]])))[0, 1] == 0


def test_bounds_margin_and_trilinear_corners():
    rng = np.random.default_rng(1)
    cyl = np.stack([rng.uniform(0, 60, 5000), rng.uniform(-np.pi, np.pi, 5000), rng.uniform(-6, 4, 5000)], 1)
    idx = G.voxel_index(cyl)
    low, high = G.voxel_bounds(idx, clipped=True)  # where points land
    assert ((cyl >= low) & (cyl < high)).all()
    _, hi_last = G.voxel_bounds(np.array([[239, 3, 19]]), clipped=True)
    assert np.isinf(hi_last[0, 0]) and np.isinf(hi_last[0, 2]) and np.isfinite(hi_last[0, 1])
    lo_cell, hi_cell = G.voxel_bounds(np.array([[239, 3, 19]]))  # where samples land: a full cell
    np.testing.assert_allclose(hi_cell - lo_cell, G.interval[None, :])
    np.testing.assert_allclose(lo_cell[0, [0, 2]], [50.0, 2.0])
    # margin: a sample 1e-4 bins inside a face is not robust at margin 1e-3, one 2e-3 bins inside is
    base = G.voxel_centre(np.array([[10, 40, 5]]))
    near_face = base.copy()
    near_face[0, 0] = (10 + 1e-4) * G.interval[0]
    inner = base.copy()
    inner[0, 0] = (10 + 2e-3) * G.interval[0]
    assert not G.inside_with_margin(near_face, np.array([[10, 40, 5]]), 1e-3)[0]
    assert G.inside_with_margin(inner, np.array([[10, 40, 5]]), 1e-3)[0]
    top = np.array([[10.5 * G.interval[0], base[0, 1], 2.15]])  # in the top layer's cell
    assert G.inside_with_margin(top, np.array([[10, 40, 19]]), 1e-3)[0]
    assert not G.inside_with_margin(top * [1, 1, 0] + [0, 0, 3.0], np.array([[10, 40, 19]]), 1e-3)[0]
    # trilinear: weights sum to 1, and a sample inside voxel v has v among its corners with weight >= 1/8
    corners, w = G.trilinear_corners(cyl, clip=True)  # points
    np.testing.assert_allclose(w.sum(1), 1.0)
    own = (corners == idx[:, None, :]).all(-1)
    assert own.any(1).all()
    assert (np.where(own, w, 0).max(1) >= 0.125 - 1e-12).all()
    ids = G.sample_ids(*cyl.T)  # samples: inside the grid, their voxel is a corner with weight >= 1/8
    inside = ids >= 0
    corners, w = G.trilinear_corners(cyl[inside])
    own = (corners == G.unravel(ids[inside])[:, None, :]).all(-1)
    assert own.any(1).all() and (np.where(own, w, 0).max(1) >= 0.125 - 1e-12).all()
    corners, w = G.trilinear_corners(np.array([[10.0, 0.0, 30.0]]))  # far above: no corner in the grid
    assert (corners[..., 2] == -1).all()
    # phi neighbours wrap across the seam (bin 0 <-> 178)
    c, _ = G.trilinear_corners(np.array([[10.0, -np.pi + 1e-3, 0.0]]))
    assert set(c[0, :, 1].tolist()) == {178, 0}


def test_grid_and_range_options_are_checked():
    import typer

    from segprep.cli.rays import grid_option

    with pytest.raises(typer.BadParameter, match="expected 3 comma-separated numbers"):
        grid_option("nuscenes", "240,180", None)
    with pytest.raises(typer.BadParameter, match="expected 6"):
        grid_option("nuscenes", None, "0,1,2")
    with pytest.raises(typer.BadParameter, match="finite min < max") as e:
        grid_option("nuscenes", None, "0,-3,-4,50,-4,2")
    assert e.value.param_hint == "'--range'"
    with pytest.raises(typer.BadParameter, match="at least 2") as e:
        grid_option("nuscenes", "1,180,20", None)
    assert e.value.param_hint == "'--grid'"
    with pytest.raises(typer.BadParameter, match=r"expected 3 comma-separated integers, '2.5' is not one"):
        grid_option("nuscenes", "240,180,2.5", None)
    with pytest.raises(typer.BadParameter, match=r"expected 6 comma-separated numbers \(or pi, -pi\), 'tau' is"):
        grid_option("nuscenes", None, "0,-pi,-4,50,tau,2")
    assert grid_option("nuscenes", None, "0,-pi,-4,50,pi,2") == VoxelGrid.preset("nuscenes")  # as --help
    assert grid_option("nuscenes", None, None) == VoxelGrid.preset("nuscenes")
    g = grid_option("semantickitti", "480,360,32", None)
    assert g.size == (480, 360, 32) and g.phi_period_bins == 359 and g.lo == VoxelGrid.preset("semantickitti").lo
    g = grid_option("nuscenes", None, "0, -pi, -5, 60, +pi, 3")
    assert g.size == (240, 180, 20) and g.lo == (0.0, -np.pi, -5.0) and g.hi == (60.0, np.pi, 3.0)
