"""Trilinear interpolation of sparse cylindrical voxel features at arbitrary 3D positions.

Grid: `segprep.voxel_grid.VoxelGrid` (the one definition rays and training share; Cylinder3D's
[240, 180, 20] over (0, -pi, -4) .. (50, pi, 2), interval = (hi - lo) / (size - 1)). Voxel (i, j, k)'s
centre is lo + (idx + 0.5) * interval (`VoxelGrid.voxel_centre`).

Interpolation. The continuous coordinate relative to voxel CENTRES is u = (q - lo) / interval - 0.5
for q = (rho, phi, z); the 8 neighbours are floor(u) + {0, 1} per axis with the usual trilinear
weights. So the result is the voxel's own feature at its centre, linear in each axis between centres,
and a neighbour that is not in the sparse tensor contributes zero. `VoxelGrid.trilinear_corners` is
the numpy reference of the same corners and weights (tests check they agree).

phi wraps (periodic grids, every preset). One turn spans `VoxelGrid.phi_period_bins` = 179 bins (the
(size - 1) interval), not the grid size 180: neighbour j indices are taken modulo 179, and since u runs
continuously across the seam (u = -0.5 at phi = -pi is u = 178.5 at phi = +pi) the weights are
continuous there too. Bin 179 is always empty (segprep.voxel_grid folds phi == pi into bin 0) and is
never read. A grid whose phi range is narrower than 2 pi is treated like rho and z.

Outside the rho / z range (no clipping for ray samples). Neighbour indices outside [0, size) in rho
or z are absent, i.e. zero, exactly like an empty voxel: features fade linearly to zero over the half
voxel past the outermost centres and are zero (the field then predicts MLP(0), as in empty space) for
samples more than one voxel outside. Clipping ray samples into the grid (as Cylinder3D clips points)
would smear the outermost voxel layer along every ray leaving the grid (all upward rays leave through
z = 2), so ray samples are never clipped. Labeled LiDAR points are clipped (`clip=True`) so that a point
interpolates around the voxel Cylinder3D binned it in: on rho and z, a point at or past `hi` sits at the
last voxel's centre (that voxel holds only clipped points: the (size - 1) interval puts its cell past
`hi`), and one below the first centre at the first voxel's.

Agreement with the rays module (segprep.voxel_grid / segprep.rays.cover): a ray sample TRAVERSES the
voxel of its unclipped bin index when that index is inside the grid (`VoxelGrid.sample_ids`); that
voxel is always among the sample's 8 corners here, with weight >= 1/8 (>= 1/2 per axis), so every
voxel the ray cover counts as traversed contributes to some sample's feature; samples outside the grid
traverse nothing there and see only the fade-out of the outermost centres here.

Lookup: a dense (B, X, Y, Z) int32 table of row numbers (-1 = absent; 3.5 MB per scan for the preset
grid) is an O(1) perfect hash of the sparse tensor's indices; grids too large for that use a sorted
key array and binary search (same results).
"""

from __future__ import annotations

import numpy as np
import torch

from segprep.model.sparse import linear_key
from segprep.voxel_grid import VoxelGrid

__all__ = [
    "DEFAULT_GRID",
    "VoxelHash",
    "gather_trilinear",
    "interpolate_features",
    "nonempty",
    "to_cylindrical",
    "trilinear_corners",
]

# corner order: bit 2 = rho (+1), bit 1 = phi (+1), bit 0 = z (+1) (= VoxelGrid.trilinear_corners' order)
_CORNERS = torch.tensor([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], dtype=torch.int64)

DENSE_TABLE_MAX_CELLS = 1 << 28  # above this many B*X*Y*Z cells use binary search instead of a table

DEFAULT_GRID = VoxelGrid.preset("nuscenes")


def phi_period(grid: VoxelGrid) -> int | None:
    """Bins per turn when phi wraps (179 for the presets), None for a non-periodic phi range."""
    if not grid.periodic_phi:
        return None
    per = grid.phi_period_bins
    if per is None:
        raise ValueError(f"phi interval {grid.interval[1]} does not tile 2 pi in a whole number of bins "
                         f"<= {grid.size[1]}: trilinear interpolation cannot wrap")
    return per


def to_cylindrical(xyz: torch.Tensor) -> torch.Tensor:
    """(..., 3) Cartesian (LiDAR frame) -> (..., 3) (rho, phi, z), phi = atan2(y, x) in [-pi, pi]."""
    x, y, z = xyz.unbind(-1)
    return torch.stack([torch.hypot(x, y), torch.atan2(y, x), z], dim=-1)


