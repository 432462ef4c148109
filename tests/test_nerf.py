"""NeRF head pieces: trilinear interpolation of sparse voxel features, the field, volumetric rendering."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import segprep.nerf.interpolate as interp_mod
from segprep.model.sparse import SparseTensor
from segprep.nerf import (
    DEFAULT_GRID,
    NeRFField,
    VoxelHash,
    gather_trilinear,
    interpolate_features,
    predict_points,
    render_rays,
    render_weights,
    render_weights_reference,
    sample_deltas,
    trilinear_corners,
    trunc_exp,
)
from segprep.nerf.interpolate import nonempty
from segprep.rays.bundle import sample_distances
from segprep.voxel_grid import VoxelGrid, cartesian_to_cylindrical, cylindrical_to_cartesian

G = DEFAULT_GRID  # segprep.voxel_grid.VoxelGrid.preset("nuscenes")
IV = np.array(G.interval)
LO = np.array(G.lo)
T_SAMPLES = torch.from_numpy(sample_distances())  # np.linspace(2.3, 50, 458)


def make_sparse(idx, feats=None, channels=4, batch_size=None, seed=0, dtype=torch.float64):
    """SparseTensor from (N, 4) integer (b, i, j, k) rows (sorted by linear key, unique)."""
    idx = np.unique(np.asarray(idx, dtype=np.int64).reshape(-1, 4), axis=0)  # lexicographic = linear key order
    if feats is None:
        feats = torch.randn((len(idx), channels), generator=torch.Generator().manual_seed(seed), dtype=dtype)
    return SparseTensor(feats, torch.as_tensor(idx, dtype=torch.int32), tuple(G.size),
                        int(batch_size if batch_size is not None else idx[:, 0].max() + 1))


def cyl_to_xyz(q):
    q = np.asarray(q, dtype=np.float64).reshape(-1, 3)
    return torch.as_tensor(np.stack([q[:, 0] * np.cos(q[:, 1]), q[:, 0] * np.sin(q[:, 1]), q[:, 2]], 1))


def centre(ijk):
    return LO + (np.asarray(ijk, dtype=np.float64) + 0.5) * IV


def voxelise(xyz, b=0):
    """Cylinder3D voxel indices of Cartesian points (floor of the clipped cylindrical coordinate)."""
    q = np.stack([np.hypot(xyz[:, 0], xyz[:, 1]), np.arctan2(xyz[:, 1], xyz[:, 0]), xyz[:, 2]], 1)
    ijk = np.floor((np.clip(q, LO, np.array(G.hi)) - LO) / IV).astype(np.int64)
    return np.column_stack([np.full(len(ijk), b), ijk])


def brute_force(sparse, xyz, b=0):
    """Σ over present voxels of hat-function weights Π max(0, 1 - |u - idx|) (phi distance mod period)."""
    q = np.stack([np.hypot(xyz[:, 0], xyz[:, 1]), np.arctan2(xyz[:, 1], xyz[:, 0]), xyz[:, 2]], 1)
    u = (q - LO) / IV - 0.5
    ind = sparse.indices.numpy().astype(np.float64)
    sel = ind[:, 0] == b
    ind, F = ind[sel, 1:], sparse.features.numpy()[sel]
    per = G.phi_period_bins
    d = np.abs(u[:, None, :] - ind[None])
    d[..., 1] = np.minimum(d[..., 1] % per, per - d[..., 1] % per)
    w = np.clip(1 - d, 0, None).prod(-1)
    w[:, ind[:, 1] >= per] = 0  # the alias column j = period is never read
    return w @ F


def camera_rays(P, seed=0, origin=(1.7, 0.0, -0.3)):
    """P rays from a camera looking along +x (a frontal camera's frustum), LiDAR frame."""
    g = np.random.default_rng(seed)
    az, el = g.uniform(-0.6, 0.6, P), g.uniform(-0.35, 0.1, P)
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    return torch.tensor(np.broadcast_to(origin, d.shape).copy()), torch.tensor(d)


def scene_voxels(origins, dirs, seed=0, hits_per_ray=3, batch=0):
    """Voxels around a few points along each ray (surfaces), so rays meet occupied space."""
    g = np.random.default_rng(seed)
    t = g.uniform(3.0, 45.0, (len(origins), hits_per_ray))
    pts = (origins.numpy()[:, None] + t[..., None] * dirs.numpy()[:, None]).reshape(-1, 3)
    return voxelise(pts, batch)


# --- truncated exponential and field ---------------------------------------------------------------

def test_trunc_exp_forward_unclamped_backward_clamped():
    x = torch.tensor([20.0, -20.0, 3.0, 0.0], dtype=torch.float64, requires_grad=True)
    y = trunc_exp(x)
    torch.testing.assert_close(y, torch.exp(x.detach()))  # forward is not clamped
    g = torch.tensor([2.0, 1.0, 0.5, 1.0], dtype=torch.float64)
    y.backward(g)
    expect = g * torch.exp(torch.tensor([15.0, -15.0, 3.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(x.grad, expect)
    assert x.grad[0] == pytest.approx(2.0 * math.exp(15.0))


def test_field_shapes_density_and_zero_output():
    f = NeRFField(in_channels=32, num_classes=16)
    lin = [m for m in f.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in lin] == [(32, 64), (64, 17)]
    out = f(torch.randn(10, 32))
    assert out.logits.shape == (10, 16) and out.density.shape == (10,) and bool((out.density > 0).all())
    z = f.zero_output()
    ref = f(torch.zeros(3, 32))
    torch.testing.assert_close(z.logits.expand(3, -1), ref.logits)
    torch.testing.assert_close(z.density.expand(3), ref.density)
    f2 = NeRFField(8, 4, density_bias=-3.0)
    assert f2.zero_output().density.item() == pytest.approx(
        math.exp(-3.0 + float(f2.mlp[2].weight[4].detach() @ torch.relu(f2.mlp[0].bias.detach()))), rel=1e-5)


def test_field_half_precision_density_does_not_overflow():
    f = NeRFField(8, 4, density_bias=12.0).to(torch.float16)  # exp(12) > float16 max (65504)
    with torch.no_grad():
        f.mlp[2].weight.zero_()
    out = f(torch.zeros(2, 8, dtype=torch.float16))
    assert out.density.dtype == torch.float32 and bool(torch.isfinite(out.density).all())
    assert out.density[0].item() == pytest.approx(math.exp(12.0), rel=1e-3)


# --- rendering weights -----------------------------------------------------------------------------

def test_render_weights_against_hand_computation():
    sigma = torch.tensor([[0.5, 2.0, 0.0, 4.0]], dtype=torch.float64)
    delta = torch.tensor([0.1, 0.1, 0.1, 0.1], dtype=torch.float64)
    a = [1 - math.exp(-0.05), 1 - math.exp(-0.2), 0.0, 1 - math.exp(-0.4)]
    T = [1.0, 1 - a[0], (1 - a[0]) * (1 - a[1]), (1 - a[0]) * (1 - a[1]) * (1 - a[2])]  # eq. (1) products
    w = render_weights(sigma, delta)
    torch.testing.assert_close(w[0], torch.tensor([t * al for t, al in zip(T, a)], dtype=torch.float64))


def test_weights_bounded_and_stable():
    g = torch.Generator().manual_seed(0)
    sigma = torch.cat([torch.rand(50, 458, generator=g, dtype=torch.float64) * 3,
                       torch.exp(torch.randn(50, 458, generator=g, dtype=torch.float64) * 6)])  # up to ~1e15
    w = render_weights(sigma, sample_deltas(T_SAMPLES))
    assert bool(torch.isfinite(w).all()) and bool((w >= 0).all()) and bool((w.sum(1) <= 1 + 1e-12).all())
    w_inf = render_weights(torch.tensor([[0.0, 1e30, 5.0]], dtype=torch.float64), torch.ones(3, dtype=torch.float64))
    torch.testing.assert_close(w_inf, torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64))


def test_sample_deltas_uniform_last_repeats():
    d = sample_deltas(T_SAMPLES)
    torch.testing.assert_close(d, torch.full((458,), (50.0 - 2.3) / 457, dtype=torch.float64))
    torch.testing.assert_close(sample_deltas(torch.tensor([1.0, 2.0, 4.0])), torch.tensor([1.0, 2.0, 2.0]))


def test_gradient_flows_to_density_through_weights():
    sigma = torch.tensor([[0.3, 1.0, 2.0]], dtype=torch.float64, requires_grad=True)
    logits = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [0.2, 0.9]]], dtype=torch.float64)
    w = render_weights(sigma, torch.full((3,), 0.5, dtype=torch.float64))
    lp = (w[..., None] * logits).sum(1)
    torch.nn.functional.cross_entropy(lp, torch.tensor([1])).backward()
    assert sigma.grad is not None and bool((sigma.grad.abs() > 0).all())
    assert torch.autograd.gradcheck(lambda s: render_weights(s, torch.full((3,), 0.5, dtype=torch.float64)),
                                    (sigma.detach().clone().requires_grad_(),))


