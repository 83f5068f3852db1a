"""ETH3D-style evaluation of a point cloud against a ground-truth cloud, at distance tolerances.

Following the ETH3D multi-view protocol (Schöps et al., CVPR 2017):
- accuracy(τ): fraction of reconstruction points whose nearest GT point is within τ, counting only
  points in *observed space*; completeness(τ): fraction of GT points with a reconstruction point
  within τ; F1 = 2PR/(P+R).
- Both are normalised per volume: points are grouped into cubic voxels of ``voxel_size``, each voxel's
  fraction is computed, and the voxels are averaged with equal weight, so dense patches do not
  dominate.
- Accuracy to a surface: with the GT's exact surface (a synthetic scene's mesh), a reconstruction
  point's distance is to that surface (point to triangle) rather than to the nearest GT point, whose
  spacing would otherwise cap accuracy at tolerances below it; completeness stays against the points.
- Observed space: ETH3D leaves out reconstruction points where its scanner saw nothing. Without
  scanner visibility, every point counts by default (an outlier anywhere is inaccurate: the strict
  reading); with ``observed_radius`` only points within that distance of the GT count (use it when the
  GT covers part of the scene, e.g. one scanned façade).
Distances are in the clouds' units (metres where the GT is metric).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

DEFAULT_TOLERANCES = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5)


@dataclass
class CloudEvaluation:
    tolerances: list[float]
    accuracy: list[float]
    completeness: list[float]
    f1: list[float]
    n_points: int           # reconstruction points
    n_evaluated: int        # of those, in observed space
    n_gt: int
    rec_distances: np.ndarray  # per reconstruction point: distance to the nearest GT point (or the surface)

    def as_dict(self) -> dict:
        return {"tolerances": self.tolerances, "accuracy": self.accuracy, "completeness": self.completeness,
                "f1": self.f1, "n_points": self.n_points, "n_evaluated": self.n_evaluated, "n_gt": self.n_gt}


def _voxel_mean(points: np.ndarray, flags: np.ndarray, voxel_size: float | None) -> np.ndarray:
    """Per tolerance (rows of ``flags``), the mean over voxels of the within-voxel fraction."""
    if len(points) == 0:
        return np.zeros(flags.shape[0])
    if not voxel_size:
        return flags.mean(axis=1)
    keys = np.floor(points / voxel_size).astype(np.int64)
    _, voxel = np.unique(keys, axis=0, return_inverse=True)
    voxel = voxel.ravel()
    counts = np.bincount(voxel).astype(float)
    return np.array([(np.bincount(voxel, weights=f) / counts).mean() for f in flags.astype(float)])


def surface_distances(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact distance (point to triangle, Open3D) of each point (N×3) to the triangle mesh's surface."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32)))
    points = np.asarray(points, np.float32).reshape(-1, 3)
    return np.concatenate([np.zeros(0)] + [scene.compute_distance(o3d.core.Tensor(points[k:k + 1_000_000])).numpy()
                                            for k in range(0, len(points), 1_000_000)]).astype(np.float64)


def evaluate_cloud(rec: np.ndarray, gt: np.ndarray, tolerances=DEFAULT_TOLERANCES,
                   voxel_size: float | None = None, observed_radius: float | None = None,
                   surface: tuple[np.ndarray, np.ndarray] | None = None) -> CloudEvaluation:
    """Accuracy, completeness and F1 (fractions 0–1) of ``rec`` (N×3) against ``gt`` (M×3); with
    ``surface`` (vertices, faces of the GT's exact surface) accuracy is to that surface."""
    rec = np.asarray(rec, np.float64).reshape(-1, 3)
    gt = np.asarray(gt, np.float64).reshape(-1, 3)
    if len(gt) == 0:
        raise ValueError("the ground-truth cloud is empty")
    tol = np.asarray(sorted(float(t) for t in tolerances))
    if surface is not None:
        d_rec = surface_distances(rec, *surface)
    else:
        d_rec = cKDTree(gt).query(rec, workers=-1)[0] if len(rec) else np.zeros(0)
    d_gt = cKDTree(rec).query(gt, workers=-1)[0] if len(rec) else np.full(len(gt), np.inf)
    observed = d_rec <= observed_radius if observed_radius is not None else np.ones(len(rec), bool)
    accuracy = _voxel_mean(rec[observed], d_rec[observed][None, :] <= tol[:, None], voxel_size)
    completeness = _voxel_mean(gt, d_gt[None, :] <= tol[:, None], voxel_size)
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = np.where(accuracy + completeness > 0,
                      2 * accuracy * completeness / (accuracy + completeness), 0.0)
    return CloudEvaluation(tol.tolist(), accuracy.tolist(), completeness.tolist(), f1.tolist(),
                           len(rec), int(observed.sum()), len(gt), d_rec)


def error_colors(distances: np.ndarray, max_distance: float) -> np.ndarray:
    """uint8 RGB per point: green (0) → yellow → red (≥ max_distance)."""
    x = np.clip(np.asarray(distances, float) / max_distance, 0, 1)
    r = np.clip(2 * x, 0, 1)
    g = np.clip(2 * (1 - x), 0, 1)
    return (np.stack([r, g, np.zeros_like(x)], axis=1) * 255).astype(np.uint8)
