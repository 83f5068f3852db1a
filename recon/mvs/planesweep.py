"""Multi-view plane sweep with NCC, semi-global smoothing of the cost volume, sub-pixel depth.

For a reference view and its sources, fronto-parallel planes are swept at depths uniform in inverse
depth across the view's depth range, and each slanted family (planes parallel to a scene plane seen at
a grazing angle, e.g. the ground) likewise over its range of nᵀX; a pixel keeps the family that
matches best. Each source is warped onto the reference by the plane's homography (OpenCV), compared
by normalised cross-correlation over a window computed with box filters (cost independent of the
window size), and the best ``best_k`` sources are averaged per pixel (robust to occlusion in the
others; where only one source sees the pixel, that one). The cost volume is smoothed by semi-global
aggregation (``recon.stereo.sgm``) and the depth taken at the minimum with parabola refinement; pixels
without texture, with a weak best NCC or an ambiguous minimum get no depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from recon.camera import integer_centred
from recon.stereo.sgm import aggregate, winner_take_all

COST_LEVELS = 63  # quantised cost: (1 − NCC) / 2 × COST_LEVELS


@dataclass
class PlaneSweepOptions:
    pixels_per_depth: float = 1.0  # plane spacing: at most this displacement (px) in any source ...
    max_depths: int = 192          # ... with at most this many planes
    window: int = 7            # NCC window (px, odd)
    best_k: int = 2            # best sources averaged per pixel and plane (1 or 2)
    p1: int = 2                # SGM penalties in quantised cost units
    p2: int = 24
    min_ncc: float = 0.4       # of the chosen depth, averaged over the best_k sources
    uniqueness: float = 0.02
    min_texture: float = 1.5   # grey-level std over the window
    single_source_penalty: float = 0.05  # cost (½(1 − NCC)) added where one source only sees a pixel


def plane_homography(K_ref, K_src, R_rel, t_rel, depth: float, normal=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Reference pixel → source pixel for the plane nᵀX = depth of the reference camera (n = (0, 0, 1):
    z = depth), where X_src = R_rel X_ref + t_rel: H = K_src (R_rel + t_rel nᵀ / depth) K_ref⁻¹."""
    n = np.asarray(normal, np.float64)
    return K_src @ (R_rel + np.outer(t_rel, n) / depth) @ np.linalg.inv(K_ref)


def num_planes(K_ref, w: int, h: int, sources, depth_range, options: PlaneSweepOptions,
               normal=(0.0, 0.0, 1.0)) -> int:
    """Planes (nᵀX from ``depth_range[0]`` to ``[1]``) needed so that consecutive planes move a
    reference pixel by at most ``pixels_per_depth`` in every source (checked at the corners and the
    centre, where the planes are in front of the camera)."""
    near, far = depth_range
    pix = np.array([[0.5, 0.5, 1], [w - 0.5, 0.5, 1], [0.5, h - 0.5, 1], [w - 0.5, h - 0.5, 1], [w / 2, h / 2, 1],
                    [w / 2, 0.5, 1], [w / 2, h - 0.5, 1], [0.5, h / 2, 1], [w - 0.5, h / 2, 1]])
    rays = (np.linalg.inv(K_ref) @ pix.T).T
    facing = rays @ np.asarray(normal, np.float64)
    rays = rays[facing > 0.05] / facing[facing > 0.05, None]  # nᵀr = 1: depth along the ray = c
    largest = 0.0
    for _, K_src, R_rel, t_rel in sources:
        ends = []
        for c in (near, far):
            X = (rays * c) @ R_rel.T + t_rel
            q = X @ np.asarray(K_src).T
            ends.append(q[:, :2] / q[:, 2:3])
        if len(rays):
            largest = max(largest, float(np.linalg.norm(ends[0] - ends[1], axis=1).max()))
    return int(np.clip(np.ceil(largest / options.pixels_per_depth) + 1, 16, options.max_depths))


def _box(img: np.ndarray, window: int) -> np.ndarray:
    return cv2.boxFilter(img, -1, (window, window), borderType=cv2.BORDER_REFLECT)


