"""Tracks: connected components of verified matches over all images.

A match whose two keypoints have no matched keypoint in common, while each lies on a triangle of
other matches (three keypoints matched to each other), is dropped first: a wrong match joins two
points' observations so, and their track would otherwise carry both (the triangulation keeps one
point and leaves the other's observations unused). A track seen only through chains of consecutive
pairs has no triangles and is left whole. A component that still holds two keypoints of one image
is split rather than dropped: its matches are joined again, pairs with more inliers first, skipping
each join that would put two keypoints of one image into one track (a compiled union-find,
``_consistent_roots``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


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

    @cached_property
    def track_of_row(self) -> np.ndarray:
        """(M,) the track of each row of ``flat``."""
        return np.repeat(np.arange(len(self.start) - 1), np.diff(self.start))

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


@njit(cache=True)
def _consistent_roots(n: int, edges: np.ndarray, node_image: np.ndarray, n_images: int) -> np.ndarray:
    """Union-find over ``edges`` (in order) that never joins two keypoints of one image; the root
    of each of the n nodes. A set is a linked list of its nodes: a join first stamps the smaller
    set's images, then looks for them in the larger set (tracks hold at most one node per image)."""
    parent = np.arange(n)
    size = np.ones(n, np.int64)
    nxt = np.full(n, -1)  # linked list of each set's nodes, from its root
    tail = np.arange(n)
    stamp = np.full(n_images, -1)
    for e in range(len(edges)):
        ra, rb = edges[e, 0], edges[e, 1]
        while parent[ra] != ra:
            parent[ra] = parent[parent[ra]]
            ra = parent[ra]
        while parent[rb] != rb:
            parent[rb] = parent[parent[rb]]
            rb = parent[rb]
        if ra == rb:
            continue
        if size[ra] < size[rb]:
            ra, rb = rb, ra
        node = rb
        while node >= 0:
            stamp[node_image[node]] = e
            node = nxt[node]
        shared = False
        node = ra
        while node >= 0:
            if stamp[node_image[node]] == e:
                shared = True
                break
            node = nxt[node]
        if shared:
            continue
        parent[rb] = ra
        size[ra] += size[rb]
        nxt[tail[ra]] = rb
        tail[ra] = tail[rb]
    for k in range(n):
        root = k
        while parent[root] != root:
            root = parent[root]
        parent[k] = root
    return parent


@njit(cache=True)
def _share_a_neighbour(indptr: np.ndarray, indices: np.ndarray, u: int, v: int) -> bool:
    a, a_end, b, b_end = indptr[u], indptr[u + 1], indptr[v], indptr[v + 1]
    while a < a_end and b < b_end:
        if indices[a] == indices[b]:
            return True
        if indices[a] < indices[b]:
            a += 1
        else:
            b += 1
    return False


@njit(cache=True)
def _lone_links(indptr: np.ndarray, indices: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Per match (rows[e], cols[e]) of a simple undirected graph (CSR, both directions, sorted): whether
    its ends share no neighbour while each lies on a triangle of other matches."""
    n = len(indptr) - 1
    on_triangle = np.zeros(n, np.bool_)
    for u in range(n):
        for k in range(indptr[u], indptr[u + 1]):
            if _share_a_neighbour(indptr, indices, u, indices[k]):
                on_triangle[u] = True
                break
    out = np.zeros(len(rows), np.bool_)
    for e in range(len(rows)):
        u, v = rows[e], cols[e]
        out[e] = on_triangle[u] and on_triangle[v] and not _share_a_neighbour(indptr, indices, u, v)
    return out


def _without_lone_links(n: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Which matches (keypoint ``rows`` to ``cols``, n keypoints) to keep: all but ``_lone_links``."""
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n)).tocsr()
    graph = (graph + graph.T).tocsr()
    graph.sum_duplicates()
    graph.sort_indices()
    return ~_lone_links(graph.indptr, graph.indices, rows, cols)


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
    keep = _without_lone_links(n, rows, cols)
    rows, cols, weights = rows[keep], cols[keep], weights[keep]
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    node_image = np.searchsorted(offsets, np.arange(n), side="right") - 1
    nodes = np.nonzero(sizes[labels] >= 2)[0]
    order = nodes[np.argsort(labels[nodes], kind="stable")]
    # a component holding two keypoints of one image is conflicting: it has fewer (label, image) pairs than nodes
    n_images = len(num_keypoints)
    distinct = np.bincount(np.unique(labels[order] * n_images + node_image[order]) // n_images, minlength=len(sizes))
    conflicting = distinct < sizes
    bad = conflicting[labels[order]]
    kept = order[~bad]  # consistent components: nodes by label, ascending within each
    _, kept_sizes = np.unique(labels[kept], return_counts=True)
    groups_nodes, groups_sizes = [kept], [kept_sizes]
    if bad.any():
        # split the conflicting components: their matches joined again, strongest pairs first
        split = order[bad]
        local = np.full(n, -1)
        local[split] = np.arange(len(split))
        edge_mask = local[rows] >= 0
        by_strength = np.argsort(-weights[edge_mask], kind="stable")
        edges = np.stack([local[rows[edge_mask]], local[cols[edge_mask]]], axis=1)[by_strength]
        roots = _consistent_roots(len(split), edges, node_image[split], n_images)
        # the parts of each component by their first node, each part's nodes ascending
        _, first, part = np.unique(roots, return_index=True, return_inverse=True)
        part_rank = np.empty(len(first), np.int64)
        part_rank[np.lexsort((first, labels[split][first]))] = np.arange(len(first))
        ranked = part_rank[part]
        sorted_nodes = split[np.argsort(ranked, kind="stable")]
        part_sizes = np.bincount(ranked)
        big = part_sizes >= 2
        groups_nodes.append(sorted_nodes[big[np.repeat(np.arange(len(part_sizes)), part_sizes)]])
        groups_sizes.append(part_sizes[big])
    sizes = np.concatenate(groups_sizes).astype(np.int64)
    start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    nodes = np.concatenate(groups_nodes).astype(np.int64)
    imgs = node_image[nodes]
    flat = np.stack([imgs, nodes - offsets[imgs]], axis=1).astype(np.int64)
    tracks = Tracks([flat[a:b] for a, b in zip(start[:-1], start[1:])], of_keypoint, slot_of_keypoint, flat, start)
    track_of = tracks.track_of_row
    slot = np.arange(len(nodes)) - start[track_of]
    for i in np.unique(imgs):
        mine = imgs == i
        of_keypoint[i][flat[mine, 1]] = track_of[mine]
        slot_of_keypoint[i][flat[mine, 1]] = slot[mine]
    return tracks
