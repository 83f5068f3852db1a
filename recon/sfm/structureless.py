"""Registration of an image from 2D-2D correspondences with registered images (few 2D-3D ones).

When an image sees too few triangulated points for PnP (a strong viewpoint change, forward
motion), its verified matches with registered images still fix its pose: the essential matrix with
the best-matched registered image gives the rotation and the direction of the centre; the one
remaining unknown, the distance along that direction, is found by one-point RANSAC over the
epipolar constraints with the other registered images and the 2D-3D matches. The pose is then
refined on all inliers. Poses are ``cam_from_world``; image coordinates are normalised (x/z, y/z);
errors are in pixels through ``focal``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from recon.geometry import skew


@dataclass
class Correspondences:
    """What constrains the new image's pose.

    ``X``/``uv``: triangulated points and their normalised observations in the new image (2D-3D).
    ``R``/``t``/``x_new``/``x_reg``/``image``: per 2D-2D correspondence, the registered image's pose,
    the normalised points in the new and in the registered image, and the registered image index.
    """

    X: np.ndarray
    uv: np.ndarray
    R: np.ndarray
    t: np.ndarray
    x_new: np.ndarray
    x_reg: np.ndarray
    image: np.ndarray


@dataclass
class StructurelessPose:
    R: np.ndarray
    t: np.ndarray
    inliers_3d: np.ndarray  # bool per 2D-3D correspondence
    inliers_2d: np.ndarray  # bool per 2D-2D correspondence
    scale_support: int  # inliers that fix the distance (2D-3D, or 2D-2D with other than the reference)


def _homogeneous(x: np.ndarray) -> np.ndarray:
    return np.c_[x, np.ones(len(x))]


def sampson_residuals(R: np.ndarray, t: np.ndarray, c: Correspondences) -> np.ndarray:
    """Signed Sampson distances (normalised units) of the 2D-2D correspondences for pose (R, t)."""
    R_rel = R @ np.transpose(c.R, (0, 2, 1))
    t_rel = t - np.einsum("nij,nj->ni", R_rel, c.t)
    E = skew(t_rel) @ R_rel
    xk, xj = _homogeneous(c.x_new), _homogeneous(c.x_reg)
    Ex = np.einsum("nij,nj->ni", E, xj)
    Etx = np.einsum("nji,nj->ni", E, xk)
    num = (xk * Ex).sum(1)
    return num / np.sqrt(np.maximum(Ex[:, 0] ** 2 + Ex[:, 1] ** 2 + Etx[:, 0] ** 2 + Etx[:, 1] ** 2, 1e-30))


def reprojection_residuals(R: np.ndarray, t: np.ndarray, c: Correspondences) -> tuple[np.ndarray, np.ndarray]:
    """(m, 2) normalised reprojection residuals of the 2D-3D correspondences, and their depths."""
    Xc = c.X @ R.T + t
    z = np.where(Xc[:, 2] > 1e-12, Xc[:, 2], 1e-12)
    return Xc[:, :2] / z[:, None] - c.uv, Xc[:, 2]


def _scale_candidates(R: np.ndarray, t0: np.ndarray, d: np.ndarray, c: Correspondences, reference: int):
    """Distances s along d (t = t0 + s d) that one correspondence each makes exact."""
    out = []
    if len(c.X):
        b = c.X @ R.T + t0
        u, v = c.uv[:, 0], c.uv[:, 1]
        au, av = u * d[2] - d[0], v * d[2] - d[1]
        ru, rv = b[:, 0] - u * b[:, 2], b[:, 1] - v * b[:, 2]
        out.append((au * ru + av * rv) / np.maximum(au**2 + av**2, 1e-30))
    other = c.image != reference
    if other.any():
        e0, e1 = _epipolar_parts(R, t0, d, c, other)
        out.append(-e0 / np.where(np.abs(e1) > 1e-30, e1, 1e-30))
    return np.concatenate(out) if out else np.zeros(0)


def _epipolar_parts(R, t0, d, c: Correspondences, select):
    """x_newᵀ E(s) x_reg = e0 + s·e1 for the selected 2D-2D correspondences."""
    R_rel = R @ np.transpose(c.R[select], (0, 2, 1))
    a = t0 - np.einsum("nij,nj->ni", R_rel, c.t[select])
    xk, xj = _homogeneous(c.x_new[select]), _homogeneous(c.x_reg[select])
    Rx = np.einsum("nij,nj->ni", R_rel, xj)
    return (xk * np.cross(a, Rx)).sum(1), (xk * np.cross(d, Rx)).sum(1)


def _count(R, t, c: Correspondences, max_error_3d: float, max_error_2d: float, focal: float):
    r3, depth = reprojection_residuals(R, t, c)
    in3 = (np.linalg.norm(r3, axis=1) * focal < max_error_3d) & (depth > 0)
    in2 = np.abs(sampson_residuals(R, t, c)) * focal < max_error_2d
    return in3, in2


def register_structureless(c: Correspondences, reference: int, R_ref: np.ndarray, t_ref: np.ndarray,
                           focal: float, max_error_3d: float, max_error_2d: float,
                           max_candidates: int = 500) -> StructurelessPose | None:
    """Pose of the new image from its correspondences (see the module docstring), or None."""
    ref = c.image == reference
    if ref.sum() < 5:
        return None
    E, mask = cv2.findEssentialMat(c.x_reg[ref], c.x_new[ref], np.eye(3), cv2.USAC_MAGSAC, 0.9999,
                                   max_error_2d / focal)
    if E is None or E.shape != (3, 3):
        return None
    _, R_rel, t_rel, _ = cv2.recoverPose(E, c.x_reg[ref], c.x_new[ref], np.eye(3), mask=mask)
    R = R_rel @ R_ref
    t0, d = R_rel @ t_ref, t_rel.ravel()
    candidates = _scale_candidates(R, t0, d, c, reference)
    candidates = candidates[np.isfinite(candidates) & (candidates > 0)]
    if len(candidates) == 0:
        return None
    if len(candidates) > max_candidates:
        candidates = np.random.default_rng(0).choice(candidates, max_candidates, replace=False)
    other = ~ref
    best, best_s = -1, None
    for s in candidates:
        in3, in2 = _count(R, t0 + s * d, c, max_error_3d, max_error_2d, focal)
        support = int(in3.sum() + (in2 & other).sum())
        if support > best:
            best, best_s = support, s
    t = t0 + best_s * d
    in3, in2 = _count(R, t, c, max_error_3d, max_error_2d, focal)
    R, t = _refine(R, t, c, in3, in2, focal)
    in3, in2 = _count(R, t, c, max_error_3d, max_error_2d, focal)
    return StructurelessPose(R, t, in3, in2, int(in3.sum() + (in2 & other).sum()))


def _refine(R, t, c: Correspondences, in3, in2, focal: float):
    """Pose minimising the robust (Cauchy, 1 px) reprojection and Sampson errors of the inliers."""
    sub = Correspondences(c.X[in3], c.uv[in3], c.R[in2], c.t[in2], c.x_new[in2], c.x_reg[in2], c.image[in2])

    def residuals(p):
        Rp = cv2.Rodrigues(p[:3])[0] @ R
        r3, _ = reprojection_residuals(Rp, p[3:], sub)
        return np.concatenate([r3.ravel(), sampson_residuals(Rp, p[3:], sub)]) * focal

    if len(sub.X) * 2 + len(sub.x_new) < 6:
        return R, t
    # only here, for the fallback: 0.13 s of the sfm stage's imports
    from scipy.optimize import least_squares

    result = least_squares(residuals, np.r_[np.zeros(3), t], loss="cauchy", f_scale=1.0, max_nfev=50)
    return cv2.Rodrigues(result.x[:3])[0] @ R, result.x[3:]
