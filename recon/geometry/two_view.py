"""Two-view relations in normalised image coordinates (x = K⁻¹ pixel), cam2_from_cam1 = (R, t)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from recon.geometry import skew


def essential_from_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return skew(t) @ R


def sampson_errors(E: np.ndarray, n1: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Signed Sampson distances of the correspondences to the epipolar geometry E (normalised units)."""
    x1 = np.c_[n1, np.ones(len(n1))]
    x2 = np.c_[n2, np.ones(len(n2))]
    Ex1 = x1 @ E.T
    Etx2 = x2 @ E
    num = (x2 * Ex1).sum(1)
    den = np.sqrt(Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2)
    return num / np.maximum(den, 1e-15)


def refine_relative_pose(n1, n2, R, t, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Minimise a Cauchy-robust Sampson error over the 5-dof relative pose.

    ``scale`` is the inlier noise level in normalised units (pixels / focal). Returns (R, unit t).
    """
    t = np.asarray(t, float).ravel()
    t = t / np.linalg.norm(t)
    r0 = Rotation.from_matrix(R).as_rotvec()
    # translation as a rotation of the initial direction: two tangent parameters, no gauge freedom
    a = np.array([1.0, 0, 0]) if abs(t[0]) < 0.9 else np.array([0, 1.0, 0])
    b1 = np.cross(t, a)
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(t, b1)

    def pose(p):
        d = t + p[3] * b1 + p[4] * b2
        return Rotation.from_rotvec(p[:3]).as_matrix(), d / np.linalg.norm(d)

    def residuals(p):
        Rp, tp = pose(p)
        return sampson_errors(essential_from_pose(Rp, tp), n1, n2) / scale

    x0 = np.r_[r0, 0.0, 0.0]
    from scipy.optimize import least_squares  # here: importing scipy.optimize takes 0.4 s, in every worker

    result = least_squares(residuals, x0, loss="cauchy", f_scale=1.0, method="trf", max_nfev=50)
    return pose(result.x)
