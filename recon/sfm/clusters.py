"""SfM of large image sets by overlapping clusters, reconstructed in parallel and merged.

1. The view graph (images, verified pairs weighted by inliers) is cut by recursive spectral bisection
   (the sign of the Fiedler vector of its normalised Laplacian, split at the median) until every part
   has at most ``max_cluster_size`` images; each part then takes in the ``cluster_overlap`` outside
   images most strongly matched to it, so neighbouring clusters share images.
2. Each cluster is reconstructed by the incremental mapper on its own images and pairs — one work
   unit per cluster on the executor (process pool or Dask).
3. Clusters are merged into the largest one, the one sharing most registered images first: a Sim(3)
   (rotation from the shared cameras' orientations, scale and shift from their centres) maps each
   cluster's poses into the merged frame; images already merged keep their pose.
4. All tracks are triangulated again in the merged frame and a global bundle adjustment (with the
   intrinsics) refines everything, followed by the mapper's usual filter, retriangulation and final BA.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from recon.config import SfmOptions
from recon.geometry import chordal_mean
from recon.sfm.mapper import IncrementalMapper, Model, SfmInput, SfmResult


def split_view_graph(n_images: int, pair_weights: dict[tuple[int, int], float], max_size: int,
                     overlap: int) -> list[list[int]]:
    """Overlapping clusters (sorted image index lists) of at most ``max_size`` + ``overlap`` images."""
    return add_overlap(view_graph_parts(n_images, pair_weights, max_size), pair_weights, overlap)


def _weight_matrix(n_images: int, pair_weights: dict[tuple[int, int], float]) -> np.ndarray:
    W = np.zeros((n_images, n_images))
    for (i, j), w in pair_weights.items():
        W[i, j] = W[j, i] = w
    return W


def view_graph_parts(n_images: int, pair_weights: dict[tuple[int, int], float], max_size: int) -> list[list[int]]:
    """Disjoint parts (sorted image index lists) of at most ``max_size`` images, by recursive bisection."""
    W = _weight_matrix(n_images, pair_weights)
    parts = []
    stack = [np.arange(n_images)]
    while stack:
        part = stack.pop()
        if len(part) <= max_size:
            parts.append(sorted(part.tolist()))
            continue
        stack.extend(_bisect(W[np.ix_(part, part)], part))
    return sorted(parts, key=lambda p: p[0])


def add_overlap(parts: list[list[int]], pair_weights: dict[tuple[int, int], float], overlap: int) -> list[list[int]]:
    """Each part with the ``overlap`` outside images most strongly matched to it."""
    W = _weight_matrix(sum(map(len, parts)), pair_weights)
    clusters = []
    for part in parts:
        inside = np.zeros(len(W), bool)
        inside[part] = True
        strength = W[:, part].sum(1)
        strength[inside] = -1
        extra = [int(j) for j in np.argsort(-strength)[:overlap] if strength[j] > 0]
        clusters.append(sorted(set(part) | set(extra)))
    return clusters


def _bisect(W: np.ndarray, index: np.ndarray) -> list[np.ndarray]:
    """Two halves of a graph by the Fiedler vector of its normalised Laplacian, split at the median."""
    degree = W.sum(1)
    d = 1.0 / np.sqrt(np.maximum(degree, 1e-12))
    L = np.eye(len(W)) - d[:, None] * W * d[None, :]
    _, vectors = np.linalg.eigh(L)
    fiedler = vectors[:, 1] * d
    order = np.argsort(fiedler, kind="stable")
    half = len(order) // 2
    return [index[np.sort(order[:half])], index[np.sort(order[half:])]]


@dataclass
class ClusterTask:
    images: list[int]  # global image indices, in the order of ``data``'s images
    data: SfmInput
    options: SfmOptions


def subset(data: SfmInput, images: list[int]) -> SfmInput:
    """The input restricted to ``images`` (re-indexed 0..len-1 in that order)."""
    local = {g: k for k, g in enumerate(images)}
    geoms = {(local[i], local[j]): g for (i, j), g in data.geometries.items() if i in local and j in local}
    return SfmInput([data.keypoints[g] for g in images], data.image_camera[images], data.camera_models,
                    data.camera_unified, geoms)


def reconstruct_cluster(task: ClusterTask) -> dict:
    """A cluster's largest model: poses by global image index, and the refined intrinsics."""
    result = IncrementalMapper(task.data, task.options, logging.getLogger("recon.sfm.cluster")).run()
    if not result.models:
        return {"R": {}, "t": {}, "unified": task.data.camera_unified}
    model = result.models[0]
    return {"R": {task.images[i]: R for i, R in model.R.items()},
            "t": {task.images[i]: t for i, t in model.t.items()}, "unified": model.unified}


