"""Training augmentation of a scan and its camera rays.

Augmentation (Cylinder3D, xinge008/Cylinder3D `cylinder_dataset`, in its order): rotation about z by
U(-45, 45) degrees, flip (none / x / y / both, uniformly), x and y scaled by U(0.95, 1.05), translation
N(0, 0.1) per axis. As one affine map p -> A p + t, applied to points and ray origins; directions are
mapped by A and re-normalised (a ray, a line, maps to the line through the mapped points). (The rays'
min-cover guarantee, every visible voxel traversed, is exact for the unaugmented scan; an augmented scan is
re-voxelised, so it holds approximately.)
"""

from __future__ import annotations

import numpy as np

from segprep.train.config import TrainConfig

__all__ = ["augmentation", "transform_rays"]


def augmentation(rng: np.random.Generator, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """(A (3, 3), t (3,)) float64 of one item: p -> A p + t = translate(scale(flip(rotate(p))))."""
    A = np.eye(3)
    t = np.zeros(3)
    if not cfg.augment:
        return A, t
    theta = np.deg2rad(rng.uniform(-cfg.rotate_deg, cfg.rotate_deg))
    c, s = np.cos(theta), np.sin(theta)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # Cylinder3D: xy @ [[c, s], [-s, c]]
    flip = int(rng.integers(4)) if cfg.flip else 0
    F = np.diag([-1.0 if flip in (1, 3) else 1.0, -1.0 if flip in (2, 3) else 1.0, 1.0])
    k = rng.uniform(cfg.scale_min, cfg.scale_max)
    S = np.diag([k, k, 1.0])
    t = rng.normal(0.0, cfg.translate_std, 3) if cfg.translate_std > 0 else t
    return S @ F @ R, t


def transform_rays(A: np.ndarray, t: np.ndarray, origins: np.ndarray, directions: np.ndarray):
    """Rays (origins (R, 3), directions (R, 3), LiDAR frame) under p -> A p + t: the origins as points, the
    directions by A and re-normalised. -> (origins, directions) (R, 3) float64."""
    o = origins @ A.T + t
    d = directions.astype(np.float64) @ A.T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o, d