def test_fused_weights_match_reference_formula_and_its_gradient():
    g = torch.Generator().manual_seed(3)
    sigma = (torch.rand(7, 40, generator=g, dtype=torch.float64) * 4).requires_grad_()
    deltas = torch.rand(40, generator=g, dtype=torch.float64)
    up = torch.randn(7, 40, generator=g, dtype=torch.float64)
    a = render_weights(sigma, deltas)
    b = render_weights_reference(sigma, deltas)
    torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-15)
    ga, = torch.autograd.grad((a * up).sum(), sigma)
    gb, = torch.autograd.grad((b * up).sum(), sigma)
    torch.testing.assert_close(ga, gb, rtol=1e-10, atol=1e-13)
    assert torch.autograd.gradcheck(lambda s: render_weights(s, deltas[:6]), (sigma[:2, :6].detach().clone().requires_grad_(),))


# --- interpolation ---------------------------------------------------------------------------------

def test_grid_definition():
    assert G.size == (240, 180, 20) and G.phi_period_bins == 179
    np.testing.assert_allclose(G.interval, [50 / 239, 2 * math.pi / 179, 6 / 19])
    torch.testing.assert_close(T_SAMPLES, torch.linspace(2.3, 50.0, 458, dtype=torch.float64))


def test_corners_and_weights_match_voxel_grid_reference():
    """segprep.voxel_grid.VoxelGrid.trilinear_corners is the numpy reference of the same interpolation."""
    g = np.random.default_rng(11)
    cyl = np.column_stack([g.uniform(-1, 53, 3000), g.uniform(-math.pi, math.pi, 3000), g.uniform(-5, 3, 3000)])
    cyl[:5, 1] = [math.pi, -math.pi, math.pi - 1e-9, -math.pi + 1e-9, 0.0]
    xyz = cylindrical_to_cartesian(cyl)
    idx = np.array([[0, i, j, k] for i in range(0, 240, 3) for j in range(0, 179, 2) for k in range(0, 20, 2)])
    sp = make_sparse(idx, channels=1)
    present = {tuple(r) for r in sp.indices.numpy()[:, 1:].tolist()}
    for clip in (False, True):
        rows, w = trilinear_corners(VoxelHash(sp), torch.as_tensor(xyz), torch.zeros(3000, dtype=torch.int64),
                                    clip=clip, dtype=torch.float64)
        ref_c, ref_w = G.trilinear_corners(cartesian_to_cylindrical(xyz), clip=clip)
        ref_present = np.array([[tuple(c) in present for c in cs.tolist()] for cs in ref_c])
        np.testing.assert_allclose(w.numpy(), np.where(ref_present, ref_w, 0.0), atol=1e-9)
        ind = sp.indices.numpy()[:, 1:]
        got = np.where(ref_present[..., None], ind[rows.numpy()], -1)
        np.testing.assert_array_equal(got, np.where(ref_present[..., None], ref_c, -1))


