"""Voxel down-sampling of a point cloud."""

from __future__ import annotations

import numpy as np

from recon.geometry.cloud import voxel_down
from recon.io.ply import PointCloud


def _by_hand(points, colors, normals, voxel):
    cells = {}
    for k, key in enumerate(map(tuple, np.floor(points / voxel).astype(np.int64))):
        cells.setdefault(key, []).append(k)
    out = []
    for key in sorted(cells):
        at = cells[key]
        n = normals[at].mean(axis=0)
        out.append((points[at].mean(axis=0), np.round(colors[at].mean(axis=0)), n / np.linalg.norm(n), len(at)))
    return out


def test_voxel_down_averages_each_voxel_in_the_order_of_its_indices():
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (3000, 3))
    colors = rng.integers(0, 256, (3000, 3)).astype(np.uint8)
    normals = rng.normal(size=(3000, 3)) + [0, 0, 3]
    views = rng.integers(1, 9, 3000).astype(np.uint16)
    for far in (None, [1e17, 0, 0]):  # a stray point so far that the voxels overflow one integer
        p = points if far is None else np.r_[points, [far]]
        c, n, v = (colors, normals, views) if far is None else (np.r_[colors, [[1, 2, 3]]], np.r_[normals, [[0, 0, 1]]],
                                                                 np.r_[views, [4]].astype(np.uint16))
        down = voxel_down(PointCloud(p, c, n, {"views": v}), 0.25)
        expected = _by_hand(p, c, n, 0.25)
        assert len(down) == len(expected)
        assert np.allclose(down.points, [e[0] for e in expected], rtol=0, atol=1e-9 * max(1, np.abs(p).max()))
        assert np.array_equal(down.colors, np.array([e[1] for e in expected], np.uint8))
        assert np.allclose(down.normals, [e[2] for e in expected])
        assert down.scalars["views"].dtype == np.uint16
