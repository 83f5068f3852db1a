"""Tracks: connected components of verified matches over all images (union-find via scipy)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


@dataclass
class Tracks:
    """``elements[k]`` is an (m, 2) array of (image index, keypoint index) of track k;
    ``of_keypoint[i][j]`` is the track of keypoint j of image i, or -1."""

    elements: list[np.ndarray]
    of_keypoint: list[np.ndarray]


def build_tracks(num_keypoints: list[int], pair_inliers: dict[tuple[int, int], np.ndarray]) -> Tracks:
    """Tracks from inlier matches between image indices (i, j); a track that holds two keypoints of
    one image is inconsistent and dropped."""
    offsets = np.concatenate([[0], np.cumsum(num_keypoints)])
    rows, cols = [], []
    for (i, j), inl in pair_inliers.items():
        if len(inl):
            rows.append(offsets[i] + inl[:, 0].astype(np.int64))
            cols.append(offsets[j] + inl[:, 1].astype(np.int64))
    n = int(offsets[-1])
    of_keypoint = [np.full(k, -1, np.int64) for k in num_keypoints]
    if not rows:
        return Tracks([], of_keypoint)
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    node_image = np.searchsorted(offsets, np.arange(n), side="right") - 1
    nodes = np.nonzero(sizes[labels] >= 2)[0]
    order = nodes[np.argsort(labels[nodes], kind="stable")]
    splits = np.nonzero(np.diff(labels[order]))[0] + 1
    elements = []
    for group in np.split(order, splits):
        imgs = node_image[group]
        if len(np.unique(imgs)) != len(imgs):
            continue
        track = np.stack([imgs, group - offsets[imgs]], axis=1)
        for i, k in track:
            of_keypoint[i][k] = len(elements)
        elements.append(track)
    return Tracks(elements, of_keypoint)
