"""Volumetric rendering of semantic logits along camera rays through sparse voxel features.

Paper eqs. (1)-(2): alpha_m = 1 - exp(-sigma_m delta_m), T_m = prod_{j<m} (1 - alpha_j),
l_p = Σ_m T_m alpha_m l_m, y_p = softmax(l_p). Computed stably (nerfstudio `get_weights`, nerfacc):
T = exp(-exclusive_cumsum(sigma delta)), alpha = -expm1(-sigma delta). The weights are NOT detached:
the density learns only through the semantic losses.

delta. Samples are t_m = linspace(near, far, M) (`segprep.rays.sample_distances`); delta_m = t_{m+1} - t_m, and the last
sample gets the same spacing as the one before it ((far - near) / (M - 1) everywhere for uniform
samples): each sample stands for the interval [t_m, t_m + delta) (no infinite "background" delta as
in RGB NeRF, because semantics has no background class). So Σ_m w_m = 1 - T_end <= 1, and a ray that
meets nothing renders small logits (a flat, high-entropy softmax that the confidence sampler rejects)
instead of being forced onto the far sample.

Empty-space skipping (skip_empty=True, the default). A sample whose 8 neighbouring voxels are all
absent interpolates to the zero feature, so its field is exactly MLP(0): it is computed once and
broadcast. Only non-empty samples are gathered and run through the MLP; the (P, M) density is
assembled from MLP(0)'s density and the non-empty densities (P*M scalars), and the logits are rendered
as a segment sum over non-empty samples plus MLP(0)'s logits times the summed weight of the empty
samples. The result equals the dense computation (skip_empty=False) up to float rounding, gradients
included; memory is O(P*M) scalars + O(non-empty samples * channels) instead of O(P*M * channels).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from segprep.nerf.field import FieldOutput, NeRFField
from segprep.nerf.interpolate import (
    DEFAULT_GRID,
    VoxelHash,
    accumulation_dtype,
    gather_trilinear,
    interpolate_features,
    nonempty,
    trilinear_corners,
)
from segprep.rays.bundle import sample_distances
from segprep.voxel_grid import VoxelGrid

__all__ = ["RenderOutput", "predict_points", "render_rays", "render_weights", "render_weights_reference",
           "sample_deltas"]


def sample_deltas(t: torch.Tensor) -> torch.Tensor:
    """(..., M) sample distances -> (..., M) spacings; the last sample repeats the previous spacing."""
    if t.shape[-1] < 2:
        raise ValueError("need at least 2 samples per ray to define the spacing")
    d = t[..., 1:] - t[..., :-1]
    return torch.cat([d, d[..., -1:]], dim=-1)


def _exclusive_cumsum(x: torch.Tensor) -> torch.Tensor:
    return torch.cat([torch.zeros_like(x[..., :1]), torch.cumsum(x[..., :-1], dim=-1)], dim=-1)


class _RenderWeights(torch.autograd.Function):
    """w_m = T_m alpha_m with T_m = exp(-Σ_{j<m} sigma_j delta_j), alpha_m = 1 - exp(-sigma_m delta_m).

    Analytic backward, saving only w and T_{m+1} = exp(-Σ_{j<=m} sigma_j delta_j) ((P, M) each):
    dL/dsigma_k = delta_k (T_{k+1} g_k - Σ_{m>k} g_m w_m)."""

    @staticmethod
    def forward(ctx, density, deltas):
        sd = density * deltas
        excl = _exclusive_cumsum(sd)
        w = torch.exp(-excl) * -torch.expm1(-sd)
        t_next = torch.exp(-(excl + sd))
        ctx.save_for_backward(w, t_next, deltas)
        ctx.density_shape = density.shape
        return w

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        w, t_next, deltas = ctx.saved_tensors
        gw = g * w
        rev = gw.flip(-1)
        rev.cumsum_(dim=-1)
        after = rev.flip(-1).sub_(gw)  # Σ_{m>k} g_m w_m
        del rev, gw
        grad = (t_next * g).sub_(after).mul_(deltas)
        if grad.shape != ctx.density_shape:
            grad = grad.sum_to_size(ctx.density_shape)
        return grad, None


def render_weights(density: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """(P, M) densities, (M,) or (P, M) spacings -> (P, M) weights w = T alpha (stable, differentiable).

    Memory-lean custom autograd (saves w and the inclusive transmittance); `render_weights_reference`
    is the same formula through plain autograd."""
    if deltas.requires_grad:
        return render_weights_reference(density, deltas)
    return _RenderWeights.apply(density, deltas.to(density.dtype))


def render_weights_reference(density: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """nerfstudio's `get_weights` formula: exp(-exclusive_cumsum(sigma delta)) * (1 - exp(-sigma delta))."""
    sd = density * deltas
    return torch.exp(-_exclusive_cumsum(sd)) * -torch.expm1(-sd)


@dataclass
class RenderOutput:
    logits: torch.Tensor  # (P, C) rendered logits l_p (softmax them for y_p)
    weights: torch.Tensor  # (P, M) w = T alpha
    accumulation: torch.Tensor  # (P,) Σ_m w_m (opacity), <= 1
    num_nonempty: int  # samples that went through the MLP (all P*M with skip_empty=False)


