"""Rotations and small geometric helpers.

Poses are COLMAP's ``cam_from_world`` (R, t): a world point X maps to the camera as R @ X + t and to
pixels as K (R X + t). Quaternions are (w, x, y, z), as in COLMAP files.
"""

from __future__ import annotations

import numpy as np


def quat_to_rotmat(qvec) -> np.ndarray:
    """Rotation matrix of a quaternion (w, x, y, z), normalised first."""
    w, x, y, z = np.asarray(qvec, float) / np.linalg.norm(qvec)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotmat_to_quat(R) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of the rotation nearest to ``R``: the eigenvector of the
    largest eigenvalue of Bar-Itzhack's symmetric 4×4 matrix (exact for a rotation, robust to noise)."""
    (a, b, c), (d, e, f), (g, h, i) = np.asarray(R, float)
    M = np.array([
        [a - e - i, d + b, g + c, h - f],
        [d + b, e - a - i, h + f, c - g],
        [g + c, h + f, i - a - e, d - b],
        [h - f, c - g, d - b, a + e + i],
    ]) / 3.0
    _, vectors = np.linalg.eigh(M)
    x, y, z, w = vectors[:, -1]
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def rotation_angle_deg(R) -> float:
    """Angle of a rotation matrix in degrees."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def skew(v) -> np.ndarray:
    """Cross-product matrix (3, 3) of a vector, or matrices (..., 3, 3) of a stack of vectors (..., 3)."""
    v = np.asarray(v, float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising Σ |dst - (s R src + t)|²."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (a**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


def chordal_mean(rotations: list[np.ndarray]) -> np.ndarray:
    """The rotation nearest (Frobenius) to the mean of ``rotations``."""
    U, _, Vt = np.linalg.svd(np.sum(rotations, axis=0))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1, 1, -1]) @ Vt
    return R
