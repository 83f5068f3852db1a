"""Operations on point clouds (``recon.io.ply.PointCloud``)."""

from __future__ import annotations

import numpy as np

from recon.io.ply import PointCloud


def voxel_down(cloud: PointCloud, voxel: float) -> PointCloud:
    """One point per voxel, in the order of the voxels' (x, y, z) indices: mean position, colour and
    normal; scalars averaged (integer ones rounded)."""
    cells = np.floor(cloud.points / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    if np.prod(span.astype(float)) < 2.0**62:  # one integer per voxel, ordered as the rows are
        keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
        _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    else:  # far stray points: too many voxels for one integer
        _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
        inverse = inverse.ravel()

    def mean(values):
        values = np.asarray(values, np.float64).reshape(len(inverse), -1)
        sums = [np.bincount(inverse, weights=values[:, j], minlength=len(counts)) for j in range(values.shape[1])]
        return np.stack(sums, axis=1) / counts[:, None]

    normals = None
    if cloud.normals is not None:
        normals = mean(cloud.normals)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    colors = np.round(mean(cloud.colors)).astype(np.uint8) if cloud.colors is not None else None
    scalars = {k: _as_scalar(mean(v)[:, 0], v.dtype) for k, v in cloud.scalars.items()}
    return PointCloud(mean(cloud.points), colors, normals, scalars)


def transformed(cloud: PointCloud, T: np.ndarray) -> PointCloud:
    """The cloud under X' = T X (4×4, a similarity: sR | t); normals rotated by R."""
    T = np.asarray(T, np.float64)
    scale = np.cbrt(np.linalg.det(T[:3, :3]))
    normals = None
    if cloud.normals is not None:
        normals = (cloud.normals @ (T[:3, :3] / scale).T).astype(np.float32)
    return PointCloud(cloud.points @ T[:3, :3].T + T[:3, 3], cloud.colors, normals, dict(cloud.scalars))


def concatenate(clouds: list[PointCloud]) -> PointCloud:
    """One cloud of all points; colours, normals and scalars kept where every cloud has them."""
    def stacked(values):
        return np.concatenate(values) if values and all(v is not None for v in values) else None

    keys = set.intersection(*(set(c.scalars) for c in clouds)) if clouds else set()
    return PointCloud(np.vstack([c.points for c in clouds]), stacked([c.colors for c in clouds]),
                      stacked([c.normals for c in clouds]),
                      {k: np.concatenate([c.scalars[k] for c in clouds]) for k in sorted(keys)})


def _as_scalar(values: np.ndarray, dtype: np.dtype) -> np.ndarray:
    return np.round(values).astype(dtype) if np.issubdtype(dtype, np.integer) else values.astype(np.float32)
