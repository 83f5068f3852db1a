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


def rotations_from_vectors(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) of rotation vectors (n, 3) (axis × angle, radians; Rodrigues:
    R = I + (sin θ / θ) [v]× + ((1 − cos θ) / θ²) [v]×², by their series below 1e-4 rad)."""
    v = np.asarray(rotvec, float)
    theta2 = (v**2).sum(1)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1 - theta2 / 6, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24, (1 - np.cos(safe)) / safe**2)
    K = np.zeros((len(v), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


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


def camera_up(rotations: list[np.ndarray]) -> np.ndarray:
    """The world's up direction (unit) seen from cameras held upright, from their ``cam_from_world``
    rotations. Upright cameras have horizontal image x axes (rows R[0]), so up is the direction most
    perpendicular to all of them, the eigenvector of Σ x xᵀ with the smallest eigenvalue, signed like the
    cameras' mean up −R[1] (images have y down); unlike that mean it does not tilt with the cameras'
    pitch. When the x axes are nearly parallel (all cameras facing one way) it is ill-posed: then the
    mean up, made perpendicular to the mean x axis."""
    R = np.asarray(rotations, float)
    x, mean_up = R[:, 0], -R[:, 1].mean(axis=0)
    values, vectors = np.linalg.eigh(x.T @ x / len(x))
    if values[1] > 0.05:  # the x axes span a plane: the cameras look several ways
        up = vectors[:, 0] * np.sign(vectors[:, 0] @ mean_up or 1.0)
    else:
        axis = x.mean(axis=0) / max(np.linalg.norm(x.mean(axis=0)), 1e-12)
        up = mean_up - (mean_up @ axis) * axis
    return up / max(np.linalg.norm(up), 1e-12)


def ground_up(points: np.ndarray, centres: np.ndarray, up: np.ndarray, max_angle: float = 25.0,
              min_share: float = 0.15) -> np.ndarray | None:
    """The normal of the ground, signed towards the cameras: the most supported of the dominant planes
    of the sparse ``points`` (N×3, ``planes.scene_planes``, each holding at least ``min_share`` of them)
    that lies within ``max_angle`` degrees of the cameras' ``up`` (``camera_up``) and has the cameras'
    ``centres`` above it; None where there is no such plane (an object on a black background, a façade
    alone)."""
    from recon.geometry.planes import scene_planes

    for normal, offset in scene_planes(np.asarray(points, float), min_share=min_share):
        sign = 1.0 if normal @ up >= 0 else -1.0
        normal, offset = sign * normal, sign * offset
        tilt = np.degrees(np.arccos(np.clip(normal @ up, -1, 1)))
        if tilt <= max_angle and np.median(centres @ normal - offset) > 0:
            return normal
    return None


def rotation_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b`` (a half turn when opposite)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-12:  # opposite: a half turn about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    K = skew(v)
    return np.eye(3) + K + K @ K / (1 + c)


def y_up_frame(up: np.ndarray, view: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """4×4 rigid transform X' = T X into glTF's frame: ``up`` becomes +Y, ``view`` (a viewing direction,
    e.g. a camera's optical axis) turns about Y to look along −Z as a glTF viewer's default camera does,
    and ``centre`` goes to the origin."""
    R = rotation_onto(up / np.linalg.norm(up), np.array([0.0, 1.0, 0.0]))
    d = R @ np.asarray(view, float)
    if np.hypot(d[0], d[2]) > 1e-6:  # a view straight up or down leaves the turn about Y open
        angle = np.pi - np.arctan2(d[0], d[2])  # Ry(angle) turns d's horizontal part onto −Z
        c, s = np.cos(angle), np.sin(angle)
        R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ R
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ np.asarray(centre, float)
    return T
