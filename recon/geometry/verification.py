"""Two-view geometric verification with OpenCV USAC, classified like COLMAP.

For each matched pair: F and H (pixels), and E (normalised coordinates) when both cameras have a trusted
focal length. Configuration (``TwoViewConfig``, COLMAP's values): CALIBRATED when E explains nearly as many
matches as F, else UNCALIBRATED; PLANAR / PANORAMIC (calibrated) or PLANAR_OR_PANORAMIC (uncalibrated)
when H explains most of them; DEGENERATE when too few inliers. Only the inliers of the chosen model are
kept, with F, E, H and the relative pose ``cam2_from_cam1`` (unit translation) where E was found.
E starts from ``K2ᵀ F K1`` on F's inliers unless H holds most of them (then USAC's five-point solver),
and is refined on the inliers.
"""

from __future__ import annotations

import cv2
import numpy as np

from recon.config import GeometryOptions
from recon.geometry import rotmat_to_quat
from recon.geometry.two_view import (
    essential_from_pose,
    refine_relative_pose,
    sampson_errors,
)
from recon.io.database import TwoViewConfig, TwoViewGeometry


def _usac(method: str) -> int:
    return {"magsac": cv2.USAC_MAGSAC, "lo-ransac": cv2.USAC_DEFAULT, "ransac": cv2.RANSAC}[method]


def max_iterations(n: int, sample_size: int, opts: GeometryOptions) -> int:
    """RANSAC iterations for ``n`` matches: ``opts.max_iters``, or fewer when even the fewest inliers a pair
    is accepted with (``min_num_inliers``, ``min_inlier_ratio``) are a large share of the matches.

    A model with m inliers among n is drawn (all ``sample_size`` from the inliers) with probability
    p = C(m, s) / C(n, s) per iteration; log(1 - confidence) / log(1 - p) iterations find it with the
    set confidence. A pair with a model of fewer inliers is rejected anyway. Without the bound, pairs
    with 15–40 chance matches (79 of temple's 120) run all 10 000 iterations: 75 % of the verification."""
    m = max(opts.min_num_inliers, int(np.ceil(opts.min_inlier_ratio * n)))
    if m >= n:
        return 1
    p = np.prod([(m - k) / (n - k) for k in range(sample_size)])  # < 1: m < n
    if p <= 0:  # fewer acceptable inliers than a sample
        return opts.max_iters
    needed = np.log(1 - opts.confidence) / np.log1p(-p)
    return int(min(opts.max_iters, max(1, np.ceil(needed))))


def estimate_fundamental(p1, p2, opts: GeometryOptions):
    """F (x2ᵀ F x1 = 0, pixels) and the inlier mask; (None, empty) when it fails."""
    if len(p1) < 8:
        return None, np.zeros(len(p1), bool)
    F, mask = cv2.findFundamentalMat(p1, p2, _usac(opts.method), opts.max_error, opts.confidence,
                                     max_iterations(len(p1), 7, opts))
    if F is None or F.shape != (3, 3):
        return None, np.zeros(len(p1), bool)
    return F, mask.ravel().astype(bool)


def estimate_homography(p1, p2, opts: GeometryOptions):
    if len(p1) < 4:
        return None, np.zeros(len(p1), bool)
    H, mask = cv2.findHomography(p1, p2, _usac(opts.method), opts.max_error,
                                 maxIters=max_iterations(len(p1), 4, opts), confidence=opts.confidence)
    if H is None:
        return None, np.zeros(len(p1), bool)
    return H, mask.ravel().astype(bool)


