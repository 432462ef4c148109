"""Visibility and the minimum ray cover of one view: pure functions (numpy in, numpy out).

Definitions (README "Rays", schemas/rays.schema.json):

- A point is seen by a view when it projects inside the image, 0 <= u < W and 0 <= v < H with
  (u, v) = K x_cam / z_cam, z_cam > 0, and its distance from the camera centre (its depth along
  its ray) is within [near, far]; the camera is views/T_lidar_cam (capture-time pose).
- A voxel (segprep.voxel_grid, points clipped as Cylinder3D does) is VISIBLE in a view when it
  holds at least one such point.
- A ray TRAVERSES a voxel when at least one of its M samples (`segprep.rays.bundle.sample_points`,
  float64, from the stored float32 direction) falls in that voxel's cell: the sample's UNCLIPPED
  bin index (`VoxelGrid.cartesian_sample_ids`) is the voxel. Samples are not clipped (training reads
  nothing outside the grid); the clipped-in points of the last layers (z >= 2 m, rho >= 50 m) are
  reached through those layers' cells [2, 2.316) m and [50, 50.21) m.
- --min-cover guarantees more: every visible voxel a ray can reach (step 3 below) is traversed by
  a sample at least `margin` (default 1e-3) bins inside its cell on every axis
  (`VoxelGrid.inside_with_margin`), so re-evaluating the samples in float32 (GPU training) finds
  the same voxel.

How the cover is found (`min_cover`):

1. Candidates: one ray through the exact projection of every seen point (duplicates removed).
2. Which visible voxels each candidate traverses, without marching all M samples of every ray:
   a broad phase keeps (ray, voxel) pairs whose pixel lies in the image bounding box of the voxel's
   cell (the projected hull of its annular sector), then an
   exact narrow phase intersects the ray analytically with the cell (z slab, rho annulus, phi
   wedge, each widened by 1e-6 m) and evaluates only the samples inside that interval with the
   exact voxel function. Every sample that lands in a visible voxel is found (the cell contains
   it, up to rounding far below the widening).
3. Voxels no candidate traverses with the margin (a point near a face whose ray's samples step
   over the cell; a top-layer voxel whose points all stand above the cell) get extra rays aimed
   inside them: aim points on ever finer lattices inside the cell (and at its points), projected
   to pixels, until one traverses it. A visible voxel no aim reaches is UNREACHABLE: no ray
   through the image traverses its cell. This is geometry, not a bug: a point above 2 m is seen
   near the image's side edge while the top layer's cell [2, 2.316) m below it lies outside the
   image (the vertical through a point leans in a pitched camera's image). Such voxels stay
   visible and uncovered (`stats["unreachable"]`).
   Only a sampling or grid the user chose (--near / --far / --samples / --grid / --range) whose
   sample distances miss a visible voxel's cell entirely is an error (CoarseSampling, exit 2): a
   denser sampling or a coarser grid fixes it.
4. Set cover: candidates that alone reach some voxel are taken first, then lazy greedy (largest
   number of still uncovered voxels first, ties to the lower candidate index), then picks whose
   voxels are all covered by other picks are dropped, last pick first.
5. Verification: the chosen rays are marched in full (all M samples, exact voxel function); a
   visible voxel left uncovered that is not unreachable raises RuntimeError (a bug).

Everything is deterministic: the same inputs give bit-identical rays in every process.
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass, field

import numpy as np

from segprep.errors import InputError
from segprep.rays.bundle import (
    DEFAULT_FAR,
    DEFAULT_NEAR,
    DEFAULT_SAMPLES,
    apply_matrix,
    sample_distances,
    stored_rays,
    stride_pixels,
)
from segprep.voxel_grid import (
    PRESETS,
    VoxelGrid,
    cartesian_to_cylindrical,
    cylindrical_to_cartesian,
)

DEFAULT_MARGIN = 1e-3  # bins; float32 re-evaluation errors are below 2e-4 bins at 50 m
SLACK = 1e-6  # metres added around every voxel region in the narrow phase (rounding is ~1e-13 m)
PAIR_BUDGET = 1 << 20  # (ray, voxel) pairs per narrow-phase batch


@dataclass(frozen=True)
class Camera:
    """One view's camera: intrinsics, capture-time camera-to-LiDAR transform, image size (H, W)."""

    K: np.ndarray
    T_lidar_cam: np.ndarray
    hw: tuple[int, int]

    @property
    def origin(self) -> np.ndarray:
        """(3,) the camera centre in the LiDAR frame."""
        return np.asarray(self.T_lidar_cam, dtype=np.float64)[:3, 3].copy()

    @property
    def R_lidar_cam(self) -> np.ndarray:
        """(3, 3) camera-to-LiDAR rotation: the camera's axes in the LiDAR frame."""
        return np.asarray(self.T_lidar_cam, dtype=np.float64)[:3, :3]


