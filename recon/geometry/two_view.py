"""Two-view relations in normalised image coordinates (x = K⁻¹ pixel), cam2_from_cam1 = (R, t)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from recon.geometry import skew


def essential_from_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return skew(t) @ R


def sampson_errors(E: np.ndarray, n1: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Signed Sampson distances of the correspondences to the epipolar geometry E (normalised units)."""
    return _sampson_stack(E[None, None], _homogeneous(n1)[None, None], _homogeneous(n2)[None, None])[0, 0]


def depths(R: np.ndarray, t: np.ndarray, n1: np.ndarray, n2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depths (z1, z2) of the correspondences in each camera: z2 x2 = z1 R x1 + t in least squares,
    per correspondence (homogeneous x = (n, 1)); both positive where the point is in front."""
    a, b = _homogeneous(n1) @ R.T, _homogeneous(n2)
    aa, bb, ab = (a * a).sum(1), (b * b).sum(1), (a * b).sum(1)
    at, bt = a @ t, b @ t
    det = aa * bb - ab * ab  # 0 where the rays are parallel
    det = np.where(det == 0, 1e-18, det)
    return (ab * bt - bb * at) / det, (aa * bt - ab * at) / det


def ray_cosines(R: np.ndarray, n1: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Cosines of the angles between the correspondences' rays in camera 2's frame (camera 1's turned
    by R): the parallax, for a point in front of both cameras."""
    a, b = _homogeneous(n1) @ R.T, _homogeneous(n2)
    return (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))


def _homogeneous(n: np.ndarray) -> np.ndarray:
    return np.concatenate([n, np.ones(n.shape[:-1] + (1,))], axis=-1)


def refine_relative_pose(n1, n2, R, t, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Minimise a Cauchy-robust Sampson error, ``Σ log(1 + (e / scale)²)``, over the 5-dof relative pose.

    ``scale`` is the inlier noise level in normalised units (pixels / focal). Returns (R, unit t)."""
    Rs, ts = refine_relative_poses(np.asarray(n1)[None], np.asarray(n2)[None], R, t, np.array([scale]))
    return Rs[0], ts[0]


def refine_relative_poses(n1, n2, R, t, scales, max_iterations: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """``refine_relative_pose`` for k problems at once: points (k, n, 2) each, noise levels (k,), each
    started from (R, t), one pair for all or one per problem ((k, 3, 3), (k, 3)). Returns rotations
    (k, 3, 3) and unit translations (k, 3).

    Levenberg–Marquardt with the robust cost's Gauss–Newton Hessian (Triggs' correction: weight
    ρ' + 2 s ρ'' per residual, kept positive; gradient weight ρ'), damping per problem; the Jacobian by
    forward differences. The rotation is a rotation vector; the translation a rotation of the initial
    direction by two tangent parameters (no gauge freedom).
    """
    k = len(n1)
    t = np.broadcast_to(np.asarray(t, float).reshape(-1, 3), (k, 3))
    t = t / np.linalg.norm(t, axis=1, keepdims=True)
    a = np.where((np.abs(t[:, 0]) < 0.9)[:, None], [1.0, 0, 0], [0, 1.0, 0])
    b1 = np.cross(t, a)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    b2 = np.cross(t, b1)
    t, b1, b2 = t[:, None], b1[:, None], b2[:, None]  # (k, 1, 3): broadcast over the trial poses
    h1, h2 = _homogeneous(n1)[:, None], _homogeneous(n2)[:, None]  # (k, 1, n, 3)
    inv_scale = 1.0 / np.asarray(scales, float)[:, None, None]

    def poses(P, idx):  # problems idx, (len(idx), m, 5) -> rotations (.., m, 3, 3), unit translations (.., m, 3)
        d = t[idx] + P[..., 3:4] * b1[idx] + P[..., 4:5] * b2[idx]
        return rodrigues(P[..., :3]), d / np.linalg.norm(d, axis=-1, keepdims=True)

    def residuals(P, idx):  # (len(idx), m, 5) -> (len(idx), m, n)
        R_, d = poses(P, idx)
        return _sampson_stack(skew(d) @ R_, h1[idx], h2[idx]) * inv_scale[idx]

    P = np.zeros((k, 5))
    P[:, :3] = Rotation.from_matrix(np.broadcast_to(np.asarray(R, float).reshape(-1, 3, 3), (k, 3, 3))).as_rotvec()
    everyone = np.arange(k)
    r = residuals(P[:, None], everyone)[:, 0]
    current = np.log1p(r * r).sum(axis=1)
    damping = np.full(k, 1e-3)
    active = everyone  # the problems still iterating: only they are evaluated
    eye = np.eye(5)
    for _ in range(max_iterations):
        Pa, ra, ca = P[active], r[active], current[active]
        steps = 1.5e-8 * np.maximum(1.0, np.abs(Pa))  # (a, 5)
        J = (residuals(Pa[:, None] + steps[:, None] * eye, active) - ra[:, None]) / steps[:, :, None]  # (a, 5, n)
        s = ra * ra
        A = np.einsum("kin,kjn->kij", J * np.maximum((1 - s) / (1 + s) ** 2, 1e-3)[:, None], J)
        g = np.einsum("kin,kn->ki", J, ra / (1 + s))
        diag = np.einsum("kii->ki", A) + 1e-12
        lam = damping[active]
        step = np.linalg.solve(A + lam[:, None, None] * diag[:, :, None] * eye, -g[..., None])[..., 0]
        r_new = residuals((Pa + step)[:, None], active)[:, 0]
        new = np.log1p(r_new * r_new).sum(axis=1)
        better = new < ca
        # converged: a step that gains, or would gain to first order, almost nothing (at the minimum the
        # cost's rounding rejects such steps)
        predicted = -2 * np.einsum("ki,ki->k", g, step)
        converged = (better & (ca - new < 1e-6 * ca)) | (~better & (predicted < 1e-6 * ca))
        won = active[better]
        P[won], r[won], current[won] = Pa[better] + step[better], r_new[better], new[better]
        damping[active] = np.where(better, np.maximum(lam / 10, 1e-9), lam * 10)
        active = active[~converged & (damping[active] < 1e8)]  # no step decreases the cost: a minimum
        if not len(active):
            break
    R_, d = poses(P[:, None], everyone)
    return R_[:, 0], d[:, 0]


def rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3) (radians)."""
    theta2 = np.sum(w * w, axis=-1)[..., None, None]
    theta = np.sqrt(theta2)
    small = theta2 < 1e-12
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1 - theta2 / 6, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24, (1 - np.cos(safe)) / safe**2)
    W = skew(w)
    return np.eye(3) + a * W + b * (W @ W)


def _sampson_stack(E: np.ndarray, h1: np.ndarray, h2: np.ndarray) -> np.ndarray:
    """Sampson distances (k, m, n) of essential matrices (k, m, 3, 3) for points (k, 1, n, 3) (the last
    coordinate 1): E x1 and Eᵀ x2 as one product each over the points held as columns."""
    x1, x2 = np.swapaxes(h1, -1, -2), np.swapaxes(h2, -1, -2)  # (k, 1, 3, n)
    ex1 = E @ x1  # (k, m, 3, n)
    etx2 = np.swapaxes(E[..., :2], -1, -2) @ x2  # the first two rows of Eᵀ x2: (k, m, 2, n)
    num = (ex1 * x2).sum(axis=-2)
    den = np.sqrt(np.square(ex1[..., :2, :]).sum(axis=-2) + np.square(etx2).sum(axis=-2))
    return num / np.maximum(den, 1e-15)