def plane_sweep(ref: np.ndarray, K_ref: np.ndarray, sources: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                depth_range: tuple[float, float], options: PlaneSweepOptions,
                slanted: list[tuple[np.ndarray, tuple[float, float]]] = ()) -> tuple[np.ndarray, np.ndarray]:
    """(depth H×W float32 with inf where unknown, NCC of the chosen depth H×W float32).

    ``ref``: grey float32 image; ``sources``: (grey float32 image, K_src, R_rel, t_rel) with
    X_src = R_rel X_ref + t_rel; K in COLMAP's pixel convention. ``slanted``: further plane families
    (unit normal n in the reference frame, range of nᵀX), each swept like the fronto-parallel one; a
    pixel takes the family whose chosen plane matches best (NCC). A surface seen at a grazing angle
    (the ground near the cameras) only correlates with windows warped by its own orientation.
    """
    h, w = ref.shape
    if options.best_k not in (1, 2):
        raise ValueError("best_k must be 1 or 2")
    ref = np.asarray(ref, np.float32)
    win = options.window
    mean_r = _box(ref, win)
    std_r = np.sqrt(np.maximum(_box(ref * ref, win) - mean_r * mean_r, 0))
    Kr = integer_centred(K_ref)
    rows, cols = np.mgrid[0:h, 0:w]
    rays = np.stack([cols, rows, np.ones_like(cols)], -1).astype(np.float64) @ np.linalg.inv(Kr).T
    depth = np.full((h, w), np.inf, np.float32)
    ncc = np.zeros((h, w), np.float32)
    for normal, c_range in [((0.0, 0.0, 1.0), depth_range), *slanted]:
        n = np.asarray(normal, np.float64)
        index, family_ncc, valid, inv = _sweep_family(ref, mean_r, std_r, Kr, K_ref, sources, n, c_range, options)
        facing = rays @ n
        valid &= facing > 0.05
        inverse = inv[0] + np.where(valid, index, 0) * (inv[1] - inv[0] if len(inv) > 1 else 0.0)
        z = np.where(valid & (inverse > 0), 1.0 / np.where(inverse * facing > 0, inverse * facing, 1), np.inf)
        better = valid & np.isfinite(z) & (family_ncc > ncc)
        depth[better], ncc[better] = z[better], family_ncc[better]
    return depth, ncc


def _sweep_family(ref, mean_r, std_r, Kr, K_ref, sources, normal, c_range, options):
    """One plane family's (WTA index, NCC at it, validity, swept 1/c values)."""
    h, w = ref.shape
    win, k = options.window, min(options.best_k, len(sources))
    near, far = c_range
    n = num_planes(K_ref, w, h, sources, c_range, options, normal)
    inv = np.linspace(1.0 / near, 1.0 / far, n)
    planes = np.empty((n, h, w), np.uint8)  # plane-major while filled (one contiguous write per plane)
    ones = [np.ones(img.shape, np.uint8) for img, *_ in sources]
    half_over_r = np.float32(0.5) / (std_r + np.float32(1e-3))
    for d, inverse_c in enumerate(inv):
        best = second = None
        seen = np.zeros((h, w), np.uint8)  # sources that see the pixel on this plane
        for s, (img, K_src, R_rel, t_rel) in enumerate(sources):
            H = plane_homography(Kr, integer_centred(K_src), R_rel, t_rel, 1.0 / inverse_c, normal)
            flags = cv2.WARP_INVERSE_MAP
            warped = cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_LINEAR | flags)
            # where the source sees the pixel (a warped mask: box filters would spread NaN borders)
            inside = cv2.warpPerspective(ones[s], H, (w, h), flags=cv2.INTER_NEAREST | flags)
            mean_s = _box(warped, win)
            cov = _box(warped * ref, win)
            cov -= mean_s * mean_r
            std_s = _box(warped * warped, win)
            std_s -= mean_s * mean_s
            np.maximum(std_s, 0, out=std_s)
            np.sqrt(std_s, out=std_s)
            std_s += np.float32(1e-3)
            # cost = ½ (1 − NCC), NCC clipped to [−1, 1]
            cost = cov
            cost *= half_over_r
            cost /= std_s
            np.clip(cost, -0.5, 0.5, out=cost)
            np.subtract(np.float32(0.5), cost, out=cost)
            np.maximum(cost, np.float32(1) - inside, out=cost)  # 1 where the source does not see the pixel
            seen += inside
            if k == 1 or len(sources) == 1:
                best = cost if best is None else np.minimum(best, cost)
            elif best is None:
                best, second = cost, np.full_like(cost, 1.0)
            else:  # running smallest two
                np.minimum(second, np.maximum(best, cost), out=second)
                np.minimum(best, cost, out=best)
        # the best two where two sources see the pixel, else the one that does (the scene's edges), its
        # cost raised by ``single_source_penalty`` (one comparison is weaker evidence than two)
        aggregated = best if second is None else np.where(
            seen >= 2, (best + second) * np.float32(0.5), np.minimum(best + np.float32(options.single_source_penalty), 1))
        aggregated *= np.float32(COST_LEVELS)
        planes[d] = np.rint(aggregated, out=aggregated)
    volume = np.ascontiguousarray(planes.transpose(1, 2, 0))  # (h, w, n) for the aggregation
    del planes
    guide = np.clip(ref, 0, 255).astype(np.uint8)
    smoothed = aggregate(volume, guide, options.p1, options.p2, paths=((0, 1), (0, -1), (1, 0), (-1, 0)))
    index = winner_take_all(smoothed, options.uniqueness)
    valid = np.isfinite(index) & (std_r > options.min_texture)
    i0 = np.clip(np.nan_to_num(np.round(index), posinf=0).astype(int), 0, n - 1)
    raw = np.take_along_axis(volume, i0[:, :, None], 2)[:, :, 0].astype(np.float32) / COST_LEVELS
    ncc = 1 - 2 * raw
    valid &= ncc >= options.min_ncc
    return np.where(valid, index, 0), np.where(valid, ncc, 0).astype(np.float32), valid, inv
