"""Descriptor matching: mutual nearest neighbours with Lowe's ratio test, resumable per pair.

Distances are COLMAP's: the angle (radians) between unit descriptors. ``brute`` computes the
similarity matrix with one BLAS product per block of rows; ``flann`` uses OpenCV's KD-trees, for
images with very many features.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from recon.config import MatchOptions
from recon.io.database import clear_read_cache, pair_id, read_cached
from recon.workspace import Workspace

_BLOCK = 1024  # rows of the similarity matrix per product (2048: 25 % slower, out of cache)


def unit_descriptors(desc: np.ndarray) -> np.ndarray:
    d = desc.astype(np.float32)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


class BestMatches:
    """Row-wise best and second-best and column-wise best similarity of a matrix fed in blocks of rows.

    A row's best match is mutual when it is also the best of its column (compared by value: a column
    arg-max is several times slower than the matrix product itself)."""

    def __init__(self, n: int, m: int):
        self.best_j = np.zeros(n, np.int64)
        self.best_s = np.full(n, -1.0, np.float32)
        self.second_s = np.full(n, -1.0, np.float32)
        self.col_best_s = np.full(m, -np.inf, np.float32)

    def add(self, start: int, s: np.ndarray) -> None:
        """Rows ``start : start + len(s)`` of the similarity matrix (overwritten)."""
        rows = np.arange(len(s))
        j = s.argmax(axis=1)
        top = s[rows, j]
        np.maximum(self.col_best_s, s.max(axis=0), out=self.col_best_s)
        s[rows, j] = -np.inf  # the second best is the best of the rest
        block = slice(start, start + len(s))
        self.best_j[block], self.best_s[block], self.second_s[block] = j, top, s.max(axis=1)

    def matches(self, opts: MatchOptions) -> np.ndarray:
        mutual = self.best_s >= self.col_best_s[self.best_j]
        return match_filter(self.best_j, self.best_s, self.second_s, mutual, opts)


def match_brute(d1: np.ndarray, d2: np.ndarray, opts: MatchOptions) -> np.ndarray:
    """Matches (k, 2) of indices into d1, d2 (unit float32 rows)."""
    if len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), np.uint32)
    best = BestMatches(len(d1), len(d2))
    for start in range(0, len(d1), _BLOCK):
        best.add(start, d1[start : start + _BLOCK] @ d2.T)
    return best.matches(opts)


def match_flann(d1: np.ndarray, d2: np.ndarray, opts: MatchOptions) -> np.ndarray:
    if len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), np.uint32)
    matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 128})
    fwd = matcher.knnMatch(d1, d2, k=2)
    best_j = np.array([f[0].trainIdx for f in fwd])
    # L2 distance of unit vectors -> cosine similarity
    best_s = np.array([1 - f[0].distance ** 2 / 2 for f in fwd], np.float32)
    second_s = np.array([1 - f[1].distance ** 2 / 2 if len(f) > 1 else -1 for f in fwd], np.float32)
    col_best_i = np.full(len(d2), -1, np.int64)
    if opts.cross_check:
        for b in matcher.knnMatch(d2, d1, k=1):
            if b:
                col_best_i[b[0].queryIdx] = b[0].trainIdx
    mutual = col_best_i[best_j] == np.arange(len(best_j))
    return match_filter(best_j, best_s, second_s, mutual, opts)


def match_filter(best_j, best_s, second_s, mutual, opts: MatchOptions) -> np.ndarray:
    """Matches (row, best_j) passing the distance, ratio and (with cross_check) mutuality tests."""
    angle1 = np.arccos(np.clip(best_s, -1, 1))
    angle2 = np.arccos(np.clip(second_s, -1, 1))
    keep = (angle1 <= opts.max_distance) & (angle1 < opts.ratio * angle2)
    if opts.cross_check:
        keep &= mutual
    i = np.nonzero(keep)[0]
    return np.stack([i, best_j[i]], axis=1).astype(np.uint32)


def match_descriptors(desc1: np.ndarray, desc2: np.ndarray, opts: MatchOptions) -> np.ndarray:
    d1, d2 = unit_descriptors(desc1), unit_descriptors(desc2)
    use_flann = opts.matcher == "flann" or (
        opts.matcher == "auto" and min(len(d1), len(d2)) > opts.flann_min_features
    )
    return match_flann(d1, d2, opts) if use_flann else match_brute(d1, d2, opts)


@dataclass
class MatchTask:
    database: str
    image_id1: int
    image_id2: int
    options: MatchOptions


def match_pair(task: MatchTask) -> np.ndarray:
    return match_descriptors(
        read_cached(task.database, "descriptors", task.image_id1),
        read_cached(task.database, "descriptors", task.image_id2),
        task.options,
    )


def clear(ws: Workspace) -> None:
    if ws.database_path.exists():
        with ws.database() as db:
            db.clear_matches()


def run(ctx) -> dict:
    ws, opts = ctx.workspace, ctx.options.matches
    clear_read_cache()  # in-process runs: features may have changed since the last run (pools are per run)
    pairs = ws.read_pairs()
    with ws.database() as db:
        ids = {im.name: im.image_id for im in db.images()}
        done = db.matched_pair_ids()
        todo = [
            MatchTask(str(ws.database_path), ids[a], ids[b], opts)
            for a, b in pairs
            if pair_id(ids[a], ids[b]) not in done
        ]
        # group by first image so that workers reuse cached descriptors
        todo.sort(key=lambda t: (t.image_id1, t.image_id2))
        with ctx.progress(len(todo), "matches") as bar:
            for task, matches in ctx.executor.map_unordered(match_pair, todo):
                db.write_matches(task.image_id1, task.image_id2, matches)
                bar.update()
        stored = db.num_matches()
        counts = np.array([stored.get(pair_id(ids[a], ids[b]), 0) for a, b in pairs])
    return {
        "pairs": len(pairs),
        "matched": len(todo),
        "reused": len(pairs) - len(todo),
        "matches_median": int(np.median(counts)) if len(counts) else 0,
    }
