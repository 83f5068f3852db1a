"""Two-view relations in normalised image coordinates (x = K⁻¹ pixel), cam2_from_cam1 = (R, t)."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from recon.geometry import skew


def essential_from_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return skew(t) @ R


def sampson_errors(E: np.ndarray, n1: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Signed Sampson distances of the correspondences to the epipolar geometry E (normalised units)."""
    return _sampson(E[None], _homogeneous(n1), _homogeneous(n2))[0]


def _homogeneous(n: np.ndarray) -> np.ndarray:
    return np.concatenate([n, np.ones((len(n), 1))], axis=1)


def _sampson(E: np.ndarray, h1: np.ndarray, h2: np.ndarray) -> np.ndarray:
    """Sampson distances (k, n) for a stack of k essential matrices and homogeneous points (n, 3)."""
    Ex1 = h1 @ E.transpose(0, 2, 1)  # (k, n, 3): E x1
    Etx2 = h2 @ E  # x2ᵀ E
    num = np.sum(Ex1 * h2, axis=-1)
    den = np.sqrt(Ex1[..., 0] ** 2 + Ex1[..., 1] ** 2 + Etx2[..., 0] ** 2 + Etx2[..., 1] ** 2)
    return num / np.maximum(den, 1e-15)


def refine_relative_pose(n1, n2, R, t, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Minimise a Cauchy-robust Sampson error over the 5-dof relative pose.

    ``scale`` is the inlier noise level in normalised units (pixels / focal). Returns (R, unit t). The
    Jacobian is by forward differences, all five in one batched evaluation.
    """
    t = np.asarray(t, float).ravel()
    t = t / np.linalg.norm(t)
    r0 = Rotation.from_matrix(R).as_rotvec()
    # translation as a rotation of the initial direction: two tangent parameters, no gauge freedom
    a = np.array([1.0, 0, 0]) if abs(t[0]) < 0.9 else np.array([0, 1.0, 0])
    b1 = np.cross(t, a)
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(t, b1)
    h1, h2 = _homogeneous(n1), _homogeneous(n2)

    def pose(p):
        d = t + p[3] * b1 + p[4] * b2
        return cv2.Rodrigues(p[:3])[0], d / np.linalg.norm(d)

    def essentials(params):
        return np.stack([essential_from_pose(*pose(p)) for p in params])

    def residuals(p):
        return _sampson(essentials(p[None]), h1, h2)[0] / scale

    def jacobian(p):
        steps = 1.5e-8 * np.maximum(1.0, np.abs(p))
        r = _sampson(essentials(np.vstack([p, p + np.diag(steps)])), h1, h2) / scale
        return ((r[1:] - r[0]) / steps[:, None]).T

    x0 = np.r_[r0, 0.0, 0.0]
    from scipy.optimize import least_squares  # here: importing scipy.optimize takes 0.4 s, in every worker

    result = least_squares(residuals, x0, jac=jacobian, loss="cauchy", f_scale=1.0, method="trf", max_nfev=50)
    return pose(result.x)
