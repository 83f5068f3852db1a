"""Descriptor matching: mutual nearest neighbours with Lowe's ratio test (per pair: ``recon.stages.matches``).

Distances are COLMAP's: the angle (radians) between unit descriptors. Similarities are exact: the
uint8 descriptors are multiplied as float32 integers (every product and partial sum is an integer
below 2^24, so any BLAS kernel, thread count or FMA gives the same sums), then scaled by the inverse
norms elementwise; identical twins therefore tie and fail the ratio test, as in COLMAP, and results do
not depend on ``--workers``. ``brute`` computes the similarity matrix with one BLAS product per block
of rows; ``flann`` uses OpenCV's KD-trees, for images with very many features, and recomputes the
exact similarities of the neighbours it finds. Pairs of images with many features go coarse to fine: all of image 1
against the largest scales of image 2, F from those matches, then only the descriptors near each
other's epipolar lines (``coarse_to_fine_matches``); where no F is trusted, all against all.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from recon.config import MatchOptions

_BLOCK = 1024  # rows of the similarity matrix per product (2048: 25 % slower, out of cache)


@dataclass
class Descriptors:
    """Descriptors for exact similarities: ``values`` (N, 128) float32 holding the uint8 values, and
    ``scale`` (N,) float32, the inverse of each row's norm (0 for an all-zero row)."""

    values: np.ndarray
    scale: np.ndarray

    def __len__(self) -> int:
        return len(self.values)

    @property
    def nbytes(self) -> int:
        return self.values.nbytes + self.scale.nbytes

    def __getitem__(self, index) -> "Descriptors":
        return Descriptors(self.values[index], self.scale[index])

    def unit(self) -> np.ndarray:
        """Unit float32 rows (approximate: for FLANN's search only)."""
        return self.values * self.scale[:, None]


def unit_descriptors(desc: np.ndarray) -> Descriptors:
    """uint8 (N, 128) descriptors (values up to 255) prepared for ``similarities``."""
    values = np.ascontiguousarray(desc, np.float32)
    norm = np.sqrt(np.einsum("ij,ij->i", values.astype(np.float64), values.astype(np.float64)))
    scale = np.divide(1.0, norm, out=np.zeros_like(norm), where=norm > 0).astype(np.float32)
    return Descriptors(values, scale)


def similarities(d1: Descriptors, d2: Descriptors, d2t: np.ndarray | None = None) -> np.ndarray:
    """Cosine similarities (len(d1), len(d2)) float32, the same on every machine: the integer dot
    products are exact, then scaled by column and by row (``d2t``: ``d2.values.T``, contiguous)."""
    s = d1.values @ (d2.values.T if d2t is None else d2t)
    s *= d2.scale
    s *= d1.scale[:, None]
    return s


def _row_similarities(d1: Descriptors, rows: np.ndarray, d2: Descriptors, cols: np.ndarray) -> np.ndarray:
    """The similarity of each (rows[k], cols[k]) pair, exactly as ``similarities`` computes it."""
    dot = np.einsum("ij,ij->i", d1.values[rows], d2.values[cols])  # integers below 2^24: exact
    dot *= d2.scale[cols]
    dot *= d1.scale[rows]
    return dot


class BestMatches:
    """Row-wise best and second-best and column-wise best similarity of a matrix fed in blocks of rows.

    A row's best match is mutual when it is also the best of its column (compared by value: a column
    arg-max is several times slower than the matrix product itself)."""

    def __init__(self, n: int, m: int):
        self.best_j = np.zeros(n, np.int64)
        self.best_s = np.full(n, -1.0, np.float32)
        self.second_s = np.full(n, -1.0, np.float32)
        self.col_best_s = np.full(m, -np.inf, np.float32)

    def add(self, rows, s: np.ndarray, col_start: int = 0) -> None:
        """The similarities ``s`` (overwritten) of ``rows`` (a slice or indices) against the columns
        ``col_start : col_start + s.shape[1]``; rows added again with other columns are merged."""
        k = np.arange(len(s))
        j = s.argmax(axis=1)
        top = s[k, j]
        cols = self.col_best_s[col_start : col_start + s.shape[1]]
        np.maximum(cols, s.max(axis=0), out=cols)
        s[k, j] = -np.inf  # the second best is the best of the rest
        second = s.max(axis=1)
        best, runner_up = self.best_s[rows], self.second_s[rows]
        better = top > best
        self.second_s[rows] = np.where(better, np.maximum(best, second), np.maximum(runner_up, top))
        self.best_j[rows] = np.where(better, col_start + j, self.best_j[rows])
        self.best_s[rows] = np.maximum(top, best)

    def add_products(self, d1: Descriptors, d2: Descriptors, col_start: int = 0) -> None:
        """All rows ``d1`` against the columns ``d2``, placed at ``col_start``."""
        d2t = np.ascontiguousarray(d2.values.T)
        for start in range(0, len(d1), _BLOCK):
            rows = slice(start, start + _BLOCK)
            self.add(rows, similarities(d1[rows], d2, d2t), col_start)

    def matches(self, opts: MatchOptions) -> np.ndarray:
        mutual = self.best_s >= self.col_best_s[self.best_j]
        return match_filter(self.best_j, self.best_s, self.second_s, mutual, opts)