def test_non_periodic_phi_grid_is_clipped_like_rho_and_z():
    grid = VoxelGrid((20, 10, 8), (0.0, -1.0, -4.0), (50.0, 1.0, 2.0))
    iv, lo = grid.interval, np.array(grid.lo)
    sp = make_sparse([[0, 5, 0, 3], [0, 5, 9, 3]], channels=2)
    sp.spatial_shape = (20, 10, 8)
    c0, c9 = lo + (np.array([5, 0, 3]) + 0.5) * iv, lo + (np.array([5, 9, 3]) + 0.5) * iv
    out = interpolate_features(sp, torch.as_tensor(cylindrical_to_cartesian(np.stack([c0, c9, c9 + [0, iv[1], 0]]))),
                               grid=grid)
    torch.testing.assert_close(out[0], sp.features[0], atol=1e-9, rtol=0)
    torch.testing.assert_close(out[1], sp.features[1], atol=1e-9, rtol=0)
    torch.testing.assert_close(out[2], torch.zeros(2, dtype=torch.float64))  # no wrap: j = 10 is outside
    vh = VoxelHash(sp, grid)
    q = torch.as_tensor(cylindrical_to_cartesian(np.stack([c9 + [0, 0.7 * iv[1], 0], c9 + [0, 1.2 * iv[1], 0]])))
    assert nonempty(vh, q, torch.zeros(2, dtype=torch.int64)).tolist() == [True, False]


