"""Depth maps from rectified reference/source pairs with OpenCV's SGBM, merged over pairs by median.

Each source is rectified with the reference (``cv2.stereoRectify`` on the undistorted PINHOLE views,
with X_src = R_rel X_ref + t_rel); the pair is turned so that the reference is the left image of a
horizontal pair (flipped when the source is on its left, transposed when the baseline is vertical);
SGBM gives the reference's disparity with its left–right check (``disp12MaxDiff``), uniqueness test
and speckle filter; every reference pixel then reads its disparity at its rectified position and gets
the depth Z = f·B / d, taken back to the reference camera (the rectification is a rotation). A pixel's
depth is the median over the pairs that see it; its confidence is the fraction of those pairs within
1 % of that median. K follows COLMAP's pixel convention (centres at +0.5). A pair whose disparity range exceeds
``max_disparities`` (a wide baseline, as on a ring of views 20° apart) is skipped; a view with no
usable pair gets None, and the dense stage falls back to the plane sweep for it.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from recon.camera import integer_centred
from recon.stereo.disparity import sgbm_matcher


@dataclass
class SgbmOptions:
    block_size: int = 5         # SGBM matching window (px, odd)
    max_disparities: int = 384  # disparity search range cap (px): wider pairs are skipped
    uniqueness: int = 10        # SGBM uniquenessRatio (%)
    speckle_window: int = 100   # speckle filter: region size (px) ...
    speckle_range: int = 2      # ... and disparity variation (px)
    lr_max_diff: int = 1        # left–right check (px)
    agreement: float = 0.01     # relative depth difference counted as agreeing with the median


def _rectify(K_ref, K_src, R_rel, t_rel, size):
    """stereoRectify of (reference, source): (R1, R2, P1, P2) with zero disparity at infinity.
    (alpha = −1: OpenCV's own scaling; larger alphas give negative focal lengths on rotated pairs.)"""
    R1, R2, P1, P2, *_ = cv2.stereoRectify(K_ref, None, K_src, None, size, R_rel, t_rel.reshape(3, 1),
                                           flags=cv2.CALIB_ZERO_DISPARITY, alpha=-1)
    return R1, R2, P1, P2


def pair_depth(ref: np.ndarray, K_ref: np.ndarray, src: np.ndarray, K_src: np.ndarray, R_rel: np.ndarray,
               t_rel: np.ndarray, depth_range: tuple[float, float], options: SgbmOptions) -> np.ndarray | None:
    """Depth (H×W float32, inf where unknown) of the reference from one rectified pair (uint8 grey),
    or None when the pair needs more than ``max_disparities`` (too wide a baseline for SGBM)."""
    h, w = ref.shape
    Kr, Ks = integer_centred(K_ref), integer_centred(K_src)
    size = (w, h)
    R1, R2, P1, P2 = _rectify(Kr, Ks, np.asarray(R_rel, float), np.asarray(t_rel, float), size)
    vertical = abs(P2[1, 3]) > abs(P2[0, 3])
    shift = P2[1, 3] if vertical else P2[0, 3]  # f·B in rectified pixels, signed
    fb = abs(shift)
    near, far = depth_range
    d_min = max(0, int(np.floor(fb / far * 0.9)))
    d_max = int(np.ceil(fb / near * 1.1))
    if fb <= 0 or d_max - d_min > options.max_disparities:
        return None
    n_disp = int(max(16, np.ceil((d_max - d_min) / 16) * 16))
    if d_min + n_disp >= (h if vertical else w):  # a search wider than the image: OpenCV fails to allocate
        return None
    flip = shift > 0  # the source is left of (above) the reference: mirror so that the reference is left
    maps = [cv2.initUndistortRectifyMap(K, None, R, P[:, :3], size, cv2.CV_32FC1)
            for K, R, P in ((Kr, R1, P1), (Ks, R2, P2))]
    left, right = (cv2.remap(img, mx, my, cv2.INTER_LINEAR) for img, (mx, my) in zip((ref, src), maps))

    def turn(img):
        img = img.T if vertical else img
        return img[:, ::-1] if flip else img

    left, right = np.ascontiguousarray(turn(left)), np.ascontiguousarray(turn(right))
    matcher = sgbm_matcher(d_min, n_disp, options.block_size, lr_max_diff=options.lr_max_diff,
                           uniqueness=options.uniqueness, speckle_window=options.speckle_window,
                           speckle_range=options.speckle_range)
    disparity = matcher.compute(left, right).astype(np.float32) / 16.0
    disparity[disparity < max(d_min, 0.5)] = np.nan
    # back to the rectified reference's orientation
    if flip:
        disparity = disparity[:, ::-1]
    if vertical:
        disparity = disparity.T
    # each reference pixel's position in the rectified reference: q ~ P1[:, :3] R1 K_ref⁻¹ p
    H = P1[:, :3] @ R1 @ np.linalg.inv(Kr)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    p = np.stack([u, v, np.ones_like(u)], -1) @ H.T
    q = p[..., :2] / p[..., 2:]
    d = cv2.remap(np.nan_to_num(disparity, nan=-1), q[..., 0].astype(np.float32), q[..., 1].astype(np.float32),
                  cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
    valid = d > 0
    # the rectified point, rotated back to the reference camera
    z_rect = np.where(valid, fb / np.where(valid, d, 1), np.nan)
    rays = np.stack([(q[..., 0] - P1[0, 2]) / P1[0, 0], (q[..., 1] - P1[1, 2]) / P1[1, 1], np.ones_like(u)], -1)
    X = (rays * z_rect[..., None]) @ R1  # R1ᵀ applied to row vectors
    depth = X[..., 2]
    ok = valid & (depth > near * 0.9) & (depth < far * 1.1)
    return np.where(ok, depth, np.inf).astype(np.float32)


def sgbm_depth(ref: np.ndarray, K_ref: np.ndarray, sources, depth_range: tuple[float, float],
               options: SgbmOptions) -> tuple[np.ndarray, np.ndarray] | None:
    """(depth H×W float32, inf where unknown; agreement confidence in [0, 1]) merged over ``sources``
    — (grey image, K_src, R_rel, t_rel) as in ``recon.mvs.planesweep.plane_sweep`` — or None when no
    source is close enough for SGBM."""
    ref8 = np.clip(ref, 0, 255).astype(np.uint8)
    depths = [pair_depth(ref8, K_ref, np.clip(img, 0, 255).astype(np.uint8), K_src, R_rel, t_rel,
                         depth_range, options) for img, K_src, R_rel, t_rel in sources]
    depths = [d for d in depths if d is not None]
    if not depths:
        return None
    stack = np.stack(depths)
    finite = np.isfinite(stack)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # pixels no pair sees: an all-NaN median
        median = np.nanmedian(np.where(finite, stack, np.nan), axis=0)
        agree = (np.abs(stack - median) <= options.agreement * median) & finite
        confidence = agree.sum(0) / np.maximum(finite.sum(0), 1)
    depth = np.where(np.isfinite(median), median, np.inf).astype(np.float32)
    return depth, np.where(np.isfinite(median), confidence, 0).astype(np.float32)