def match_brute(d1: Descriptors, d2: Descriptors, opts: MatchOptions) -> np.ndarray:
    """Matches (k, 2) of indices into d1, d2."""
    if len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), np.uint32)
    best = BestMatches(len(d1), len(d2))
    best.add_products(d1, d2)
    return best.matches(opts)


def match_flann(d1: Descriptors, d2: Descriptors, opts: MatchOptions) -> np.ndarray:
    """As ``match_brute`` over the two nearest neighbours found by KD-trees (approximate search), whose
    similarities are then computed exactly: a duplicate of the best neighbour ties with it."""
    if len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), np.uint32)
    u1, u2 = d1.unit(), d2.unit()
    matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 128})
    fwd = matcher.knnMatch(u1, u2, k=2)
    rows = np.arange(len(d1))
    first = np.array([f[0].trainIdx for f in fwd])
    second = np.array([f[1].trainIdx if len(f) > 1 else f[0].trainIdx for f in fwd])
    s_first = _row_similarities(d1, rows, d2, first)
    s_second = _row_similarities(d1, rows, d2, second)
    swap = s_second > s_first  # the search's order is approximate; the exact values decide
    best_j = np.where(swap, second, first)
    best_s, second_s = np.maximum(s_first, s_second), np.minimum(s_first, s_second)
    second_s[second == first] = -1.0
    col_best_i = np.full(len(d2), -1, np.int64)
    if opts.cross_check:
        for b in matcher.knnMatch(u2, u1, k=1):
            if b:
                col_best_i[b[0].queryIdx] = b[0].trainIdx
    back = col_best_i[best_j]
    # mutual: the column's nearest row is this row, or one with exactly the same similarity (a twin)
    mutual = (back == rows) | ((back >= 0) & (_row_similarities(d1, np.maximum(back, 0), d2, best_j) == best_s))
    return match_filter(best_j, best_s, second_s, mutual, opts)


def match_filter(best_j, best_s, second_s, mutual, opts: MatchOptions) -> np.ndarray:
    """Matches (row, best_j) passing the distance, ratio and (with cross_check) mutuality tests.

    ``mutual``: the row is (one of) its column's best. A column that is the mutual best of several rows
    has a tie (identical twins in image 1): ambiguous, so none of them is kept, as a ratio test the
    other way would decide."""
    angle1 = np.arccos(np.clip(best_s, -1, 1))
    angle2 = np.arccos(np.clip(second_s, -1, 1))
    keep = (angle1 <= opts.max_distance) & (angle1 < opts.ratio * angle2)
    if opts.cross_check:
        columns, counts = np.unique(best_j[mutual], return_counts=True)
        keep &= mutual & ~np.isin(best_j, columns[counts > 1])
    i = np.nonzero(keep)[0]
    return np.stack([i, best_j[i]], axis=1).astype(np.uint32)