def test_exact_at_voxel_centres():
    g = np.random.default_rng(1)
    ijk = np.column_stack([g.integers(0, 240, 300), g.integers(0, 179, 300), g.integers(0, 20, 300)])
    sp = make_sparse(np.column_stack([np.zeros(300, int), ijk]), channels=5)
    ind = sp.indices.numpy()[:, 1:]
    out = interpolate_features(sp, cyl_to_xyz(centre(ind)))
    torch.testing.assert_close(out, sp.features, atol=1e-9, rtol=0)


def test_linear_between_centres_each_axis_and_absent_neighbour_is_zero():
    a = np.array([100, 40, 10])
    for axis in range(3):
        b = a.copy()
        b[axis] += 1
        sp = make_sparse([[0, *a], [0, *b]], channels=3)
        Fa, Fb = sp.features[0], sp.features[1]
        for f in (0.0, 0.25, 0.5, 0.9):
            q = centre(a) + f * (centre(b) - centre(a))
            torch.testing.assert_close(interpolate_features(sp, cyl_to_xyz(q))[0], (1 - f) * Fa + f * Fb, atol=1e-9, rtol=0)
        lonely = make_sparse([[0, *a]], feats=Fa[None].clone())  # neighbour b absent -> contributes 0
        q = centre(a) + 0.3 * (centre(b) - centre(a))
        torch.testing.assert_close(interpolate_features(lonely, cyl_to_xyz(q))[0], 0.7 * Fa, atol=1e-9, rtol=0)


def test_matches_brute_force_hat_functions():
    g = np.random.default_rng(2)
    origins, dirs = camera_rays(40, seed=2)
    idx = scene_voxels(origins, dirs, seed=2)
    idx = np.concatenate([idx, [[0, 5, 178, 7], [0, 5, 0, 7], [0, 5, 179, 7]]])  # around the seam + alias
    sp = make_sparse(idx, channels=3)
    q = np.column_stack([g.uniform(0, 52, 4000), g.uniform(-math.pi, math.pi, 4000), g.uniform(-4.6, 2.6, 4000)])
    near = centre(sp.indices.numpy()[g.integers(0, len(idx), 4000), 1:]) + g.uniform(-1.5, 1.5, (4000, 3)) * IV
    xyz = cyl_to_xyz(np.concatenate([q, near]))
    torch.testing.assert_close(interpolate_features(sp, xyz), torch.as_tensor(brute_force(sp, xyz.numpy())),
                               atol=1e-9, rtol=0)


