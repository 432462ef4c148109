"""Ray records and the sample positions along a ray: what `segprep rays` stores and training reads.

Conventions (README "Rays"):
- A ray of view i starts at the camera centre at the image's capture time, in the LiDAR frame:
  origin = views/T_lidar_cam[i][:3, 3]. Its direction is R K^-1 [u, v, 1] normalised, with
  R = views/T_lidar_cam[i][:3, :3] and (u, v) continuous pixel coordinates (pixel (i, j) spans
  [i, i + 1) x [j, j + 1); its centre is (i + 0.5, j + 0.5)).
- Stored rays go through CONTINUOUS sub-pixel positions (--min-cover aims them at points and
  inside voxels; --stride N uses pixel centres). The pixel, and so the mask segment, under a ray
  is (floor(u), floor(v)); stored u, v always lie in [0, W) x [0, H).
- Stored values are float32 (uv, directions) and float64 (origin); directions are computed from
  the float32 uv and then rounded, and every check segprep makes (coverage included) is made on
  the rounded, stored values.
- Samples: M distances uniformly in [near, far] from the origin, np.linspace(near, far, M), both
  ends included; sample m of a ray is origin + t_m * direction, evaluated in float64 from the
  stored values by `sample_points` -- training must use this function (or the same arithmetic).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from segprep.errors import InputError

DEFAULT_NEAR = 2.3  # metres (paper, Implementation Details)
DEFAULT_FAR = 50.0
DEFAULT_SAMPLES = 458
MAX_SAMPLES = 10_000  # 5 mm apart over the paper's 47.7 m: far finer than a voxel; training holds rays x samples


def check_distance_range(near: float, far: float) -> None:
    """InputError unless 0 <= near < far, both finite (metres from the camera centre)."""
    if not (np.isfinite(near) and np.isfinite(far) and 0 <= near < far):
        raise InputError(None, f"need 0 <= near < far, got near={near}, far={far}")


def check_sampling(near: float, far: float, samples: int) -> None:
    """InputError unless 0 <= near < far (finite) and 2 <= samples <= MAX_SAMPLES (an integer)."""
    check_distance_range(near, far)
    if isinstance(samples, bool) or int(samples) != samples or not 2 <= samples <= MAX_SAMPLES:
        raise InputError(None, f"need 2 to {MAX_SAMPLES} samples per ray, got {samples}")


def sample_distances(near: float = DEFAULT_NEAR, far: float = DEFAULT_FAR, samples: int = DEFAULT_SAMPLES) -> np.ndarray:
    """(M,) float64 distances from the ray origin: np.linspace(near, far, M)."""
    return np.linspace(float(near), float(far), int(samples))


def sample_points(origins: np.ndarray, directions: np.ndarray, near: float = DEFAULT_NEAR, far: float = DEFAULT_FAR,
                  samples: int = DEFAULT_SAMPLES) -> np.ndarray:
    """(R, M, 3) float64 sample positions origin + t_m * direction, t = sample_distances(near, far, M).

    `origins` is (3,) (one camera) or (R, 3); `directions` (R, 3) unit vectors (float32 as stored is
    fine: both are promoted to float64 first). The positions training feeds to the grid.
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    t = sample_distances(near, far, samples)
    if o.ndim == 1:
        o = o[None, :]
    return o[:, None, :] + t[None, :, None] * d[:, None, :]


