"""The cylindrical voxel grid of Cylinder3D / LaserMix: the one definition rays and training share.

Coordinates (rho, phi, z): rho = sqrt(x^2 + y^2), phi = atan2(y, x), z, in the LiDAR frame.
A grid is `size` = (n_rho, n_phi, n_z) bins over `lo` = (rho, phi, z)_min .. `hi` = (rho, phi, z)_max.

Off-by-one, kept on purpose. As in Cylinder3D (xinge008/Cylinder3D) and mmdetection3d's
cylinder3d.py, the bin width is

    interval = (hi - lo) / (size - 1)          (not / size)

and a point's bin is floor((clip(p, lo, hi) - lo) / interval). Both code bases do this, and
trained weights depend on it, so segprep does too. Consequences: bins 0 .. size-2 tile [lo, hi);
the last bin (size-1) starts at `hi` and only ever receives clipped values, i.e. everything at or
beyond `hi` (rho >= 50 m, z >= 2 m for the presets); values below `lo` are clipped into bin 0.

phi is periodic. When the phi range spans the full circle (hi - lo >= 2 pi, as in every preset),
phi is taken modulo 2 pi into [lo, lo + 2 pi) before binning. Inside the window nothing changes,
so this is bit-for-bit Cylinder3D for every point except phi == pi exactly (y == +0.0, x < 0;
the synthetic scans have a few dozen such points per scan), which Cylinder3D puts in the otherwise
unused extra bin n_phi - 1 and segprep wraps to bin 0 (likewise the rare angle that rounds into that
bin). With the presets, phi bins 0 .. 178 therefore cover the circle and bin 179 (the off-by-one's
extra bin) is always empty: Cylinder3D's bin 179 can only be reached by a measure-zero set, so no
ray could ever traverse it. A phi range narrower than 2 pi is clipped like rho and z.

Points are clipped (Cylinder3D); ray SAMPLES ARE NOT. A sample traverses the voxel of its
unclipped bin index floor((p - lo) / interval) when that index lies inside the grid on every axis,
i.e. when p lies in [lo, lo + size * interval) = [lo, hi + interval) (rho < 50.21 m and
-4 <= z < 2.316 m for the presets; phi always, after wrapping); a sample outside traverses no
voxel. This is exactly what training does (segprep/nerf/interpolate.py): it interpolates the
sparse voxel features trilinearly over the voxel centres at the unclipped sample position, corners
outside the grid hold no features, so a sample outside the grid sees nothing but the fade-out of the
outermost centres. Clipping samples would smear the outermost layer along every ray that leaves
the grid (every upward ray leaves through z = 2 m).

The off-by-one makes this consistent with the clipped points: the last bin of each axis is a
full-size cell [hi, hi + interval) for samples, and it holds every point at or beyond `hi` (the
tops of buildings and trees above z = 2 m land in z bin 19, whose cell z in [2, 2.316) m rays
reach below them). Bin 0 likewise holds the points below `lo` (z < -4 m), in its cell [lo, lo + interval).

A sample that falls in voxel v always has v among its 8 trilinear corners, with weight >= 1/8
(>= 1/2 per axis), so "a ray traverses v" means v's features enter that sample's feature.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from segprep.errors import InputError

TWO_PI = 2.0 * np.pi

# LaserMix's Cylinder3D settings for all three datasets (its configs' grid_size and min/max volume space).
PRESETS = {
    "nuscenes": ((240, 180, 20), (0.0, -np.pi, -4.0), (50.0, np.pi, 2.0)),
    "semantickitti": ((240, 180, 20), (0.0, -np.pi, -4.0), (50.0, np.pi, 2.0)),
    "scribblekitti": ((240, 180, 20), (0.0, -np.pi, -4.0), (50.0, np.pi, 2.0)),
}


@dataclass(frozen=True)
class VoxelGrid:
    """A cylindrical grid: `size` bins per axis over `lo` .. `hi` in (rho, phi, z)."""

    size: tuple[int, int, int]
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self) -> None:
        size = tuple(int(s) for s in self.size)
        lo = tuple(float(x) for x in self.lo)
        hi = tuple(float(x) for x in self.hi)
        if len(size) != 3 or len(lo) != 3 or len(hi) != 3:
            raise InputError(None, "a cylindrical grid needs 3 sizes and a range of 6 numbers")
        if min(size) < 2:
            raise InputError(None, f"grid sizes must be at least 2 per axis, got {list(size)}")
        if not all(np.isfinite(lo + hi)) or not all(a < b for a, b in zip(lo, hi)):
            raise InputError(None, f"grid range needs finite min < max per axis, got {list(lo)} - {list(hi)}")
        if lo[0] < 0:
            raise InputError(None, f"the rho range must start at 0 or above, got {lo[0]}")
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    # ---- construction ---------------------------------------------------------------------

    @classmethod
    def preset(cls, dataset: str) -> VoxelGrid:
        size, lo, hi = PRESETS[dataset]
        return cls(size, lo, hi)

    def to_json(self) -> dict:
        return {"size": list(self.size), "lo": list(self.lo), "hi": list(self.hi)}

    @classmethod
    def from_json(cls, doc: dict) -> VoxelGrid:
        """The inverse of `to_json`."""
        return cls(tuple(doc["size"]), tuple(doc["lo"]), tuple(doc["hi"]))

    # ---- derived constants ----------------------------------------------------------------

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.size))

    @property
    def lo_arr(self) -> np.ndarray:
        return np.array(self.lo, dtype=np.float64)

    @property
    def hi_arr(self) -> np.ndarray:
        return np.array(self.hi, dtype=np.float64)

    @property
    def interval(self) -> np.ndarray:
        """(3,) bin widths, (hi - lo) / (size - 1): Cylinder3D's off-by-one (see the module doc)."""
        return (self.hi_arr - self.lo_arr) / (np.array(self.size, dtype=np.float64) - 1)

    @property
    def periodic_phi(self) -> bool:
        """True when the phi range covers the whole circle, so phi wraps instead of clipping."""
        return self.hi[1] - self.lo[1] >= TWO_PI - 1e-9

    @property
    def phi_period_bins(self) -> int | None:
        """The number of phi bins one turn spans, when that is a whole number (179 for the presets)."""
        if not self.periodic_phi:
            return None
        period = TWO_PI / self.interval[1]
        n = int(round(period))
        return n if abs(period - n) < 1e-6 and n <= self.size[1] else None

    # ---- coordinates ----------------------------------------------------------------------

    def wrap_phi(self, phi: np.ndarray) -> np.ndarray:
        """phi taken modulo 2 pi into [lo_phi, lo_phi + 2 pi) when the grid is periodic (values
        already inside that window are returned unchanged, bit for bit)."""
        phi = np.asarray(phi, dtype=np.float64)
        if not self.periodic_phi:
            return phi
        lo = self.lo[1]
        out = (phi < lo) | (phi >= lo + TWO_PI)
        if not out.any():
            return phi
        return np.where(out, lo + np.mod(phi - lo, TWO_PI), phi)

    def axis_index(self, values: np.ndarray, axis: int) -> np.ndarray:
        """int64 bins of one coordinate (phi already wrapped): floor((clip(x) - lo) / interval)."""
        lo, hi, iv = self.lo[axis], self.hi[axis], float(self.interval[axis])
        idx = np.floor((np.clip(values, lo, hi) - lo) / iv).astype(np.int64)
        np.clip(idx, 0, self.size[axis] - 1, out=idx)  # a no-op but for rounding at `hi`
        if axis == 1:
            idx = self._fold_phi(idx)
        return idx

    def _fold_phi(self, idx: np.ndarray) -> np.ndarray:
        """Periodic phi: bins at or past one turn (the extra bin 179 of the presets, reached only by
        rounding just below lo + 2 pi) are the same place as bin 0 onwards."""
        period = self.phi_period_bins
        if period is None or period >= self.size[1]:
            return idx
        return np.where(idx >= period, idx - period, idx)

    def voxel_index(self, cyl: np.ndarray) -> np.ndarray:
        """(..., 3) int64 bin indices of cylindrical coordinates: floor((clip(p) - lo) / interval),
        phi wrapped first (see the module doc). Same arithmetic, element by element, as Cylinder3D."""
        cyl = np.asarray(cyl, dtype=np.float64)
        return np.stack([self.axis_index(cyl[..., 0], 0), self.axis_index(self.wrap_phi(cyl[..., 1]), 1),
                         self.axis_index(cyl[..., 2], 2)], axis=-1)

    def point_voxels(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) Cartesian LiDAR-frame points -> (N, 3) bin indices."""
        return self.voxel_index(cartesian_to_cylindrical(xyz))

    def linear_id(self, idx: np.ndarray) -> np.ndarray:
        """(..., 3) bin indices -> int64 ids (i_rho * n_phi + i_phi) * n_z + i_z (C order of `size`)."""
        idx = np.asarray(idx, dtype=np.int64)
        return (idx[..., 0] * self.size[1] + idx[..., 1]) * self.size[2] + idx[..., 2]

    def unravel(self, ids: np.ndarray) -> np.ndarray:
        """Inverse of `linear_id`: (...,) ids -> (..., 3) bin indices."""
        return np.stack(np.unravel_index(np.asarray(ids, dtype=np.int64), self.size), axis=-1).astype(np.int64)

    def voxel_centre(self, idx: np.ndarray) -> np.ndarray:
        """(..., 3) bin indices -> cylindrical coordinates of the bin centres, (idx + 0.5) * interval + lo
        (Cylinder3D's voxel_centers, used for the point-to-centre offset features)."""
        return (np.asarray(idx, dtype=np.float64) + 0.5) * self.interval + self.lo_arr

    def sample_ids(self, rho: np.ndarray, phi: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Linear ids (...) int64 of the voxels ray samples at cylindrical (rho, phi, z) (each of shape (...)) fall
        in, -1 outside the grid (samples are NOT clipped: the unclipped bin index must lie in 0 .. size-1 on every
        axis; phi is wrapped)."""
        iv = self.interval
        ir = np.floor((np.asarray(rho, dtype=np.float64) - self.lo[0]) / iv[0])
        ip = np.floor((self.wrap_phi(phi) - self.lo[1]) / iv[1])
        ip = self._fold_phi(ip)
        iz = np.floor((np.asarray(z, dtype=np.float64) - self.lo[2]) / iv[2])
        inside = (ir >= 0) & (ir < self.size[0]) & (ip >= 0) & (ip < self.size[1]) & (iz >= 0) & (iz < self.size[2])
        ids = (ir * self.size[1] + ip) * self.size[2] + iz
        return np.where(inside, ids, -1).astype(np.int64)

    def cartesian_sample_ids(self, xyz: np.ndarray) -> np.ndarray:
        """(..., 3) Cartesian sample positions -> (...,) voxel ids, -1 outside the grid (see `sample_ids`)."""
        xyz = np.asarray(xyz, dtype=np.float64)
        x, y = xyz[..., 0], xyz[..., 1]
        return self.sample_ids(np.sqrt(x * x + y * y), np.arctan2(y, x), xyz[..., 2])

    def voxel_bounds(self, idx: np.ndarray, clipped: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(..., 3) bin indices -> (low, high) cylindrical bounds of the bin's cell
        [lo + idx * interval, lo + (idx + 1) * interval), where ray samples land in it. With
        `clipped`, the region points land in instead: +-inf where clipping extends the first / last bin."""
        idx = np.asarray(idx, dtype=np.int64)
        iv, lo = self.interval, self.lo_arr
        low = lo + idx * iv
        high = lo + (idx + 1) * iv
        if clipped:
            size = np.array(self.size)
            clip_axes = np.array([True, not self.periodic_phi, True])
            low = np.where((idx == 0) & clip_axes, -np.inf, low)
            high = np.where((idx == size - 1) & clip_axes, np.inf, high)
        return low, high

    def inside_with_margin(self, cyl: np.ndarray, idx: np.ndarray, margin: float) -> np.ndarray:
        """(...,) True where the cylindrical coordinates `cyl` of ray samples lie at least `margin`
        bins inside the cell of bin `idx` on every axis (phi wrapped first).

        A sample that passes lands in the same bin when re-evaluated in float32 (errors ~1e-4 bins).
        """
        cyl = np.asarray(cyl, dtype=np.float64)
        wrapped = cyl.copy()
        wrapped[..., 1] = self.wrap_phi(cyl[..., 1])
        g = (wrapped - self.lo_arr) / self.interval
        f = g - np.asarray(idx, dtype=np.float64)
        return ((f >= margin) & (f <= 1.0 - margin)).all(axis=-1)

    def trilinear_corners(self, cyl: np.ndarray, clip: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Trilinear interpolation over voxel centres (numpy reference of segprep/nerf/interpolate.py).

        Ray samples: `clip=False` (positions as they are). LiDAR points: `clip=True`, binned as Cylinder3D bins
        them, so on the clipped axes (rho, z; phi unless periodic) a point beyond its edge voxel's centre takes
        that voxel's value: at or past `hi` the last voxel's (which only clipped values reach), below the first
        centre the first voxel's. Returns
        ((..., 8, 3) int64 corner bins, (..., 8) float64 weights summing to 1). Corners outside
        0 .. size-1 (no features there) have index -1 on that axis; with a periodic phi whose turn
        spans a whole number of bins P (179 for the presets) phi corners wrap modulo P.
        """
        cyl = np.asarray(cyl, dtype=np.float64)
        period = self.phi_period_bins
        size = np.array(self.size)
        q = cyl.copy()
        q[..., 1] = self.wrap_phi(cyl[..., 1])
        g = (q - self.lo_arr) / self.interval - 0.5  # centres sit at integer coordinates
        if clip:  # on clipped axes a point outside its voxel's centre range takes that voxel's value
            axes = np.array([True, not self.periodic_phi, True])
            g = np.where(axes & (q >= self.hi_arr), size - 1.0, np.where(axes, np.maximum(g, 0.0), g))
        i0 = np.floor(g).astype(np.int64)
        f = g - i0
        corners, weights = [], []
        for bits in np.ndindex(2, 2, 2):
            b = np.array(bits)
            c = i0 + b
            w = np.prod(np.where(b == 1, f, 1.0 - f), axis=-1)
            if period is not None:
                c[..., 1] = np.mod(c[..., 1], period)
            c = np.where((c >= 0) & (c < size), c, -1)
            corners.append(c)
            weights.append(w)
        return np.stack(corners, axis=-2), np.stack(weights, axis=-1)


def cartesian_to_cylindrical(xyz: np.ndarray) -> np.ndarray:
    """(..., 3) x, y, z -> (..., 3) rho = hypot(x, y), phi = atan2(y, x) in [-pi, pi], z (float64)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    x, y = xyz[..., 0], xyz[..., 1]
    return np.stack([np.sqrt(x * x + y * y), np.arctan2(y, x), xyz[..., 2]], axis=-1)


def cylindrical_to_cartesian(cyl: np.ndarray) -> np.ndarray:
    """(..., 3) rho, phi, z -> (..., 3) x, y, z."""
    cyl = np.asarray(cyl, dtype=np.float64)
    return np.stack([cyl[..., 0] * np.cos(cyl[..., 1]), cyl[..., 0] * np.sin(cyl[..., 1]), cyl[..., 2]], axis=-1)