def test_phi_wraps_across_pi():
    k, i = 8, 50
    sp = make_sparse([[0, i, 178, k], [0, i, 0, k]], channels=4)
    F0, F178 = sp.features[0], sp.features[1]  # rows sorted by (b, i, j, k)
    rho, z = centre([i, 0, k])[0], centre([i, 0, k])[2]
    dphi = IV[1]
    seam = interpolate_features(sp, cyl_to_xyz([[rho, math.pi, z], [rho, -math.pi, z]]))  # u = 178.5 == -0.5
    torch.testing.assert_close(seam[0], 0.5 * (F178 + F0), atol=1e-9, rtol=0)
    torch.testing.assert_close(seam[1], 0.5 * (F178 + F0), atol=1e-9, rtol=0)
    for f in (0.1, 0.3):  # a quarter voxel either side of the seam: linear in the wrapped coordinate
        left = interpolate_features(sp, cyl_to_xyz([[rho, math.pi - f * dphi, z]]))[0]
        right = interpolate_features(sp, cyl_to_xyz([[rho, -math.pi + f * dphi, z]]))[0]
        torch.testing.assert_close(left, (0.5 + f) * F178 + (0.5 - f) * F0, atol=1e-9, rtol=0)
        torch.testing.assert_close(right, (0.5 - f) * F178 + (0.5 + f) * F0, atol=1e-9, rtol=0)


def test_outside_range_fades_to_zero_and_points_are_clipped():
    sp = make_sparse([[0, 239, 20, 19], [0, 239, 20, 0], [0, 0, 20, 10]], channels=2)
    top = sp.features[2]  # rows sorted by (b, i, j, k): [0,0,20,10], [0,239,20,0], [0,239,20,19]
    c_top = centre([239, 20, 19])
    far = interpolate_features(sp, cyl_to_xyz([c_top + [IV[0], 0, 0], c_top + [0, 0, IV[2]], c_top + [5.0, 0, 0],
                                      c_top + [0, 0, 3.0]]))
    torch.testing.assert_close(far, torch.zeros_like(far))  # one voxel past the last centre: nothing
    half = interpolate_features(sp, cyl_to_xyz([c_top + [0, 0, 0.5 * IV[2]]]))[0]
    torch.testing.assert_close(half, 0.5 * top, atol=1e-9, rtol=0)
    # points beyond the grid are clipped into it as Cylinder3D voxelises them (rho 60 -> voxel 239, whose cell
    # lies past rho 50: only clipped points reach it) and take that voxel's value, not a blend with voxel 238
    edge = make_sparse([[0, 238, 20, 10], [0, 239, 20, 10], [0, 7, 20, 0], [0, 7, 20, 1]], channels=2)
    f238, f239, f_bottom = edge.features[2], edge.features[3], edge.features[0]
    c = centre([239, 20, 10])
    for rho in (50.0, 50.1, 60.0):
        pt = interpolate_features(edge, cyl_to_xyz([[rho, c[1], c[2]]]), clip=True)[0]
        torch.testing.assert_close(pt, f239, atol=1e-9, rtol=0)
    assert bool((interpolate_features(edge, cyl_to_xyz([[60.0, c[1], c[2]]])) == 0).all())  # ray samples: not clipped
    # below the first z centre (and below the grid, z -4.5): the bottom voxel's value, not half of it
    c0 = centre([7, 20, 0])
    for z in (-4.5, -4.0, c0[2] - 0.1):
        pt = interpolate_features(edge, cyl_to_xyz([[c0[0], c0[1], z]]), clip=True)[0]
        torch.testing.assert_close(pt, f_bottom, atol=1e-9, rtol=0)
    # inside the grid points interpolate as samples do: a quarter of the way from voxel 238's centre to 239's
    rho = centre([238, 20, 10])[0] + 0.25 * IV[0]
    pt = interpolate_features(edge, cyl_to_xyz([[rho, c[1], c[2]]]), clip=True)[0]
    torch.testing.assert_close(pt, 0.75 * f238 + 0.25 * f239, atol=1e-9, rtol=0)