def estimate_essential(n1, n2, focal: float, opts: GeometryOptions, start=None):
    """E, inlier mask, and cam2_from_cam1 (R, unit t) from normalised image coordinates.

    A first E and inliers, from USAC or ``start`` (an essential matrix and the matches to refine it
    on: those of a fundamental matrix, without a dominant plane); the pose is then refined on those
    inliers (robust Sampson error) and the inliers re-selected with the refined E.
    """
    if len(n1) < 5:
        return None, np.zeros(len(n1), bool), None, None
    threshold = opts.max_error / focal
    if start is not None:
        E, mask = start
    else:
        E, mask = cv2.findEssentialMat(n1, n2, np.eye(3), _usac(opts.method), opts.confidence, threshold,
                                       maxIters=max_iterations(len(n1), 5, opts))
        if E is None or E.shape != (3, 3):
            return None, np.zeros(len(n1), bool), None, None
        mask = mask.ravel().astype(bool)
    inliers = np.flatnonzero(mask)
    # the pose from an even sample of the inliers: 100 for the cheirality vote, 500 to refine it on
    vote, fit = (inliers[:: max(1, len(inliers) // k)] for k in (100, 500))
    _, R, t, _ = cv2.recoverPose(E, n1[vote], n2[vote], np.eye(3))
    R, t = refine_relative_pose(n1[fit], n2[fit], R, t.ravel(), scale=1.0 / focal)
    E = essential_from_pose(R, t)
    mask = np.abs(sampson_errors(E, n1, n2)) < threshold
    return E, mask, R, t


def fundamental_and_homography(x1, x2, opts: GeometryOptions):
    """(F, F's inlier mask, H, H's inlier mask) of matched pixel coordinates."""
    return (*estimate_fundamental(x1, x2, opts), *estimate_homography(x1, x2, opts))


def normalise(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    return (points - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])


def verify_matches(p1, p2, matches, K1, K2, opts: GeometryOptions, fh=None) -> TwoViewGeometry:
    """Two-view geometry of matched points ``p1[matches[:, 0]]`` ↔ ``p2[matches[:, 1]]`` (pixels).

    ``K1``/``K2`` are given when the focal lengths are trusted (then E is estimated). ``fh``: F, its
    inlier mask, H and its mask already estimated from these matches (by the self-calibration pass).
    """
    n = len(matches)
    empty = TwoViewGeometry(TwoViewConfig.DEGENERATE, np.zeros((0, 2), np.uint32))
    if n < opts.min_num_inliers:
        return empty
    x1 = p1[matches[:, 0]].astype(np.float64)
    x2 = p2[matches[:, 1]].astype(np.float64)
    F, f_mask, H, h_mask = fh if fh is not None else fundamental_and_homography(x1, x2, opts)
    n_f, n_h = int(f_mask.sum()), int(h_mask.sum())
    E = R = t = None
    n_e, e_mask = 0, np.zeros(n, bool)
    if K1 is not None and K2 is not None:
        n1, n2 = normalise(x1, K1), normalise(x2, K2)
        focal = (K1[0, 0] + K1[1, 1] + K2[0, 0] + K2[1, 1]) / 4
        # F determines E unless a plane holds most matches (then the five-point solver is needed)
        start = None
        if F is not None and n_f >= max(opts.min_num_inliers, 8) and n_h < opts.max_h_inlier_ratio * n_f:
            start = K2.T @ F @ K1, f_mask
        E, e_mask, R, t = estimate_essential(n1, n2, focal, opts, start)
        n_e = int(e_mask.sum())
    min_inliers = max(opts.min_num_inliers, opts.min_inlier_ratio * n)
    if E is not None and n_e >= min_inliers and n_e >= opts.min_e_f_inlier_ratio * n_f:
        config, mask, n_best = TwoViewConfig.CALIBRATED, e_mask, n_e
    elif F is not None and n_f >= min_inliers:
        config, mask, n_best = TwoViewConfig.UNCALIBRATED, f_mask, n_f
        R = t = None
    else:
        return empty
    if H is not None and n_h > opts.max_h_inlier_ratio * n_best:
        if config == TwoViewConfig.CALIBRATED:
            # K2⁻¹ H K1 = R + t nᵀ / d: a rotation (equal singular values) when the baseline is nil
            s = np.linalg.svd(np.linalg.inv(K2) @ H @ K1, compute_uv=False)
            pure_rotation = s[0] / s[2] - 1 < 2 * np.radians(opts.panoramic_max_angle_deg)
            config = TwoViewConfig.PANORAMIC if pure_rotation else TwoViewConfig.PLANAR
        else:
            config = TwoViewConfig.PLANAR_OR_PANORAMIC
        if config != TwoViewConfig.CALIBRATED and n_h >= n_best:
            mask = h_mask
    geom = TwoViewGeometry(config, matches[mask].astype(np.uint32), F, E, H)
    if R is not None:
        geom.qvec, geom.tvec = rotmat_to_quat(R), np.asarray(t, float)
    return geom
