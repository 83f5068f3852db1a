"""Pair selection: which images are matched.

``exhaustive`` (all pairs), ``sequential`` (each image with the next ``sequential_overlap`` in name
order, plus retrieval neighbours for loop closure), ``retrieval`` (top-k by VLAD similarity of the
SIFT descriptors) and ``auto`` (exhaustive up to ``exhaustive_limit`` images, else retrieval).
"""

from __future__ import annotations

from itertools import combinations

import cv2
import numpy as np

from recon.config import PairOptions


def exhaustive_pairs(n: int) -> list[tuple[int, int]]:
    return list(combinations(range(n), 2))


def sequential_pairs(n: int, overlap: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(n) for j in range(i + 1, min(n, i + 1 + overlap))]


def train_vocabulary(descriptor_sets: list[np.ndarray], size: int, seed: int = 0) -> np.ndarray:
    """k-means centres (size, 128) of a sample of the descriptors (float, unit norm)."""
    rng = np.random.default_rng(seed)
    per_image = max(50, 100_000 // max(1, len(descriptor_sets)))
    sample = []
    for d in descriptor_sets:
        if len(d):
            sample.append(d[rng.choice(len(d), min(len(d), per_image), replace=False)])
    data = np.concatenate(sample).astype(np.float32) / 512.0
    k = min(size, len(data))
    cv2.setRNGSeed(seed)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 1e-4)
    _, _, centres = cv2.kmeans(data, k, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    return centres


def vlad(descriptors: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """VLAD with intra-normalisation and signed square root, L2-normalised."""
    k = len(centres)
    out = np.zeros((k, centres.shape[1]), np.float32)
    if len(descriptors):
        d = descriptors.astype(np.float32) / 512.0
        dist = (d**2).sum(1)[:, None] - 2 * d @ centres.T + (centres**2).sum(1)[None]
        assign = dist.argmin(1)
        np.add.at(out, assign, d - centres[assign])
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
    out = np.sign(out) * np.sqrt(np.abs(out))
    v = out.ravel()
    return v / max(np.linalg.norm(v), 1e-12)


def retrieval_pairs(descriptor_sets: list[np.ndarray], k: int, vocab_size: int,
                    cross_k: int = 0) -> list[tuple[int, int]]:
    """Each image with its ``k`` most similar images by VLAD; symmetric, each pair once.

    The k nearest neighbours can split one capture into parts with no pair between them (three rings
    of views at different elevations: every image's nearest are on its own ring). Where they do,
    each image is also paired with its ``cross_k`` most similar images in the other parts, so that
    verification, not retrieval, decides whether the parts connect."""
    n = len(descriptor_sets)
    centres = train_vocabulary(descriptor_sets, vocab_size)
    g = np.stack([vlad(d, centres) for d in descriptor_sets])
    sim = g @ g.T
    np.fill_diagonal(sim, -np.inf)
    pairs = set()
    for i in range(n):
        for j in np.argsort(-sim[i], kind="stable")[: min(k, n - 1)]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    parts = pair_graph_components(n, pairs)
    if cross_k and parts.max() > 0:
        for i in range(n):
            outside = np.nonzero(parts != parts[i])[0]
            for j in outside[np.argsort(-sim[i, outside], kind="stable")[:cross_k]]:
                pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def pair_graph_components(n: int, pairs) -> np.ndarray:
    """Connected-component label of each of ``n`` images in the graph of ``pairs``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edges = np.array(sorted(pairs), np.int64).reshape(-1, 2)
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def select_pairs(n: int, descriptors, opts: PairOptions) -> tuple[str, list[tuple[int, int]]]:
    """The method used and the pairs (indices of ``n`` images in name order); ``descriptors()`` loads the
    descriptor sets. Not for ``pairs-file``, whose pairs the stage reads (``recon.io.pairs``)."""
    method = opts.method
    if method == "auto":
        method = "exhaustive" if n <= opts.exhaustive_limit else "retrieval"
    if method == "exhaustive":
        return method, exhaustive_pairs(n)
    if method == "sequential":
        pairs = set(sequential_pairs(n, opts.sequential_overlap))
        if opts.loop_closure and n > opts.sequential_overlap + 1:
            pairs |= set(retrieval_pairs(descriptors(), opts.retrieval_k, opts.vocab_size, opts.retrieval_cross_k))
        return method, sorted(pairs)
    if method == "retrieval":
        return method, retrieval_pairs(descriptors(), opts.retrieval_k, opts.vocab_size, opts.retrieval_cross_k)
    raise ValueError(f"pair selection method {method!r}")
