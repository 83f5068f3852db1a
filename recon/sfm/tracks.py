"""Tracks: connected components of verified matches over all images.

A component that holds two keypoints of one image (a wrong match somewhere in it) is split rather
than dropped: its matches are joined again, pairs with more inliers first, skipping each join that
would put two keypoints of one image into one track.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from recon.graph import UnionFind


@dataclass
class Tracks:
    """``elements[k]`` is an (m, 2) array of (image index, keypoint index) of track k, a view of
    ``flat[start[k]:start[k + 1]]``; ``of_keypoint[i][j]`` is the track of keypoint j of image i, or
    -1, and ``slot_of_keypoint[i][j]`` its row in that track's elements."""

    elements: list[np.ndarray]
    of_keypoint: list[np.ndarray]
    slot_of_keypoint: list[np.ndarray]
    flat: np.ndarray  # (M, 2) int64
    start: np.ndarray  # (n_tracks + 1,) int64

    def gather(self, tracks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows of ``flat`` of the given tracks, in order, and which of ``tracks`` each row is of."""
        tracks = np.asarray(tracks, np.int64)
        counts = self.start[tracks + 1] - self.start[tracks]
        owner = np.repeat(np.arange(len(tracks)), counts)
        first = np.cumsum(counts) - counts
        return self.start[tracks][owner] + np.arange(int(counts.sum())) - first[owner], owner

    def active_rows(self, tracks: list, active: dict) -> tuple[np.ndarray, np.ndarray]:
        """``gather`` of the tracks' rows that ``active`` (track id → bool per element) keeps."""
        rows, owner = self.gather(np.asarray(tracks, np.int64))
        if not len(rows):
            return rows, owner
        keep = np.concatenate([active[t] for t in tracks])
        return rows[keep], owner[keep]


def _split_consistently(nodes: np.ndarray, edges: np.ndarray, node_image: np.ndarray) -> list[np.ndarray]:
    """Union-find over ``edges`` (in order) that never joins two keypoints of one image."""
    sets = UnionFind(int(n) for n in nodes)
    images = {int(n): {int(node_image[n])} for n in nodes}  # per root
    for a, b in edges:
        ra, rb = sets.find(int(a)), sets.find(int(b))
        if ra == rb or images[ra] & images[rb]:
            continue
        root = sets.union(ra, rb)
        images[root] = images.pop(ra) | images.pop(rb)
    return [np.array(g) for g in sets.groups() if len(g) >= 2]


def build_tracks(num_keypoints: list[int], pair_inliers: dict[tuple[int, int], np.ndarray]) -> Tracks:
    """Tracks from inlier matches between image indices (i, j)."""
    offsets = np.concatenate([[0], np.cumsum(num_keypoints)])
    rows, cols, weights = [], [], []
    for (i, j), inl in pair_inliers.items():
        if len(inl):
            rows.append(offsets[i] + inl[:, 0].astype(np.int64))
            cols.append(offsets[j] + inl[:, 1].astype(np.int64))
            weights.append(np.full(len(inl), len(inl)))
    n = int(offsets[-1])
    of_keypoint = [np.full(k, -1, np.int64) for k in num_keypoints]
    slot_of_keypoint = [np.full(k, -1, np.int64) for k in num_keypoints]
    if not rows:
        return Tracks([], of_keypoint, slot_of_keypoint, np.zeros((0, 2), np.int64), np.zeros(1, np.int64))
    rows, cols, weights = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    node_image = np.searchsorted(offsets, np.arange(n), side="right") - 1
    nodes = np.nonzero(sizes[labels] >= 2)[0]
    order = nodes[np.argsort(labels[nodes], kind="stable")]
    splits = np.nonzero(np.diff(labels[order]))[0] + 1
    groups, conflicting = [], []
    for group in np.split(order, splits):
        imgs = node_image[group]
        (conflicting if len(np.unique(imgs)) != len(imgs) else groups).append(group)
    if conflicting:
        bad = np.zeros(n, bool)
        bad[np.concatenate(conflicting)] = True
        edge_mask = bad[rows]
        by_strength = np.argsort(-weights[edge_mask], kind="stable")
        edges = np.stack([rows[edge_mask], cols[edge_mask]], axis=1)[by_strength]
        edge_label = labels[edges[:, 0]]
        for group in conflicting:
            groups.extend(_split_consistently(group, edges[edge_label == labels[group[0]]], node_image))
    sizes = np.array([len(g) for g in groups], np.int64)
    start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    nodes = np.concatenate(groups).astype(np.int64) if groups else np.zeros(0, np.int64)
    imgs = node_image[nodes]
    flat = np.stack([imgs, nodes - offsets[imgs]], axis=1).astype(np.int64)
    track_of = np.repeat(np.arange(len(groups)), sizes)
    slot = np.arange(len(nodes)) - start[track_of]
    for i in np.unique(imgs):
        mine = imgs == i
        of_keypoint[i][flat[mine, 1]] = track_of[mine]
        slot_of_keypoint[i][flat[mine, 1]] = slot[mine]
    elements = [flat[a:b] for a, b in zip(start[:-1], start[1:])]
    return Tracks(elements, of_keypoint, slot_of_keypoint, flat, start)
