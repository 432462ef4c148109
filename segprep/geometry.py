"""Rigid transforms, quaternions and the pinhole camera.

Conventions used everywhere in segprep:
- `T_a_b` is a (4, 4) float64 matrix mapping points in frame b to frame a: x_a = T_a_b @ x_b.
- Quaternions are (w, x, y, z), as nuScenes stores them.
- Camera frame: x right, y down, z forward. Continuous pixel coordinates (u, v) = K @ x_cam / z,
  with the centre of pixel (column i, row j) at (u, v) = (i + 0.5, j + 0.5); a point at (u, v)
  falls in pixel (floor(u), floor(v)). The synthetic renderer casts its rays through pixel centres.
"""

from __future__ import annotations

import numpy as np


def quat_to_rot(q_wxyz) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) -> (3, 3) rotation matrix."""
    w, x, y, z = np.asarray(q_wxyz, dtype=np.float64) / np.linalg.norm(q_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> (4,) unit quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    # Shepperd's method: pivot on the largest of the four squared components for stability.
    tr = np.trace(R)
    cands = np.array([1 + tr, 1 + R[0, 0] - R[1, 1] - R[2, 2], 1 - R[0, 0] + R[1, 1] - R[2, 2],
                      1 - R[0, 0] - R[1, 1] + R[2, 2]])
    k = int(np.argmax(cands))
    s = 2.0 * np.sqrt(cands[k])
    if k == 0:
        q = [s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif k == 1:
        q = [(R[2, 1] - R[1, 2]) / s, s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif k == 2:
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s]
    else:
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4]
    q = np.array(q)
    return q if q[0] >= 0 else -q


def rot_z(yaw: float) -> np.ndarray:
    """(3, 3) rotation by `yaw` radians about +z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_T(R: np.ndarray, t) -> np.ndarray:
    """(3, 3) rotation and (3,) translation -> (4, 4) transform."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def pose_T(translation, rotation_wxyz) -> np.ndarray:
    """nuScenes (translation, rotation) record -> (4, 4) transform."""
    return make_T(quat_to_rot(rotation_wxyz), translation)


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform."""
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def transform_points(T_a_b: np.ndarray, pts_b: np.ndarray) -> np.ndarray:
    """(N, 3) points in frame b -> (N, 3) points in frame a."""
    return pts_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def project(K: np.ndarray, pts_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) camera-frame points -> ((N, 2) continuous pixel coords (u, v), (N,) depth z)."""
    z = pts_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pts_cam @ K.T)[:, :2] / z[:, None]
    return uv, z


RIGID_TOL = 1e-5  # |R R^T - I| allowed in dataset calibration: calib and every later read of a store use it


def rotation_mask(R: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """(..., 3, 3) -> (...,) bool: finite, orthonormal (|R R^T - I| <= tol elementwise) and right-handed."""
    R = np.asarray(R, dtype=np.float64)
    finite = np.isfinite(R).all((-2, -1))
    R = np.where(finite[..., None, None], R, 0.0)
    return finite & (np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max((-2, -1)) <= tol) & (np.linalg.det(R) > 0)


def rigid_mask(T: np.ndarray, tol: float = RIGID_TOL) -> np.ndarray:
    """(..., 4, 4) -> (...,) bool: a rigid transform (rotation_mask of the rotation, finite translation,
    bottom row exactly [0, 0, 0, 1])."""
    T = np.asarray(T, dtype=np.float64)
    return (rotation_mask(T[..., :3, :3], tol) & np.isfinite(T[..., :3, 3]).all(-1)
            & (T[..., 3, :] == [0, 0, 0, 1]).all(-1))


def is_rotation(R: np.ndarray, tol: float = 1e-6) -> bool:
    """True for an orthonormal, right-handed (3, 3) matrix."""
    return bool(rotation_mask(R, tol))