def test_batches_are_separate_and_hash_fallback_matches(monkeypatch):
    c = centre([30, 60, 9])
    sp = make_sparse([[0, 30, 60, 9], [1, 30, 60, 9], [1, 31, 60, 9]], channels=3, batch_size=2)
    xyz = cyl_to_xyz([c, c, c + [0.5 * IV[0], 0, 0]])
    b = torch.tensor([0, 1, 0])
    out = interpolate_features(sp, xyz, b)
    torch.testing.assert_close(out[0], sp.features[0], atol=1e-9, rtol=0)
    torch.testing.assert_close(out[1], sp.features[1], atol=1e-9, rtol=0)
    torch.testing.assert_close(out[2], 0.5 * sp.features[0], atol=1e-9, rtol=0)  # batch 1's voxel unseen
    monkeypatch.setattr(interp_mod, "DENSE_TABLE_MAX_CELLS", 0)
    vh = VoxelHash(sp)
    assert not vh._dense
    torch.testing.assert_close(interpolate_features(sp, xyz, b, vhash=vh), out)
    origins, dirs = camera_rays(20)
    pos = (origins[:, None] + T_SAMPLES[None, :, None] * dirs[:, None]).reshape(-1, 3)
    bb = torch.zeros(len(pos), dtype=torch.int64)
    monkeypatch.setattr(interp_mod, "DENSE_TABLE_MAX_CELLS", 1 << 28)
    torch.testing.assert_close(nonempty(vh, pos, bb), nonempty(VoxelHash(sp), pos, bb))


def test_nonempty_agrees_with_neighbour_lookup():
    origins, dirs = camera_rays(60, seed=3)
    sp = make_sparse(scene_voxels(origins, dirs, seed=3), channels=2)
    vh = VoxelHash(sp)
    pos = (origins[:, None] + T_SAMPLES[None, :, None] * dirs[:, None]).reshape(-1, 3)
    bb = torch.zeros(len(pos), dtype=torch.int64)
    base, _ = interp_mod._continuous(G, pos, clip=False)
    idx = base[:, None, :] + interp_mod._CORNERS[None]
    rows = vh.lookup(bb[:, None].expand(-1, 8), idx[..., 0], torch.remainder(idx[..., 1], G.phi_period_bins),
                     idx[..., 2])
    ne = nonempty(vh, pos, bb)
    assert torch.equal(ne, (rows >= 0).any(1))
    assert 0 < int(ne.sum()) < len(pos) // 2


def test_gather_trilinear_gradcheck():
    g = torch.Generator().manual_seed(0)
    F = torch.randn(6, 3, dtype=torch.float64, generator=g, requires_grad=True)
    rows = torch.randint(0, 6, (10, 8), generator=g)
    w = torch.rand(10, 8, dtype=torch.float64, generator=g)
    assert torch.autograd.gradcheck(lambda f: gather_trilinear(f, rows, w), (F,))
    torch.testing.assert_close(gather_trilinear(F, rows, w), (F[rows] * w[..., None]).sum(1))