@dataclass(frozen=True)
class Sampling:
    """Sample distances along rays and the voxel grid they are read from."""

    grid: VoxelGrid
    near: float = DEFAULT_NEAR
    far: float = DEFAULT_FAR
    samples: int = DEFAULT_SAMPLES
    margin: float = DEFAULT_MARGIN

    @property
    def t(self) -> np.ndarray:
        return sample_distances(self.near, self.far, self.samples)

    @property
    def step(self) -> float:
        return (self.far - self.near) / (self.samples - 1)

    @property
    def chosen(self) -> bool:
        """The user chose the sampling or the grid: visible voxels its sample distances miss are the user's to fix."""
        return ((self.near, self.far, self.samples) != (DEFAULT_NEAR, DEFAULT_FAR, DEFAULT_SAMPLES)
                or self.grid not in {VoxelGrid.preset(d) for d in PRESETS})


@dataclass
class ViewRays:
    """What `min_cover` / `stride_rays` return for one view."""

    uv: np.ndarray  # (R, 2) float32
    directions: np.ndarray  # (R, 3) float32
    origin: np.ndarray  # (3,) float64
    visible: int  # visible voxels
    covered: int  # visible voxels traversed by at least one ray
    stats: dict = field(default_factory=dict)
    incidence: tuple | None = None  # on request: (r, v, n_candidates), robust (candidate, visible voxel) pairs


# --------------------------------------------------------------------------------------------
# Visibility
# --------------------------------------------------------------------------------------------