def merge_clusters(results: list[dict], min_shared: int = 3) -> tuple[dict, dict, np.ndarray, list[int]]:
    """(R, t, unified, unmerged cluster indices): every cluster mapped into the largest one's frame."""
    order = sorted(range(len(results)), key=lambda k: -len(results[k]["R"]))
    first = order[0]
    R, t = dict(results[first]["R"]), dict(results[first]["t"])
    unified = results[first]["unified"]
    left = [k for k in order[1:] if results[k]["R"]]
    while left:
        shared = {k: sorted(set(results[k]["R"]) & set(R)) for k in left}
        k = max(left, key=lambda c: len(shared[c]))
        if len(shared[k]) < min_shared:
            break
        left.remove(k)
        s, Rs, ts = _similarity(results[k], R, t, shared[k])  # X_merged = s Rs X_cluster + ts
        for i in results[k]["R"]:
            if i in R:
                continue
            R_new = results[k]["R"][i] @ Rs.T
            R[i], t[i] = R_new, s * results[k]["t"][i] - R_new @ ts
    return R, t, unified, left


def _similarity(cluster: dict, R: dict, t: dict, shared: list[int]) -> tuple[float, np.ndarray, np.ndarray]:
    """Sim(3) from a cluster's frame into the merged one: the rotation from the shared cameras'
    orientations (chordal mean of R_mergedᵀ R_cluster — the centres of a street sequence are nearly
    collinear and leave the roll about the street free), then scale and shift from their centres."""
    Rs = chordal_mean([R[i].T @ cluster["R"][i] for i in shared])
    src = np.array([Rs @ (-cluster["R"][i].T @ cluster["t"][i]) for i in shared])
    dst = np.array([-R[i].T @ t[i] for i in shared])
    a, b = src - src.mean(0), dst - dst.mean(0)
    s = float((a * b).sum() / max((a * a).sum(), 1e-300))
    return s, Rs, dst.mean(0) - s * src.mean(0)


def clustered_sfm(data: SfmInput, options: SfmOptions, executor, log: logging.Logger | None = None) -> SfmResult:
    """SfM by clusters (see the module docstring); one merged model, largest first."""
    log = log or logging.getLogger("recon.sfm")
    n = len(data.keypoints)
    weights = {k: float(len(g.inliers)) for k, g in data.geometries.items() if len(g.inliers)}
    parts = view_graph_parts(n, weights, options.max_cluster_size)
    clusters = add_overlap(parts, weights, options.cluster_overlap)
    log.info(f"[sfm] {n} images in {len(clusters)} clusters of {min(map(len, clusters))}–{max(map(len, clusters))}")
    tasks = [ClusterTask(c, subset(data, c), options) for c in clusters]
    position = {tuple(c): k for k, c in enumerate(clusters)}
    results = [None] * len(tasks)
    for task, result in executor.map_unordered(reconstruct_cluster, tasks):
        results[position[tuple(task.images)]] = result
    R, t, unified, unmerged = merge_clusters(results)
    mapper = IncrementalMapper(data, options, log)
    model = Model(unified.copy(), R=R, t=t)
    mapper.refine_merged(model)
    registered = set(model.R)
    reasons = {i: ("its cluster shares fewer than 3 registered images with the others" if any(
        i in clusters[k] for k in unmerged) else "not registered in its cluster")
        for i in range(n) if i not in registered}
    return SfmResult([model], mapper.tracks, reasons, parts=[[i for i in p if i in registered] for p in parts])