def pixel_directions(K: np.ndarray, T_lidar_cam: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, 2) continuous pixel coordinates -> (N, 3) float64 unit directions R K^-1 [u, v, 1] in the LiDAR frame."""
    uv = np.asarray(uv, dtype=np.float64)
    homog = np.concatenate([uv, np.ones((len(uv), 1))], axis=1)
    d_cam = apply_matrix(np.linalg.inv(np.asarray(K, dtype=np.float64)), homog)
    d = apply_matrix(np.asarray(T_lidar_cam, dtype=np.float64)[:3, :3], d_cam)
    return d / np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])[:, None]


def apply_matrix(A: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(N, 3) rows x -> A @ x, with elementwise float64 arithmetic in a fixed order (no BLAS), so the
    result is bit-identical on every machine and in every process."""
    A = np.asarray(A, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    cols = [X[:, 0] * A[r, 0] + X[:, 1] * A[r, 1] + X[:, 2] * A[r, 2] for r in range(3)]
    return np.stack(cols, axis=1)


def clamp_to_image(uv32: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """float32 (N, 2) pixel coordinates forced into [0, W) x [0, H) (rounding to float32 may reach W or H)."""
    h, w = hw
    out = np.asarray(uv32, dtype=np.float32).copy()
    top = np.array([np.nextafter(np.float32(w), np.float32(0)), np.nextafter(np.float32(h), np.float32(0))],
                   dtype=np.float32)
    return np.clip(out, np.float32(0), top)


def stored_rays(K: np.ndarray, T_lidar_cam: np.ndarray, hw: tuple[int, int], uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates uv (R, 2) float64 inside the (H, W) image -> the stored uv (R, 2) float32 and unit
    directions (R, 3) float32 in the LiDAR frame (T_lidar_cam (4, 4): camera at capture time -> LiDAR).

    The direction is computed from the float32 uv, so the two agree to float32 precision.
    """
    uv32 = clamp_to_image(np.asarray(uv, dtype=np.float64).astype(np.float32), hw)
    d32 = pixel_directions(K, T_lidar_cam, uv32.astype(np.float64)).astype(np.float32)
    return uv32, d32


def stride_pixels(hw: tuple[int, int], stride: int) -> np.ndarray:
    """(R, 2) float64 pixel centres of a regular grid: columns and rows (stride - 1) // 2, + stride, ...

    Row-major (v outer, u inner). stride 1 = every pixel.
    """
    h, w = hw
    off = (int(stride) - 1) // 2
    us = np.arange(off, w, stride, dtype=np.float64) + 0.5
    vs = np.arange(off, h, stride, dtype=np.float64) + 0.5
    vv, uu = np.meshgrid(vs, us, indexing="ij")
    return np.stack([uu.ravel(), vv.ravel()], axis=1)


def stride_grid_shape(hw: tuple[int, int], stride: int) -> tuple[int, int]:
    """(rows, columns) of stride_pixels' grid."""
    h, w = hw
    off = (int(stride) - 1) // 2
    return len(range(off, h, stride)), len(range(off, w, stride))


def stride_count(hw: tuple[int, int], stride: int) -> int:
    rows, cols = stride_grid_shape(hw, stride)
    return rows * cols


def segment_ids(segments: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(R,) uint16 mask segment id under each ray: segments[floor(v), floor(u)] of the view's (H, W) map, for
    uv (R, 2) pixel coordinates (u right, v down)."""
    uv = np.asarray(uv, dtype=np.float64)
    cols = np.floor(uv[:, 0]).astype(np.int64)
    rows = np.floor(uv[:, 1]).astype(np.int64)
    return np.asarray(segments)[rows, cols].astype(np.uint16)


@dataclass
class RayBundle:
    """The rays of one view, as stored.

    uv          (R, 2) float32 continuous pixel coordinates (u right, v down), inside [0, W) x [0, H); None when
                not read (segprep.rays.store.load_views_rays, uv=False)
    origin      (3,) float64 camera centre in the LiDAR frame (capture time)
    directions  (R, 3) float32 unit directions in the LiDAR frame
    segment     (R,) uint16 mask segment id under each ray, 0 = none (or not filled yet)
    visible     number of visible voxels of the view
    covered     number of them traversed by at least one ray
    """

    uv: np.ndarray | None
    origin: np.ndarray
    directions: np.ndarray
    segment: np.ndarray
    visible: int = 0
    covered: int = 0

    def __len__(self) -> int:
        return len(self.directions)