def project_points(points: np.ndarray, cam: Camera, near: float, far: float):
    """(N, 3) LiDAR-frame points -> ((N, 2) pixel coords, (N,) distance from the camera centre,
    (N,) bool seen: inside the image, in front of the camera, distance within [near, far])."""
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    rel = pts - cam.origin
    xc = apply_matrix(cam.R_lidar_cam.T, rel)
    dist = np.sqrt(rel[:, 0] * rel[:, 0] + rel[:, 1] * rel[:, 1] + rel[:, 2] * rel[:, 2])
    w = apply_matrix(np.asarray(cam.K, dtype=np.float64), xc)
    z = xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = w[:, :2] / w[:, 2:3]
    h, wd = cam.hw
    seen = ((z > 0) & (w[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < wd) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            & (dist >= near) & (dist <= far))
    return uv, dist, seen


def visible_voxels(points: np.ndarray, cam: Camera, sampling: Sampling):
    """The view's visible voxels: (sorted unique linear ids, (N,) bool seen, (N, 2) uv, (N,) voxel id of every point)."""
    uv, _, seen = project_points(points, cam, sampling.near, sampling.far)
    ids = np.full(len(uv), -1, dtype=np.int64)
    ids[seen] = sampling.grid.linear_id(sampling.grid.point_voxels(np.asarray(points, dtype=np.float64)[seen, :3]))
    return np.unique(ids[seen]), seen, uv, ids


# --------------------------------------------------------------------------------------------
# Which rays traverse which voxels (broad phase + exact narrow phase)
# --------------------------------------------------------------------------------------------

def _regions(grid: VoxelGrid, ids: np.ndarray) -> dict:
    """Cylindrical bounds of the cells of voxels `ids` (where ray samples land in them)."""
    idx = grid.unravel(ids)
    low, high = grid.voxel_bounds(idx)
    wedge = high[:, 1] - low[:, 1] < 0.9 * np.pi
    trig = {f"{name}_{fn.__name__}": fn(ang)
            for name, ang in (("phi0", low[:, 1]), ("phi1", high[:, 1]), ("phic", 0.5 * (low[:, 1] + high[:, 1])))
            for fn in (np.cos, np.sin)}
    return {
        **trig,
        "lin": ids,
        "rho0": np.maximum(low[:, 0], 0.0), "rho1": high[:, 0],
        "phi0": low[:, 1], "phi1": high[:, 1], "wedge": wedge,
        "z0": low[:, 2], "z1": high[:, 2],
    }


def _image_boxes(reg: dict, cam: Camera) -> np.ndarray:
    """(n, 4) u0, u1, v0, v1: pixel bounding box of each voxel region (whole image when unsure)."""
    n = len(reg["lin"])
    h, w = cam.hw
    box = np.tile(np.array([0.0, w, 0.0, h]), (n, 1))
    wd = reg["wedge"]
    if not wd.any():
        return box
    phi0, phi1 = reg["phi0"][wd], reg["phi1"][wd]
    half = 0.5 * (phi1 - phi0)
    r_in = reg["rho0"][wd]
    r_out = reg["rho1"][wd] / np.cos(half)
    xy = []
    for r, p in ((r_in, phi0), (r_in, phi1), (r_out, phi0), (r_out, phi1)):
        xy.append(np.stack([r * np.cos(p), r * np.sin(p)], axis=1))
    corners = []
    for z in (reg["z0"][wd], reg["z1"][wd]):
        for c in xy:
            corners.append(np.concatenate([c, z[:, None]], axis=1))
    corners = np.stack(corners, axis=1)  # (m, 8, 3)
    m = len(corners)
    flat = corners.reshape(-1, 3) - cam.origin
    xc = apply_matrix(cam.R_lidar_cam.T, flat)
    p = apply_matrix(np.asarray(cam.K, dtype=np.float64), xc)
    zc = xc[:, 2].reshape(m, 8)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (p[:, 0] / p[:, 2]).reshape(m, 8)
        v = (p[:, 1] / p[:, 2]).reshape(m, 8)
    front = (zc > 1e-9).all(axis=1) & (p[:, 2].reshape(m, 8) > 0).all(axis=1)
    # pixels: a ray is tested by its stored pixel, but it travels along its float32-rounded direction,
    # which projects up to ~1e-7 rad * focal length (1e-4 px at 1266 px) away from it
    tol = 0.05
    sub = np.stack([u.min(1) - tol, u.max(1) + tol, v.min(1) - tol, v.max(1) + tol], axis=1)
    sub = np.where(front[:, None], sub, box[wd])
    box[wd] = sub
    box[:, 0:2] = np.clip(box[:, 0:2], 0, w)
    box[:, 2:4] = np.clip(box[:, 2:4], 0, h)
    return box


def _linear_ge(alpha: np.ndarray, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """t-interval where alpha + beta t >= 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        root = -alpha / beta
    lo = np.where(beta > 0, root, -np.inf)
    hi = np.where(beta < 0, root, np.inf)
    never = (beta == 0) & (alpha < 0)
    return np.where(never, np.inf, lo), np.where(never, -np.inf, hi)


def _quadratic_roots(a, b, c):
    """Roots of a t^2 + 2 b t + c with a > 0 and b^2 >= a c (numerically stable); (lo, hi)."""
    disc = np.maximum(b * b - a * c, 0.0)
    q = -(b + np.copysign(np.sqrt(disc), b))
    with np.errstate(divide="ignore", invalid="ignore"):
        r1 = q / a
        r2 = np.where(q != 0, c / q, r1)
    return np.minimum(r1, r2), np.maximum(r1, r2)


def _sample_ranges(origin: np.ndarray, D: np.ndarray, reg: dict, vox: np.ndarray, sampling: Sampling):
    """For pairs (ray D[i], voxel vox[i]): first and last sample index that may fall in the voxel."""
    with np.errstate(invalid="ignore", over="ignore"):
        return _sample_ranges_unchecked(origin, D, reg, vox, sampling)


def _sample_ranges_unchecked(origin, D, reg, vox, sampling):
    ox, oy, oz = (float(c) for c in origin)
    dx, dy, dz = D[:, 0], D[:, 1], D[:, 2]
    s = SLACK
    ta = np.full(len(D), sampling.near)
    tb = np.full(len(D), sampling.far)
    # z slab
    z0, z1 = reg["z0"][vox] - s, reg["z1"][vox] + s
    lo, hi = _linear_ge(oz - z0, dz)  # z >= z0
    ta, tb = np.maximum(ta, lo), np.minimum(tb, hi)
    lo, hi = _linear_ge(z1 - oz, -dz)  # z <= z1
    ta, tb = np.maximum(ta, lo), np.minimum(tb, hi)
    # rho <= rho1 (a disc in the xy plane)
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    r2 = ox * ox + oy * oy
    rho1 = reg["rho1"][vox] + s
    fin = np.isfinite(rho1)
    c1 = np.where(fin, r2 - np.where(fin, rho1, 0.0) ** 2, -1.0)
    moving = a > 1e-18
    reach = b * b - a * c1 >= 0
    lo, hi = _quadratic_roots(np.where(moving, a, 1.0), b, c1)
    lo = np.where(~fin, -np.inf, np.where(moving, np.where(reach, lo, np.inf), np.where(c1 <= 0, -np.inf, np.inf)))
    hi = np.where(~fin, np.inf, np.where(moving, np.where(reach, hi, -np.inf), np.where(c1 <= 0, np.inf, -np.inf)))
    ta, tb = np.maximum(ta, lo), np.minimum(tb, hi)
    # rho >= rho0: remove the open interval where the ray is inside the inner circle (hull of the rest)
    rho0 = np.maximum(reg["rho0"][vox] - s, 0.0)
    c0 = r2 - rho0 * rho0
    inner = moving & (rho0 > 0) & (b * b - a * c0 > 0)
    tl, th = _quadratic_roots(np.where(moving, a, 1.0), b, c0)
    new_a = np.where(ta <= tl, ta, np.maximum(ta, th))
    new_b = np.where(tb >= th, tb, np.minimum(tb, tl))
    ta, tb = np.where(inner, new_a, ta), np.where(inner, new_b, tb)
    stuck = ~moving & (rho0 > 0) & (r2 < rho0 * rho0)
    tb = np.where(stuck, -np.inf, tb)
    # phi wedge: ccw of the phi0 ray, cw of the phi1 ray, on the wedge's side of the origin
    wd = reg["wedge"][vox]
    if wd.any():
        for name, sign in (("phi0", 1.0), ("phi1", -1.0)):
            ex, ey = reg[f"{name}_cos"][vox], reg[f"{name}_sin"][vox]
            lo, hi = _linear_ge(sign * (ex * oy - ey * ox) + s, sign * (ex * dy - ey * dx))
            ta, tb = np.where(wd, np.maximum(ta, lo), ta), np.where(wd, np.minimum(tb, hi), tb)
        ex, ey = reg["phic_cos"][vox], reg["phic_sin"][vox]
        lo, hi = _linear_ge(ex * ox + ey * oy + s, ex * dx + ey * dy)
        ta, tb = np.where(wd, np.maximum(ta, lo), ta), np.where(wd, np.minimum(tb, hi), tb)
    step = sampling.step
    with np.errstate(invalid="ignore"):
        k0 = np.ceil((ta - sampling.near) / step - 1e-6)
        k1 = np.floor((tb - sampling.near) / step + 1e-6)
    k0 = np.clip(np.nan_to_num(k0, nan=sampling.samples, posinf=sampling.samples, neginf=0), 0, sampling.samples)
    k1 = np.clip(np.nan_to_num(k1, nan=-1, posinf=sampling.samples - 1, neginf=-1), -1, sampling.samples - 1)
    k0, k1 = k0.astype(np.int64), k1.astype(np.int64)
    k1 = np.where(tb >= ta, k1, -1)
    return k0, k1


def _expand(starts: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row index and value of the concatenation of ranges starts[i] .. starts[i] + counts[i] - 1."""
    counts = np.maximum(counts, 0)
    total = int(counts.sum())
    rows = np.repeat(np.arange(len(counts)), counts)
    offsets = np.cumsum(counts) - counts
    return rows, starts[rows] + (np.arange(total) - offsets[rows])


def traversals(origin: np.ndarray, directions: np.ndarray, uv: np.ndarray, cam: Camera, voxel_ids: np.ndarray,
               sampling: Sampling, pairs: tuple[np.ndarray, np.ndarray] | None = None):
    """Which of `voxel_ids` the rays traverse.

    `directions` (R, 3) (float32 as stored, promoted) through pixels `uv` (R, 2), from `origin`.
    Returns (ray index, voxel position in voxel_ids, robust) for every traversing pair, sorted by
    ray then voxel; robust = some sample is at least sampling.margin bins inside the voxel.
    `pairs` (ray, voxel position) restricts the test to those pairs (no broad phase).
    """
    grid = sampling.grid
    D = np.asarray(directions, dtype=np.float64)
    voxel_ids = np.asarray(voxel_ids, dtype=np.int64)
    t = sampling.t
    out_r, out_v, out_ok = [], [], []
    reg = _regions(grid, voxel_ids)
    for rays, vox in (_broad_phase(uv, reg, cam) if pairs is None else [pairs]):
        if len(rays) == 0:
            continue
        k0, k1 = _sample_ranges(origin, D[rays], reg, vox, sampling)
        which, k = _expand(k0, k1 - k0 + 1)
        if len(k) == 0:
            continue
        r, v = rays[which], vox[which]
        pos = origin[None, :] + t[k][:, None] * D[r]
        hit = grid.cartesian_sample_ids(pos) == voxel_ids[v]
        if not hit.any():
            continue
        robust = grid.inside_with_margin(cartesian_to_cylindrical(pos[hit]), grid.unravel(voxel_ids[v[hit]]),
                                         sampling.margin)
        out_r.append(r[hit])
        out_v.append(v[hit])
        out_ok.append(robust)
    if not out_r:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0, dtype=bool)
    r, v, ok = np.concatenate(out_r), np.concatenate(out_v), np.concatenate(out_ok)
    key = r * len(voxel_ids) + v
    order = np.lexsort((~ok, key))  # per pair, a robust sample first
    key, ok = key[order], ok[order]
    first = np.ones(len(key), dtype=bool)
    first[1:] = key[1:] != key[:-1]
    key, ok = key[first], ok[first]
    return key // len(voxel_ids), key % len(voxel_ids), ok


def _broad_phase(uv: np.ndarray, reg: dict, cam: Camera, tile: float = 8.0):
    """Batches of (ray, voxel position) pairs whose pixel lies in the voxel's image box.

    Rays are sorted by (pixel column tile, v); a box is a few column tiles, each one v-range.
    """
    box = _image_boxes(reg, cam)
    h, w = cam.hw
    uv = np.asarray(uv, dtype=np.float64)
    n_col = int(np.ceil(w / tile)) + 1
    stride = float(h) + 2.0
    key = np.floor(uv[:, 0] / tile) * stride + uv[:, 1]
    order = np.argsort(key, kind="stable")
    keys = key[order]
    c0 = np.clip(np.floor(box[:, 0] / tile), 0, n_col - 1).astype(np.int64)
    c1 = np.clip(np.floor(box[:, 1] / tile), 0, n_col - 1).astype(np.int64)
    vox_of_col, col = _expand(c0, c1 - c0 + 1)
    lo = np.searchsorted(keys, col * stride + box[vox_of_col, 2], side="left")
    hi = np.searchsorted(keys, col * stride + box[vox_of_col, 3], side="right")
    counts = np.maximum(hi - lo, 0)
    cum = np.cumsum(counts)
    start, n = 0, len(counts)
    while start < n:
        base = cum[start - 1] if start else 0
        stop = max(int(np.searchsorted(cum, base + PAIR_BUDGET, side="right")), start + 1)
        rows, pos = _expand(lo[start:stop], counts[start:stop])
        vox = vox_of_col[rows + start]
        rays = order[pos]
        uu = uv[rays, 0]
        keep = (uu >= box[vox, 0]) & (uu <= box[vox, 1])
        yield rays[keep], vox[keep]
        start = stop


def _positions(origin: np.ndarray, D: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z of origin + t * D (D (R, 3), t (R, M) or (M,)), as separate arrays; element for
    element the same arithmetic as `sample_points`."""
    D = np.asarray(D, dtype=np.float64)
    return tuple(float(origin[c]) + t * D[:, c:c + 1] for c in range(3))


def march(origin: np.ndarray, directions: np.ndarray, sampling: Sampling, chunk: int = 1024) -> np.ndarray:
    """Brute force: the voxel id of every sample of every ray, (R, M) int64, -1 outside the grid."""
    grid = sampling.grid
    t = sampling.t[None, :]
    ids = []
    for s in range(0, len(directions), chunk):
        x, y, z = _positions(origin, directions[s:s + chunk], t)
        ids.append(grid.sample_ids(np.sqrt(x * x + y * y), np.arctan2(y, x), z))
    return np.concatenate(ids) if ids else np.zeros((0, sampling.samples), np.int64)


def marched_cover(origin: np.ndarray, directions: np.ndarray, voxel_ids: np.ndarray, sampling: Sampling):
    """Brute force: which of `voxel_ids` the rays traverse at all, and which with the margin."""
    grid = sampling.grid
    ids = march(origin, directions, sampling)
    lut = np.zeros(grid.n_voxels + 1, dtype=bool)  # the extra last entry is looked up by id -1
    lut[voxel_ids] = True
    r, m = np.nonzero(lut[ids])
    hit_ids = ids[r, m]
    D = np.asarray(directions, dtype=np.float64)[r]
    pos = origin[None, :] + sampling.t[m][:, None] * D
    robust = grid.inside_with_margin(cartesian_to_cylindrical(pos), grid.unravel(hit_ids), sampling.margin)
    return np.unique(hit_ids), np.unique(hit_ids[robust])


# --------------------------------------------------------------------------------------------
# Set cover
# --------------------------------------------------------------------------------------------

def greedy_cover(rays: np.ndarray, vox: np.ndarray, n_rays: int, n_vox: int) -> list[int]:
    """A small set of rays (their indices in 0 .. n_rays-1) covering every voxel some ray covers, from the
    (ray, voxel) pairs rays (P,) int64 and vox (P,) int64 in 0 .. n_vox-1, distinct and sorted by ray.

    Forced picks (a voxel only one ray covers), lazy greedy, then redundant picks pruned.
    """
    if len(rays) == 0:
        return []
    ptr = np.searchsorted(rays, np.arange(n_rays + 1))
    holders = np.bincount(vox, minlength=n_vox)
    covered = np.zeros(n_vox, dtype=bool)
    forced = np.unique(rays[holders[vox] == 1])
    picks: list[int] = forced.tolist()
    covered[vox[np.isin(rays, forced)]] = True
    gains = np.bincount(rays, weights=~covered[vox], minlength=n_rays).astype(np.int64)
    heap = [(-g, r) for r, g in enumerate(gains.tolist()) if g > 0]
    heapq.heapify(heap)
    reachable = np.zeros(n_vox, dtype=bool)
    reachable[vox] = True
    remaining = int(np.count_nonzero(reachable & ~covered))
    bounds = ptr.tolist()
    while heap and remaining:  # lazy: a popped ray's gain is recounted; it is picked if still the largest
        _, r = heapq.heappop(heap)
        members = vox[bounds[r]:bounds[r + 1]]
        new = members[~covered[members]]
        if len(new) == 0:
            continue
        if heap and len(new) < -heap[0][0]:
            heapq.heappush(heap, (-len(new), r))
            continue
        picks.append(r)
        covered[new] = True
        remaining -= len(new)
    # prune: drop picks whose voxels other picks cover, last pick first
    count = np.zeros(n_vox, dtype=np.int64)
    pick_arr = np.array(picks, dtype=np.int64)
    lens = ptr[pick_arr + 1] - ptr[pick_arr]
    _, flat = _expand(ptr[pick_arr], lens)
    np.add.at(count, vox[flat], 1)
    keep = np.ones(len(picks), dtype=bool)
    for i in range(len(picks) - 1, len(forced) - 1, -1):
        members = vox[ptr[picks[i]]:ptr[picks[i] + 1]]
        if (count[members] >= 2).all():
            count[members] -= 1
            keep[i] = False
    return [p for p, k in zip(picks, keep) if k]


# --------------------------------------------------------------------------------------------
# Rays aimed inside voxels no candidate reaches
# --------------------------------------------------------------------------------------------

def _lattice(n: int) -> np.ndarray:
    """(n^3, 3) fractions of a cell, centre first (then outwards)."""
    f = (np.arange(n) + 0.5) / n
    lat = np.stack(np.meshgrid(f, f, f, indexing="ij"), axis=-1).reshape(-1, 3)
    return lat[np.argsort(np.abs(lat - 0.5).sum(1), kind="stable")]


def distance_bounds(origin: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V,) least and greatest distance from `origin` (3,) (LiDAR frame) to the cylindrical cells [lo, hi]
    (V, 3) (rho, phi, z; phi width up to 2 pi). Exact: the squared distance is a rho-phi term plus a z term."""
    r, phi_c, z_c = float(np.hypot(origin[0], origin[1])), float(np.arctan2(origin[1], origin[0])), float(origin[2])
    d0 = np.mod(lo[:, 1] - phi_c + np.pi, 2 * np.pi) - np.pi  # the cell's angle from the origin's, in [-pi, pi)
    d1 = d0 + (hi[:, 1] - lo[:, 1])
    cos_max = np.where(((d0 <= 0) & (d1 >= 0)) | (d1 >= 2 * np.pi), 1.0, np.maximum(np.cos(d0), np.cos(d1)))
    cos_min = np.where(d1 >= np.pi, -1.0, np.minimum(np.cos(d0), np.cos(d1)))

    def planar(rho, c):  # squared distance in the xy plane, from the origin to (rho, an angle of cosine c)
        return np.maximum(rho * rho - 2 * rho * r * c + r * r, 0.0)

    near_rho = np.clip(r * cos_max, lo[:, 0], hi[:, 0])
    near_z, far_z = np.clip(z_c, lo[:, 2], hi[:, 2]) - z_c, np.maximum(np.abs(lo[:, 2] - z_c), np.abs(hi[:, 2] - z_c))
    d_min = np.sqrt(planar(near_rho, cos_max) + near_z ** 2)
    d_max = np.sqrt(np.maximum(planar(lo[:, 0], cos_min), planar(hi[:, 0], cos_min)) + far_z ** 2)
    return d_min, d_max


def unsampled_voxels(voxels: np.ndarray, cam: Camera, sampling: Sampling) -> np.ndarray:
    """(V,) bool: voxels (linear ids) whose cells no sample distance reaches from the camera centre, whatever the
    ray: no ray can traverse them."""
    lo, hi = sampling.grid.voxel_bounds(sampling.grid.unravel(np.asarray(voxels, dtype=np.int64)))
    d_min, d_max = distance_bounds(cam.origin, lo, hi)
    t = sampling.t
    return np.searchsorted(t, d_min, side="left") == np.searchsorted(t, d_max, side="right")


class CoarseSampling(InputError):
    """The user's sampling (--near / --far / --samples) or grid (--grid / --range) misses visible voxels: no sample
    distance reaches their cells."""


def _coarse_sampling(voxels: np.ndarray, cam: Camera, sampling: Sampling) -> CoarseSampling:
    """The error for visible voxels (sorted linear ids) whose cells no sample distance of the user's sampling reaches."""
    grid, s, lin = sampling.grid, sampling, int(voxels[0])
    lo, hi = grid.voxel_bounds(grid.unravel(voxels[:1]))
    d_min, d_max = distance_bounds(cam.origin, lo, hi)
    return CoarseSampling(None, f"visible voxel {tuple(grid.unravel(np.array([lin]))[0].tolist())} (id {lin}) cannot "
                                f"be traversed by any ray of the image (camera at {cam.origin.round(3).tolist()}; "
                                f"{len(voxels)} such voxels; its cell lies {d_min[0]:.3f}-{d_max[0]:.3f} m from the "
                                f"camera): the samples of --near {s.near:g} --far {s.far:g} --samples {s.samples} "
                                f"({(s.far - s.near) / (s.samples - 1):.3g} m apart) miss it; sample the voxels' range "
                                "more densely, or use a coarser --grid")


def aimed_rays(voxels: np.ndarray, points: np.ndarray, point_ids: np.ndarray, cam: Camera, sampling: Sampling,
               levels=(3, 5, 9, 17, 33), per_voxel: int = 3,
               batch: int = 1 << 18) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stored rays (uv float32, directions float32) aimed inside the cells of `voxels`, up to
    `per_voxel` per voxel, each traversing its voxel with the margin, and the sorted ids of the voxels
    no aim reaches (unreachable: module docstring, step 3).

    Aim points: the voxel's points that lie in its cell, then n^3 lattices over the cell for n in
    `levels` (a level is tried only for voxels the previous ones did not reach). Voxels whose cells
    no sample distance reaches are unreachable at once; with the user's sampling they are an error
    (CoarseSampling).
    """
    grid = sampling.grid
    voxels = np.asarray(voxels, dtype=np.int64)
    out_uv, out_d = [np.zeros((0, 2), np.float32)], [np.zeros((0, 3), np.float32)]
    if not len(voxels):
        return out_uv[0], out_d[0], voxels
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    pending = np.sort(voxels)
    hopeless = unsampled_voxels(pending, cam, sampling)  # found at once, not after every lattice level
    if hopeless.any() and sampling.chosen:
        raise _coarse_sampling(pending[hopeless], cam, sampling)
    unreachable, pending = pending[hopeless], pending[~hopeless]
    # first the points themselves (those inside their voxel's cell), then lattices
    sel = np.isin(point_ids, pending)
    sel[sel] = grid.cartesian_sample_ids(pts[sel]) == point_ids[sel]
    stages = [("points", pts[sel], point_ids[sel])] + [("lattice", n, None) for n in levels]
    for kind, a, b in stages:
        if not len(pending):
            break
        if kind == "points":
            aims, owner_ids = a, b
        else:
            lat = _lattice(a)
            lo, hi = grid.voxel_bounds(grid.unravel(pending))
            cyl = lo[:, None, :] + lat[None, :, :] * (hi - lo)[:, None, :]
            aims = cylindrical_to_cartesian(cyl.reshape(-1, 3))
            owner_ids = np.repeat(pending, len(lat))
        if not len(aims):
            continue
        uv, _, seen = project_points(aims, cam, -np.inf, np.inf)
        aims_uv, owner_ids = uv[seen], owner_ids[seen]
        if not len(aims_uv):
            continue
        stage_uv, stage_d, hit_r, hit_v = [], [], [], []
        for s0 in range(0, len(aims_uv), batch):
            uv32, d32 = stored_rays(cam.K, cam.T_lidar_cam, cam.hw, aims_uv[s0:s0 + batch])
            pos = np.searchsorted(pending, owner_ids[s0:s0 + batch])
            r, v, ok = traversals(cam.origin, d32, uv32, cam, pending, sampling, pairs=(np.arange(len(uv32)), pos))
            hit_r.append(r[ok] + s0)
            hit_v.append(v[ok])
            stage_uv.append(uv32)
            stage_d.append(d32)
        r, v = np.concatenate(hit_r), np.concatenate(hit_v)
        if not len(r):
            continue
        order = np.lexsort((r, v))  # per voxel, its aims in aim order
        r, v = r[order], v[order]
        first = np.r_[True, v[1:] != v[:-1]]
        rank = np.arange(len(v)) - np.maximum.accumulate(np.where(first, np.arange(len(v)), 0))
        take = np.sort(r[rank < per_voxel])
        out_uv.append(np.concatenate(stage_uv)[take])
        out_d.append(np.concatenate(stage_d)[take])
        reached = np.zeros(len(pending), dtype=bool)
        reached[v] = True
        pending = pending[~reached]
    return np.concatenate(out_uv), np.concatenate(out_d), np.union1d(unreachable, pending)


# --------------------------------------------------------------------------------------------
# The two modes
# --------------------------------------------------------------------------------------------

def min_cover(points: np.ndarray, cam: Camera, sampling: Sampling, return_incidence: bool = False) -> ViewRays:
    """The fewest rays we can find such that every visible voxel a ray can reach is traversed (with the margin)."""
    clock = time.perf_counter
    t0 = clock()
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    vis, seen, uv_all, ids = visible_voxels(pts, cam, sampling)
    origin = cam.origin
    uv32, d32 = stored_rays(cam.K, cam.T_lidar_cam, cam.hw, uv_all[seen])
    # duplicates (same stored pixel) are one candidate
    key = uv32.view(np.uint32).astype(np.uint64)
    key = (key[:, 0] << np.uint64(32)) | key[:, 1]
    _, first = np.unique(key, return_index=True)
    first.sort()
    uv32, d32 = uv32[first], d32[first]
    t1 = clock()
    r, v, ok = traversals(origin, d32, uv32, cam, vis, sampling)
    r, v = r[ok], v[ok]
    t2 = clock()
    reached = np.zeros(len(vis), dtype=bool)
    reached[v] = True
    missing = vis[~reached]
    n_aimed = len(missing)
    n_aimed_rays = 0
    unreachable = missing[:0]
    if n_aimed:
        extra_uv, extra_d, unreachable = aimed_rays(missing, pts, ids, cam, sampling)
        base = len(uv32)
        n_aimed_rays = len(extra_uv)
        er, ev, eok = traversals(origin, extra_d, extra_uv, cam, vis, sampling)
        uv32 = np.concatenate([uv32, extra_uv])
        d32 = np.concatenate([d32, extra_d])
        r = np.concatenate([r, er[eok] + base])
        v = np.concatenate([v, ev[eok]])
        order = np.lexsort((v, r))
        r, v = r[order], v[order]
    t3 = clock()
    picks = np.array(greedy_cover(r, v, len(uv32), len(vis)), dtype=np.int64)
    picks.sort()
    t4 = clock()
    out_uv, out_d = uv32[picks], d32[picks]
    covered, unreachable = _covered(origin, out_d, np.setdiff1d(vis, unreachable), vis, sampling)
    t5 = clock()
    stats = {"candidates": len(first) + n_aimed_rays, "aimed": n_aimed, "aimed_rays": n_aimed_rays,
             "unreachable": int(len(unreachable)),
             "seen_points": int(seen.sum()),
             "pairs": int(len(r)), "ms": {"visible": 1e3 * (t1 - t0), "traverse": 1e3 * (t2 - t1),
                                          "aim": 1e3 * (t3 - t2), "cover": 1e3 * (t4 - t3),
                                          "verify": 1e3 * (t5 - t4)}}
    return ViewRays(out_uv, out_d, origin, int(len(vis)), covered, stats,
                    (r, v, len(uv32)) if return_incidence else None)


def _covered(origin, d32, reachable, vis, sampling: Sampling) -> tuple[int, np.ndarray]:
    """(how many visible voxels (`vis`) the rays traverse, the visible voxels they do not traverse with the margin),
    by marching every sample; every `reachable` one must be traversed with the margin (RuntimeError otherwise: the
    cover is checked, not trusted). The others' aims may have reached a voxel its own did not: only those left are
    unreachable."""
    exact, strong = marched_cover(origin, d32, vis, sampling)
    lost = np.setdiff1d(reachable, strong)
    if len(lost):
        raise RuntimeError(f"ray cover misses {len(lost)} of {len(reachable)} reachable visible voxels "
                           f"(e.g. id {int(lost[0])}): a bug")
    return int(len(exact)), np.setdiff1d(vis, strong)


def stride_rays(points: np.ndarray, cam: Camera, sampling: Sampling, stride: int) -> ViewRays:
    """Rays through the pixel centres of a regular grid, and how many visible voxels they traverse."""
    t0 = time.perf_counter()
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    vis, seen, _, _ = visible_voxels(pts, cam, sampling)
    uv32, d32 = stored_rays(cam.K, cam.T_lidar_cam, cam.hw, stride_pixels(cam.hw, stride))
    _, v, _ = traversals(cam.origin, d32, uv32, cam, vis, sampling)
    covered = int(len(np.unique(v)))
    stats = {"candidates": int(len(uv32)), "aimed": 0, "seen_points": int(seen.sum()), "pairs": int(len(v)),
             "ms": {"total": 1e3 * (time.perf_counter() - t0)}}
    return ViewRays(uv32, d32, cam.origin, int(len(vis)), covered, stats)