class VoxelHash:
    """Row lookup for a sparse tensor's voxel indices (batch, i, j, k) -> row, -1 where absent.

    `sparse` is anything with `.indices` (N, 4) int (batch, i, j, k; unique rows), `.spatial_shape`
    and `.batch_size` (segprep.model.sparse.SparseTensor). The rows need not be sorted."""

    def __init__(self, sparse, grid: VoxelGrid = DEFAULT_GRID):
        shape = tuple(int(s) for s in sparse.spatial_shape)
        if shape != tuple(grid.size):
            raise ValueError(f"sparse tensor spatial_shape {shape} != grid size {tuple(grid.size)}")
        self.grid = grid
        self.period = phi_period(grid)
        self.shape = shape
        self.batch_size = int(sparse.batch_size)
        self.device = sparse.indices.device
        self.num_rows = sparse.indices.shape[0]
        X, Y, Z = shape
        key = linear_key(sparse.indices, shape)
        cells = self.batch_size * X * Y * Z
        self._dense = cells <= DENSE_TABLE_MAX_CELLS
        if self._dense:
            table = torch.full((cells,), -1, dtype=torch.int32, device=self.device)
            table[key] = torch.arange(self.num_rows, dtype=torch.int32, device=self.device)
            self.table = table
        else:
            self.keys, self.order = torch.sort(key)
        self._dual = None

    def _key(self, b, i, j, k):
        X, Y, Z = self.shape
        return ((b * X + i) * Y + j) * Z + k

    def lookup(self, b: torch.Tensor, i: torch.Tensor, j: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """Rows (int64, -1 = absent) of voxels (b, i, j, k); indices outside the grid are absent (for a
        periodic phi, wrap j into [0, period) first)."""
        X, Y, Z = self.shape
        inside = (i >= 0) & (i < X) & (j >= 0) & (j < Y) & (k >= 0) & (k < Z) & (b >= 0) & (b < self.batch_size)
        key = self._key(b, i.clamp(0, X - 1), j.clamp(0, Y - 1), k.clamp(0, Z - 1))
        if self._dense:
            rows = self.table[key].to(torch.int64)
        elif self.num_rows == 0:
            rows = torch.full_like(key, -1)
        else:
            pos = torch.searchsorted(self.keys, key).clamp_(max=self.num_rows - 1)
            rows = torch.where(self.keys[pos] == key, self.order[pos], -1)
        return torch.where(inside, rows, -1)

    def dual_occupancy(self) -> torch.Tensor:
        """(B, X + 3, Yd, Z + 3) bool: cell [b, a + 2, c', e + 2] is True iff any of the 8 voxels
        (a..a+1, c..c+1, e..e+1) of batch b is present, for base corners a in [-1, X - 1], e in
        [-1, Z - 1]; the first and last slabs are False padding, so clamped indices read False. For a
        periodic phi Yd = period and c' = c mod period; otherwise Yd = Y + 3 and c' = c + 2 like rho
        and z. Built once, ~1 byte per voxel."""
        if self._dual is None:
            X, Y, Z = self.shape
            if self._dense:
                present = (self.table >= 0).view(self.batch_size, X, Y, Z)
            else:
                present = torch.zeros((self.batch_size * X * Y * Z,), dtype=torch.bool, device=self.device)
                present[self.keys] = True
                present = present.view(self.batch_size, X, Y, Z)
            per = self.period
            Yo = per if per is not None else Y + 4
            occ = torch.zeros((self.batch_size, X + 4, Yo, Z + 4), dtype=torch.bool, device=self.device)
            if per is not None:
                occ[:, 2:X + 2, :, 2:Z + 2] = present[:, :, :per]
            else:
                occ[:, 2:X + 2, 2:Y + 2, 2:Z + 2] = present
            d = occ[:, :-1] | occ[:, 1:]  # d[a'] = occ[a'] | occ[a' + 1]
            d = d | torch.roll(d, shifts=-1, dims=2) if per is not None else d[:, :, :-1] | d[:, :, 1:]
            self._dual = d[..., :-1] | d[..., 1:]  # index a + 2 covers voxels a, a + 1 (occ index i + 2 = voxel i)
        return self._dual


def _continuous(grid: VoxelGrid, positions: torch.Tensor, clip: bool):
    """(S, 3) Cartesian -> (base (S, 3) int64, frac (S, 3)) relative to voxel centres."""
    dtype = positions.dtype if positions.dtype == torch.float64 else torch.float32
    q = to_cylindrical(positions.to(dtype))
    lo = torch.tensor(grid.lo, dtype=dtype, device=positions.device)
    iv = torch.tensor(np.asarray(grid.interval), dtype=dtype, device=positions.device)
    u = (q - lo) / iv - 0.5
    if clip:  # as Cylinder3D bins points: past hi the last voxel (only clipped values reach it), below the
        # first centre the first; a periodic phi needs no clip (corners wrap)
        hi = torch.tensor(grid.hi, dtype=dtype, device=positions.device)
        last = torch.tensor(grid.size, dtype=dtype, device=positions.device) - 1
        axes = torch.tensor([True, not grid.periodic_phi, True], device=positions.device)
        u = torch.where(axes & (q >= hi), last, torch.where(axes, u.clamp(min=0), u))
    base = torch.floor(u)
    return base.to(torch.int64), u - base


@torch.no_grad()
def trilinear_corners(vhash: VoxelHash, positions: torch.Tensor, batch: torch.Tensor, clip: bool = False,
                      dtype: torch.dtype = torch.float32):
    """Neighbour rows and trilinear weights of S positions.

    positions (S, 3) Cartesian in the LiDAR frame, batch (S,) int (scan of each position).
    Returns rows (S, 8) int64 (absent neighbours -> row 0) and weights (S, 8) in accumulation_dtype(dtype)
    (pass the features' dtype; absent -> 0), so Σ_c weights[:, c] * features[rows[:, c]] is the interpolated
    feature. No gradient (the geometry is fixed; gradients reach the features through `gather_trilinear`)."""
    dtype = accumulation_dtype(dtype)
    base, frac = _continuous(vhash.grid, positions, clip)
    corners = _CORNERS.to(positions.device)
    idx = base[:, None, :] + corners[None]  # (S, 8, 3)
    b = batch.to(torch.int64)[:, None].expand(-1, 8)
    j = idx[..., 1] if vhash.period is None else torch.remainder(idx[..., 1], vhash.period)
    rows = vhash.lookup(b, idx[..., 0], j, idx[..., 2])
    f = frac.to(dtype)[:, None, :]  # (S, 1, 3)
    c = corners.to(dtype)[None]
    w = torch.where(c > 0, f, 1 - f).prod(-1)  # (S, 8)
    absent = rows < 0
    return rows.masked_fill_(absent, 0), w.masked_fill_(absent, 0)


@torch.no_grad()
def nonempty(vhash: VoxelHash, positions: torch.Tensor, batch: torch.Tensor) -> torch.Tensor:
    """(S,) bool: True where at least one of the 8 neighbours of a ray sample (not clipped) is present (one
    table read per sample). batch values must be in [0, batch_size)."""
    base, _ = _continuous(vhash.grid, positions, False)
    dual = vhash.dual_occupancy()
    _, A, Yd, E = dual.shape
    a = (base[:, 0] + 2).clamp_(0, A - 1)
    c = torch.remainder(base[:, 1], Yd) if vhash.period is not None else (base[:, 1] + 2).clamp_(0, Yd - 1)
    e = (base[:, 2] + 2).clamp_(0, E - 1)
    flat = ((batch.to(torch.int64) * A + a) * Yd + c) * E + e
    return dual.view(-1)[flat]


class _TrilinearGather(torch.autograd.Function):
    """out[s] = Σ_c w[s, c] * F[rows[s, c]]; saves only rows and weights (no (S, 8, F) tensor).

    Sums are accumulated in float32 also for bf16 / fp16 features (AMP): a voxel near a camera receives the
    gradient of thousands of samples, which CUDA's low-precision atomic adds would round away one by one."""

    @staticmethod
    def forward(ctx, features, rows, weights):
        acc = accumulation_dtype(features.dtype)
        out = torch.zeros((rows.shape[0], features.shape[1]), dtype=acc, device=features.device)
        for c in range(rows.shape[1]):
            out.addcmul_(features.index_select(0, rows[:, c]), weights[:, c:c + 1])
        ctx.save_for_backward(rows, weights)
        ctx.num_rows = features.shape[0]
        return out.to(features.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        rows, weights = ctx.saved_tensors
        grad = None
        if ctx.needs_input_grad[0]:
            acc = accumulation_dtype(grad_out.dtype)
            g = grad_out.to(acc)
            grad = torch.zeros((ctx.num_rows, g.shape[1]), dtype=acc, device=g.device)
            for c in range(rows.shape[1]):
                grad.index_add_(0, rows[:, c], g * weights[:, c:c + 1])
            grad = grad.to(grad_out.dtype)
        return grad, None, None


def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """float32 for bf16 / fp16 / float32 features (the interpolation weights and sums), float64 for float64."""
    return torch.promote_types(dtype, torch.float32)


def gather_trilinear(features: torch.Tensor, rows: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """(N, F) voxel features, (S, 8) rows and weights from `trilinear_corners` -> (S, F) in the features' dtype
    (summed in float32)."""
    return _TrilinearGather.apply(features, rows, weights.to(accumulation_dtype(features.dtype)))


def interpolate_features(sparse, positions: torch.Tensor, batch: torch.Tensor | None = None, *, clip: bool = False,
                         grid: VoxelGrid = DEFAULT_GRID, vhash: VoxelHash | None = None) -> torch.Tensor:
    """Trilinearly interpolated features (S, F) of `sparse` at positions (S, 3) (LiDAR frame).

    batch (S,) int: scan of each position (default all 0). clip=False for ray samples (outside the grid
    fades to zero), True for LiDAR points (clipped into the grid as Cylinder3D voxelises them)."""
    if vhash is None:
        vhash = VoxelHash(sparse, grid)
    if batch is None:
        batch = torch.zeros(positions.shape[0], dtype=torch.int64, device=positions.device)
    rows, w = trilinear_corners(vhash, positions, batch, clip=clip, dtype=sparse.features.dtype)
    return gather_trilinear(sparse.features, rows, w)
