"""Operations on point clouds (``recon.io.ply.PointCloud``)."""

from __future__ import annotations

import numpy as np

from recon.io.ply import PointCloud


def voxel_down(cloud: PointCloud, voxel: float) -> PointCloud:
    """One point per voxel: mean position, colour and normal; scalars averaged."""
    keys = np.floor(cloud.points / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()

    def mean(values):
        values = np.asarray(values, np.float64).reshape(len(inverse), -1)
        out = np.zeros((len(counts), values.shape[1]))
        np.add.at(out, inverse, values)
        return out / counts[:, None]

    normals = None
    if cloud.normals is not None:
        normals = mean(cloud.normals)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    colors = np.round(mean(cloud.colors)).astype(np.uint8) if cloud.colors is not None else None
    scalars = {k: mean(v)[:, 0].astype(np.float32) for k, v in cloud.scalars.items()}
    return PointCloud(mean(cloud.points), colors, normals, scalars)