@pytest.mark.parametrize("device", ["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_gather_trilinear_sums_low_precision_features_in_float32(device, dtype):
    # AMP: bf16 / fp16 voxel features, and thousands of samples share a voxel (near a camera): the 8-term
    # interpolation and the gradient summed into each voxel are float32 sums rounded once to the dtype
    g = torch.Generator().manual_seed(0)
    S = 20000
    F = torch.randn(4, 16, generator=g).to(dtype)
    rows = torch.randint(0, 4, (S, 8), generator=g)
    w = torch.rand(S, 8, generator=g)
    grad_out = (torch.rand(S, 16, generator=g) * 1e-3).to(dtype)
    f = F.to(device).requires_grad_(True)
    out = gather_trilinear(f, rows.to(device), w.to(device))
    out.backward(grad_out.to(device))
    F64, w64, go64 = F.double(), w.double(), grad_out.double()
    ref_out = (F64[rows] * w64[..., None]).sum(1)
    ref_grad = torch.zeros(4, 16, dtype=torch.float64).index_add_(
        0, rows.reshape(-1), (go64[:, None, :] * w64[..., None]).reshape(-1, 16))
    assert out.dtype == dtype and f.grad.dtype == dtype
    ulp = 2.0 ** -8 if dtype == torch.bfloat16 else 2.0 ** -11  # one rounding: within one unit of the last place
    torch.testing.assert_close(out.cpu().double(), ref_out, rtol=ulp, atol=1e-6)
    torch.testing.assert_close(f.grad.cpu().double(), ref_grad, rtol=ulp, atol=0)


def test_trilinear_corners_weights_sum_to_one_inside():
    sp = make_sparse([[0, i, j, k] for i in (10, 11) for j in (0, 178) for k in (3, 4)], channels=1)
    c = centre([10, 0, 3]) + np.array([0.4, -0.7, 0.6]) * IV  # cell spanning the phi seam, all 8 present
    _, w = trilinear_corners(VoxelHash(sp), cyl_to_xyz([c]), torch.zeros(1, dtype=torch.int64),
                                dtype=torch.float64)
    assert w.sum().item() == pytest.approx(1.0) and bool((w > 0).all())


# --- rendering rays --------------------------------------------------------------------------------

def _setup_render(P=48, C=5, width=4, seed=0, batch_size=2):
    origins, dirs = camera_rays(P, seed=seed)
    idx = np.concatenate([scene_voxels(origins[:P // 2], dirs[:P // 2], seed=seed, batch=0),
                          scene_voxels(origins[P // 2:], dirs[P // 2:], seed=seed + 1, batch=1)])
    sp = make_sparse(idx, channels=4 * width, batch_size=batch_size, seed=seed)
    sp.features.requires_grad_(True)
    torch.manual_seed(seed)
    field = NeRFField(4 * width, C).double()
    batch = torch.cat([torch.zeros(P // 2, dtype=torch.int64), torch.ones(P - P // 2, dtype=torch.int64)])
    return sp, field, origins, dirs, batch


def _grads(sp, field, out, labels):
    loss = torch.nn.functional.cross_entropy(out.logits, labels) + out.weights.square().sum()
    params = [sp.features, *field.parameters()]
    return torch.autograd.grad(loss, params)


def test_empty_space_skipping_is_exact():
    sp, field, o, d, b = _setup_render()
    labels = torch.randint(0, 5, (len(o),), generator=torch.Generator().manual_seed(0))
    on = render_rays(field, sp, o, d, b, T_SAMPLES, skip_empty=True, chunk_samples=5000)
    off = render_rays(field, sp, o, d, b, T_SAMPLES, skip_empty=False)
    assert 0 < on.num_nonempty < 0.5 * off.num_nonempty and off.num_nonempty == len(o) * 458
    torch.testing.assert_close(on.logits, off.logits, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(on.weights, off.weights, rtol=1e-10, atol=1e-12)
    for ga, gb in zip(_grads(sp, field, on, labels), _grads(sp, field, off, labels)):
        torch.testing.assert_close(ga, gb, rtol=1e-9, atol=1e-12)


def test_render_rays_properties_and_density_gradient():
    sp, field, o, d, b = _setup_render(seed=4)
    out = render_rays(field, sp, o, d, b, T_SAMPLES)
    assert out.logits.shape == (len(o), 5) and out.weights.shape == (len(o), 458)
    assert bool((out.weights >= 0).all()) and bool((out.accumulation <= 1 + 1e-12).all())
    out.logits.sum().backward()
    dens_w = field.mlp[2].weight.grad[5]  # the density row of the last layer learns through rendering
    assert bool(torch.isfinite(dens_w).all()) and dens_w.abs().sum() > 0
    assert sp.features.grad.abs().sum() > 0


def test_rendering_matches_direct_formula_on_one_ray():
    sp, field, o, d, b = _setup_render(P=2, seed=5)
    out = render_rays(field, sp, o[:1], d[:1], b[:1], T_SAMPLES)
    pos = o[0] + T_SAMPLES[:, None] * d[0]
    f = field(interpolate_features(sp, pos, torch.zeros(458, dtype=torch.int64)))
    delta = (50 - 2.3) / 457
    a = 1 - torch.exp(-f.density * delta)
    T = torch.cumprod(torch.cat([torch.ones(1, dtype=torch.float64), 1 - a[:-1]]), 0)
    torch.testing.assert_close(out.logits[0], ((T * a)[:, None] * f.logits).sum(0), rtol=1e-9, atol=1e-12)


def test_predict_points_is_the_field_at_points():
    sp, field, *_ = _setup_render(seed=6)
    ind = sp.indices.numpy()
    sel = ind[:, 0] == 1  # the outermost layers too (their centres lie past hi: clipped there)
    pts = cyl_to_xyz(centre(ind[sel, 1:]))
    out = predict_points(field, sp, pts, torch.ones(len(pts), dtype=torch.int64))
    ref = field(sp.features[torch.as_tensor(sel)])
    torch.testing.assert_close(out.logits, ref.logits, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(out.density, ref.density, atol=1e-9, rtol=1e-9)


def test_no_rays_and_no_voxels():
    sp, field, o, d, b = _setup_render(seed=7)
    out = render_rays(field, sp, o[:0], d[:0], b[:0], T_SAMPLES)
    assert out.logits.shape == (0, 5)
    empty = make_sparse(np.zeros((0, 4), int), channels=16, batch_size=2)
    out = render_rays(field, empty, o, d, b, T_SAMPLES)
    z = field.zero_output()
    w = render_weights(z.density.expand(len(o), 458), sample_deltas(T_SAMPLES))
    torch.testing.assert_close(out.logits, w.sum(1, keepdim=True) * z.logits)
    assert out.num_nonempty == 0


def test_traversed_voxel_is_a_corner_with_weight_at_least_one_eighth():
    """The rays module's "sample traverses voxel v" (unclipped bin inside the grid) agrees with training."""
    origins, dirs = camera_rays(30, seed=9)
    pos = (origins[:, None] + T_SAMPLES[None, :, None] * dirs[:, None]).reshape(-1, 3)
    ids = G.cartesian_sample_ids(pos.numpy())
    inside = ids >= 0
    vox = G.unravel(ids[inside])
    sp = make_sparse(np.column_stack([np.zeros(len(vox), np.int64), vox]), channels=1)
    rows, w = trilinear_corners(VoxelHash(sp), pos[inside], torch.zeros(int(inside.sum()), dtype=torch.int64),
                                dtype=torch.float64)
    own = torch.as_tensor(np.searchsorted(G.linear_id(sp.indices.numpy()[:, 1:]), ids[inside]))
    w_own = torch.where(rows == own[:, None], w, 0.0).sum(1)
    assert bool((w_own >= 0.125 - 1e-9).all())
    assert not inside.all()  # some samples leave the grid (upward rays) and traverse nothing
