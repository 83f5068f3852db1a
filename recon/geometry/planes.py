"""Dominant planes of a point cloud (the ground, façades), by sequential RANSAC."""

from __future__ import annotations

import numpy as np


def scene_planes(points: np.ndarray, max_planes: int = 4, min_share: float = 0.03,
                 seed: int = 0) -> list[tuple[np.ndarray, float]]:
    """Up to ``max_planes`` planes (unit normal n, offset c: nᵀX = c, world frame), most supported first,
    that many of the sparse ``points`` (N×3) lie on — the ground, façades — by sequential RANSAC over
    point triples: inliers within 0.3 % of the scene's extent (1st–99th percentile box), each plane
    holding at least ``min_share`` of the points. A ground seen at a grazing angle is triangulated poorly in height: on the synthetic
    building it holds 6 % of the sparse points (true cameras) but only 4 % within the band."""
    if len(points) < 50:
        return []
    X = np.asarray(points, float)
    extent = float(np.linalg.norm(np.percentile(X, 99, 0) - np.percentile(X, 1, 0)))
    threshold = 0.003 * extent
    rng = np.random.default_rng(seed)
    left, planes = X, []
    while len(planes) < max_planes and len(left) >= 50:
        best, best_count = None, 0
        for _ in range(500):
            a, b, c = left[rng.choice(len(left), 3, replace=False)]
            n = np.cross(b - a, c - a)
            norm = np.linalg.norm(n)
            if norm < 1e-12:
                continue
            n /= norm
            count = int((np.abs((left - a) @ n) < threshold).sum())
            if count > best_count:
                best, best_count = (n, float(n @ a)), count
        if best is None or best_count < min_share * len(X):
            break
        inliers = np.abs(left @ best[0] - best[1]) < threshold
        centre = left[inliers].mean(0)
        spread = left[inliers] - centre
        n = np.linalg.eigh(spread.T @ spread)[1][:, 0]  # least-squares normal: the scatter's smallest axis
        planes.append((n, float(n @ centre)))
        # the plane's noisier points go with it (three times the band), or they come back as a second
        # copy of it a few degrees off
        left = left[np.abs(left @ n - n @ centre) >= 3 * threshold]
    return planes