def _sample_chunks(origins, directions, ray_batch, t, chunk_samples):
    """Yield (first ray, (n*M, 3) positions, (n*M,) batch) for chunks of rays. Geometry runs in the
    origins' dtype (float32 at least; float32 positions are within ~4 um at 50 m)."""
    P, M = origins.shape[0], t.shape[0]
    rays = max(1, chunk_samples // max(M, 1))
    gdtype = torch.promote_types(origins.dtype, torch.float32)
    tt = t.to(device=origins.device, dtype=gdtype)
    for p0 in range(0, P, rays):
        o = origins[p0:p0 + rays].to(gdtype)
        d = directions[p0:p0 + rays].to(gdtype)
        pos = (o[:, None, :] + tt[None, :, None] * d[:, None, :]).reshape(-1, 3)
        yield p0, pos, ray_batch[p0:p0 + rays].repeat_interleave(M)


def render_rays(field: NeRFField, sparse, origins: torch.Tensor, directions: torch.Tensor, ray_batch: torch.Tensor,
                t: torch.Tensor | None = None, *, skip_empty: bool = True, grid: VoxelGrid = DEFAULT_GRID,
                vhash: VoxelHash | None = None, chunk_samples: int = 1 << 18) -> RenderOutput:
    """Render P rays through the voxel features of `sparse` (a SparseTensor of U-Net features).

    origins, directions (P, 3) in the LiDAR frame (unit directions), ray_batch (P,) int: the scan of
    each ray (batch row of `sparse`), t (M,) sample distances along the unit ray; default
    `segprep.rays.sample_distances()` (np.linspace(2.3, 50, 458), float64). Sample m of ray p is
    origins[p] + t[m] * directions[p], computed in the origins' dtype: pass float64 origins for the
    rays module's exact `sample_points` arithmetic; float32 is what its cover margin is built for.
    chunk_samples bounds the geometry temporaries (no-grad) only. vhash: reuse a VoxelHash of `sparse`
    (e.g. shared with `predict_points`)."""
    if vhash is None:
        vhash = VoxelHash(sparse, grid)
    if t is None:
        t = torch.from_numpy(sample_distances()).to(origins.device)
    P, M = origins.shape[0], t.shape[0]
    feats = sparse.features
    if P and (int(ray_batch.min()) < 0 or int(ray_batch.max()) >= vhash.batch_size):
        raise ValueError(f"ray_batch must be in [0, {vhash.batch_size})")
    deltas = sample_deltas(t.to(torch.float64))
    with torch.no_grad():
        flat, rows, w = [], [], []
        for p0, pos, bb in _sample_chunks(origins, directions, ray_batch.to(torch.int64), t, chunk_samples):
            if skip_empty:
                sel = torch.nonzero(nonempty(vhash, pos, bb)).squeeze(1)
                pos, bb = pos[sel], bb[sel]
                flat.append(sel + p0 * M)
            r, ww = trilinear_corners(vhash, pos, bb, dtype=feats.dtype)
            rows.append(r)
            w.append(ww)
        rows = torch.cat(rows) if rows else torch.zeros((0, 8), dtype=torch.int64, device=feats.device)
        w = torch.cat(w) if w else feats.new_zeros((0, 8), dtype=accumulation_dtype(feats.dtype))
    out = field(gather_trilinear(feats, rows, w))
    rdtype = torch.promote_types(out.density.dtype, torch.float32)
    deltas = deltas.to(device=feats.device, dtype=rdtype)
    C = out.logits.shape[1]
    if not skip_empty:
        weights = render_weights(out.density.to(rdtype).view(P, M), deltas)
        logits = (weights[..., None] * out.logits.to(rdtype).view(P, M, C)).sum(1)
        return RenderOutput(logits, weights, weights.sum(1), P * M)

    flat = torch.cat(flat) if flat else torch.zeros((0,), dtype=torch.int64, device=feats.device)
    zero = field.zero_output(dtype=feats.dtype, device=feats.device)
    sigma = zero.density.to(rdtype).expand(P * M).index_put((flat,), out.density.to(rdtype))
    weights = render_weights(sigma.view(P, M), deltas)
    w_ne = weights.reshape(-1)[flat]
    logits = torch.zeros((P, C), dtype=rdtype, device=feats.device).index_add(
        0, flat // M, w_ne[:, None] * out.logits.to(rdtype))
    empty = torch.ones(P * M, dtype=torch.bool, device=feats.device)
    empty[flat] = False
    w_empty = (weights * empty.view(P, M)).sum(1)
    logits = logits + w_empty[:, None] * zero.logits.to(rdtype)
    return RenderOutput(logits, weights, weights.sum(1), int(flat.numel()))


def predict_points(field: NeRFField, sparse, points: torch.Tensor, batch: torch.Tensor | None = None, *,
                   clip: bool = True, grid: VoxelGrid = DEFAULT_GRID,
                   vhash: VoxelHash | None = None) -> FieldOutput:
    """The field at LiDAR points (N, 3) (the L3D_nerf term): logits (N, C) and density (N,).

    Same interpolation + MLP as the ray samples; points are clipped into the grid (clip=True) so that
    each interpolates around the voxel Cylinder3D assigned it to."""
    return field(interpolate_features(sparse, points, batch, clip=clip, grid=grid, vhash=vhash))