def guided_matches(p1, p2, d1, d2, F, max_error: float, opts: MatchOptions,
                   reference: BestMatches | None = None, reference_cols: np.ndarray | None = None) -> np.ndarray:
    """Mutual ratio-test matches among the (unit) descriptor pairs within ``max_error`` px (Sampson) of F.

    Only descriptor pairs near each other's epipolar lines are compared: the points of image 2 are
    sorted along the pencil of epipolar lines (by angle about the epipole, or by offset when the
    lines are parallel), and each block of image-1 points, sorted the same way, is compared with the
    slice of image 2 that its lines' bands can reach; the Sampson test then picks the candidates. On
    coordinates divided by the largest one (F rescaled to match), in float32.

    ``reference``: each row's best and second-best similarity among the columns ``reference_cols`` of
    image 2, wherever they lie: the ratio test then also holds against those, not only against the
    candidates near the line. Alone, that test passes features common along a line: on fountain, 91 %
    of the verified inliers were within 1 px of the true epipolar lines (94 % with the reference, 95 %
    all against all) and the self-calibrated focal was 2.3 % off (0.03 % with it)."""
    s = max(float(np.abs(p1).max()), float(np.abs(p2).max()), 1.0)
    S = np.diag([s, s, 1.0])  # x = S u
    Fu = S @ F @ S
    Fu /= np.linalg.norm(Fu)
    u1 = np.c_[p1 / s, np.ones(len(p1))]
    u2 = np.c_[p2 / s, np.ones(len(p2))]
    lines2 = u1 @ Fu.T  # epipolar lines in image 2
    lines1 = u2 @ Fu
    e2 = (max_error / s) ** 2
    # Sampson: (u2ᵀ F u1)² < e² (|l2[:2]|² + |l1[:2]|²), i.e. a distance to the line in image 2 below
    # e √(1 + |l1[:2]|² / |l2[:2]|²): bounded per row with the largest |l1[:2]|
    norm2 = np.maximum(np.hypot(lines2[:, 0], lines2[:, 1]), 1e-300)
    tolerance = np.sqrt(e2 * (1 + (lines1[:, 0] ** 2 + lines1[:, 1] ** 2).max() / norm2**2))
    point_key, line_key, halfwidth = _pencil_keys(Fu, u2[:, :2], lines2, tolerance)
    cols = np.argsort(point_key)
    keys = point_key[cols]
    u2c = u2[cols].astype(np.float32)
    d2c = d2[cols]
    col_bound = (e2 * (lines1[cols, 0] ** 2 + lines1[cols, 1] ** 2)).astype(np.float32)
    row_bound = (e2 * (lines2[:, 0] ** 2 + lines2[:, 1] ** 2)).astype(np.float32)
    lines2 = lines2.astype(np.float32)

    best = BestMatches(len(d1), len(d2))  # columns in sorted order
    rows_sorted = np.argsort(line_key)
    lo_all = np.searchsorted(keys, line_key - halfwidth, "left")
    hi_all = np.searchsorted(keys, line_key + halfwidth, "right")
    for start in range(0, len(d1), 128):
        rows = rows_sorted[start : start + 128]
        lo, hi = int(lo_all[rows].min()), int(hi_all[rows].max())
        if hi <= lo:
            continue
        # the epipolar residual u2ᵀ l2 elementwise, not by a BLAS product: the same on every machine
        line = lines2[rows]
        num = line[:, :1] * u2c[None, lo:hi, 0]
        num += line[:, 1:2] * u2c[None, lo:hi, 1]
        num += line[:, 2:3]
        np.square(num, out=num)
        num -= col_bound[lo:hi]
        similarity = similarities(d1[rows], d2c[lo:hi])
        # pairs off the line drop below -1, where no candidate lies (arithmetic: 4× faster than a mask)
        similarity -= (num >= row_bound[rows, None]) * np.float32(4)
        best.add(rows, similarity, lo)
    best_j = cols[best.best_j]
    mutual = best.best_s >= best.col_best_s[best.best_j]
    second = best.second_s
    if reference is not None:  # the reference's second best where its best is this candidate
        same = reference_cols[reference.best_j] == best_j
        second = np.maximum(second, np.where(same, reference.second_s, reference.best_s))
    out = match_filter(best_j, best.best_s, second, mutual, opts)
    return out[best.best_s[out[:, 0]] > -1]  # not rows with no candidate near their epipolar line


def _half_turn(angle: np.ndarray) -> np.ndarray:
    """Angles (radians) taken modulo π into [-π/2, π/2]."""
    return np.angle(np.exp(2j * angle)) / 2


