"""SIFT extraction (OpenCV) with RootSIFT (the features stage runs it per image: ``recon.stages.features``).

Keypoints are stored in COLMAP's layout, in full-size image pixels with pixel centres at +0.5:
``x, y, a11, a12, a21, a22`` with ``[[a11, a12], [a21, a22]] = scale * [[cos θ, -sin θ], [sin θ, cos θ]]``,
scale = OpenCV's ``size / 2`` and θ OpenCV's angle in radians. Descriptors are L2-unit vectors
(RootSIFT: L1-normalise, square root) quantised as COLMAP does: ``min(255, round(512 · d))``.
"""

from __future__ import annotations

import cv2
import numpy as np

from recon.config import FeatureOptions

# Below this many pixels one detect-and-compute pass is faster than detecting, capping and computing
# descriptors in a second pass, which builds the pyramid again (temple, 0.3 MP: 0.11 against 0.135 s);
# above it the descriptors of every candidate cost more (sceaux, 6 MP, 44 000 candidates for 8192).
ONE_PASS_MAX_PIXELS = 2_000_000


def sift_features(gray: np.ndarray, opts: FeatureOptions) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints (N, 6) float32 in COLMAP layout, in ``gray``'s pixels, and uint8 descriptors (N, 128).
    ``gray`` is the full-size image; it is processed at ``max_image_size``."""
    h, w = gray.shape[:2]
    scale = min(1.0, opts.max_image_size / max(h, w))
    work = cv2.resize(gray, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA) if scale < 1 else gray
    # OpenCV compares DoG values on [0, 1] images with 0.5 * contrastThreshold / nOctaveLayers
    sift = cv2.SIFT_create(
        nfeatures=0,
        nOctaveLayers=3,
        contrastThreshold=opts.peak_threshold * 2 * 3,
        edgeThreshold=opts.edge_threshold,
    )
    cap = opts.max_num_features
    if opts.upright:
        # detect, set the orientations to zero (one keypoint per location), cap, then the descriptors
        unique = {}
        for kp in sift.detect(work, None):
            kp.angle = 0.0
            unique.setdefault((round(kp.pt[0], 2), round(kp.pt[1], 2), round(kp.size, 2)), kp)
        keypoints = _largest(list(unique.values()), cap)
        keypoints, desc = sift.compute(work, keypoints) if keypoints else ((), None)
    elif work.size > ONE_PASS_MAX_PIXELS:
        keypoints, desc, work = _large_image_features(sift, work, cap)
    else:  # small images: one pass (the pyramid built once), then the cap
        keypoints, desc = sift.detectAndCompute(work, None)
        order = _largest_order(keypoints, cap)
        if len(order) < len(keypoints):
            keypoints, desc = [keypoints[i] for i in order], desc[order]
    if desc is None or not keypoints:
        return np.zeros((0, 6), np.float32), np.zeros((0, 128), np.uint8)
    pts = cv2.KeyPoint_convert(keypoints).astype(np.float64)
    sx, sy = w / work.shape[1], h / work.shape[0]
    x = (pts[:, 0] + 0.5) * sx
    y = (pts[:, 1] + 0.5) * sy
    s = np.array([kp.size for kp in keypoints], np.float64) / 2.0 * (sx + sy) / 2.0
    theta = np.radians([kp.angle for kp in keypoints])
    c, si = np.cos(theta), np.sin(theta)
    kps = np.stack([x, y, s * c, -s * si, s * si, s * c], axis=1).astype(np.float32)
    return kps, quantise_descriptors(desc, opts.root_sift)


def _large_image_features(sift, work: np.ndarray, cap: int):
    """(keypoints, descriptors, the image they are in) of a large image, in two passes: detect, cap,
    then descriptors for the kept keypoints only.

    OpenCV's SIFT starts with the image doubled, and the cap keeps the largest scales: when the image
    at half size already has ``cap`` locations, its full size's doubled octave would all be capped away
    (on sceaux none of 35 000 are kept), so the half-size image gives the same scales at a quarter of
    the cost. Its smallest octave stands for the full size's first: the same scales, from the image
    area-averaged and doubled again rather than as taken."""
    half = cv2.resize(work, (work.shape[1] // 2, work.shape[0] // 2), interpolation=cv2.INTER_AREA)
    keypoints = sift.detect(half, None)
    if _locations(keypoints)[1] >= cap:
        work = half
    else:
        keypoints = sift.detect(work, None)
    keypoints = _largest(keypoints, cap)
    keypoints, desc = sift.compute(work, keypoints) if keypoints else ((), None)
    return keypoints, desc, work


def _locations(keypoints) -> tuple[np.ndarray, int]:
    """Each keypoint's location index (OpenCV gives one keypoint per orientation, at the same position
    and size), and the number of locations."""
    if not keypoints:
        return np.zeros(0, np.int64), 0
    loc = np.array([(kp.pt[0], kp.pt[1], kp.size) for kp in keypoints], np.float32)
    _, inverse = np.unique(loc, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    return inverse, int(inverse.max()) + 1


def _largest_order(keypoints, cap: int) -> np.ndarray:
    """Indices (ascending) of the keypoints at the ``cap`` locations of largest scale (ties: strongest
    response), with all their orientations: as COLMAP, the cap counts detections, not orientations,
    and keeps the large scales, which repeat across viewpoint and scale changes (sceaux: 27 454 verified
    inliers keeping the strongest responses, 59 938 keeping the largest)."""
    if len(keypoints) <= cap:  # no more locations than keypoints: nothing to cap
        return np.arange(len(keypoints))
    order = np.lexsort(([-kp.response for kp in keypoints], [-kp.size for kp in keypoints]))
    location, count = _locations(keypoints)
    if count <= cap:
        return np.arange(len(keypoints))
    first = np.full(count, len(order))
    np.minimum.at(first, location[order], np.arange(len(order)))
    rank = np.argsort(np.argsort(first))  # locations by their first keypoint in ``order``
    return np.flatnonzero(rank[location] < cap)


def _largest(keypoints, cap: int) -> list:
    return [keypoints[i] for i in _largest_order(keypoints, cap)]


def quantise_descriptors(desc: np.ndarray, root_sift: bool) -> np.ndarray:
    d = desc.astype(np.float32)
    if root_sift:
        d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
        d = np.sqrt(d)
    else:
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return np.minimum(255, np.round(512.0 * d)).astype(np.uint8)