def _pencil_keys(Fu, points2, lines2, tolerance):
    """A key along the pencil of epipolar lines in image 2 for each point, and for each line its key and
    the half-width (in keys) of its band of ``tolerance`` (distance): the angle about the epipole,
    measured from the direction of the points' centroid, or the offset across parallel lines."""
    _, _, Vt = np.linalg.svd(Fu.T)
    epipole = Vt[-1]  # F^T e2 = 0: the epipole of image 2
    centre = points2.mean(axis=0)
    spread = float(np.abs(points2 - centre).max()) + 1e-12
    if abs(epipole[2]) * 1e6 * spread > np.hypot(*epipole[:2]):  # closer than a million spreads
        e = epipole[:2] / epipole[2]
        axis = np.arctan2(*(centre - e)[::-1])
        # directions modulo π: a line through the epipole holds the points on both sides of it
        point_key = _half_turn(np.arctan2(points2[:, 1] - e[1], points2[:, 0] - e[0]) - axis)
        line_key = _half_turn(np.arctan2(lines2[:, 0], -lines2[:, 1]) - axis)
        r_min = max(float(np.hypot(*(points2 - e).T).min()), 1e-12)
        halfwidth = np.arcsin(np.minimum(1.0, tolerance / r_min))
        # a band reaching past ±π/2 would wrap round: such rows are compared with every point
        halfwidth[(tolerance >= r_min) | (np.abs(line_key) + halfwidth > np.pi / 2)] = np.pi
        return point_key, line_key, halfwidth
    direction = epipole[:2] / np.hypot(*epipole[:2])
    normal = np.array([-direction[1], direction[0]])
    # a line (a, b, c) with (a, b) ∥ normal: its points x have normal · x = -c / (normal · (a, b))
    return points2 @ normal, -lines2[:, 2] / (lines2[:, :2] @ normal), tolerance


def epipole_inside(F: np.ndarray, size1, size2, margin: float) -> bool:
    """Whether an epipole of F lies within its image grown by ``margin`` × its size on each side.

    That is forward motion: epipolar lines fan out over the image, and repeated structure along
    them (façades, paving) gives matches that fit F and are wrong, so no guided matching there.
    """
    _, _, Vt = np.linalg.svd(F)
    _, _, Vt2 = np.linalg.svd(F.T)
    for e, (w, h) in ((Vt[-1], size1), (Vt2[-1], size2)):
        if abs(e[2]) < 1e-12:
            continue
        x, y = e[:2] / e[2]
        if -margin * w <= x <= (1 + margin) * w and -margin * h <= y <= (1 + margin) * h:
            return True
    return False


def match_descriptors(d1: Descriptors, d2: Descriptors, opts: MatchOptions) -> np.ndarray:
    """Matches (k, 2), all against all (brute force or FLANN)."""
    use_flann = opts.matcher == "flann" or (
        opts.matcher == "auto" and min(len(d1), len(d2)) > opts.flann_min_features
    )
    return match_flann(d1, d2, opts) if use_flann else match_brute(d1, d2, opts)


def largest_scales(keypoints: np.ndarray, count: int) -> np.ndarray:
    """Indices (ascending) of the ``count`` keypoints (COLMAP layout) of largest scale."""
    scale = np.hypot(keypoints[:, 2], keypoints[:, 4])
    return np.sort(np.argsort(-scale, kind="stable")[:count])


def largest_scale_reference(kps2, d1, d2, count: int) -> tuple[BestMatches, np.ndarray]:
    """Every feature of image 1 against the ``count`` largest-scale ones of image 2: the best matches
    over image 2's features in the returned order (those first), only their columns filled."""
    sub2 = largest_scales(kps2, count)
    order = np.r_[sub2, np.setdiff1d(np.arange(len(d2)), sub2)]
    best = BestMatches(len(d1), len(d2))
    best.add_products(d1, d2[sub2])
    return best, order


def coarse_to_fine_matches(kps1, kps2, d1, d2, sizes, opts: MatchOptions) -> np.ndarray:
    """Matches along the epipolar lines of a fundamental matrix found in a first pass, else all against all.

    The first pass compares every feature of image 1 with the ``coarse_features`` largest-scale ones of
    image 2. Its matches give F (USAC); its best and second-best similarities also stand in the ratio
    test of the guided pass. Without a trustworthy F (too few inliers, or an epipole within the image:
    forward motion, where repeated structure along the lines would be matched) the comparison goes on
    with the other features of image 2, all against all."""
    best, order = largest_scale_reference(kps2, d1, d2, opts.coarse_features)
    coarse = best.matches(opts)
    if len(coarse) >= opts.coarse_min_inliers:
        p1, p2 = kps1[:, :2].astype(np.float64), kps2[:, :2].astype(np.float64)
        F, mask = cv2.findFundamentalMat(p1[coarse[:, 0]], p2[order[coarse[:, 1]]], cv2.USAC_MAGSAC,
                                         opts.guided_max_error, 0.9999, 10000)
        if (F is not None and F.shape == (3, 3) and mask.sum() >= opts.coarse_min_inliers
                and not epipole_inside(F, *sizes, opts.guided_epipole_margin)):
            return guided_matches(p1, p2, d1, d2, F, opts.guided_max_error, opts, best, order)
    done = min(opts.coarse_features, len(d2))
    best.add_products(d1, d2[order[done:]], done)
    found = best.matches(opts)
    found[:, 1] = order[found[:, 1]]
    return found
