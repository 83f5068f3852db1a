"""Multi-view plane sweep with NCC, semi-global smoothing of the cost volume, sub-pixel depth.

For a reference view and its sources, fronto-parallel planes are swept at depths uniform in inverse
depth across the view's depth range, and each slanted family (planes parallel to a scene plane seen at
a grazing angle, e.g. the ground) likewise over its range of nᵀX; a pixel keeps the family that
matches best. Each source is warped onto the reference by the plane's homography (OpenCV, a band of
rows at a time), compared by normalised cross-correlation over a window whose sums one compiled pass
keeps as running sums (cost independent of the window size), and the best ``best_k`` sources are
averaged per pixel (robust to occlusion in the others; where only one source sees the pixel, that
one). The cost volume is smoothed by semi-global
aggregation (``recon.stereo.sgm``) and the depth taken at the minimum with parabola refinement; pixels
without texture, with a weak best NCC or an ambiguous minimum get no depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from recon.camera import integer_centred
from recon.stereo.sgm import aggregate, winner_take_all

COST_LEVELS = 63  # quantised cost: (1 − NCC) / 2 × COST_LEVELS
OUTSIDE = -1e7  # warp border value: any bilinear tap outside the source makes a sample negative
BAND_ROWS = 64  # reference rows swept at a time: one band's arrays stay in the core's cache
SGM_BAND_VOXELS = 48 << 20  # semi-global sums held at once (uint16: 96 MiB), a band of rows at a time ...
SGM_OVERLAP = 64  # ... aggregated with this many more rows on each side, where its vertical paths enter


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


@njit(cache=True)
def _reflect(i, n):
    """Index i folded into [0, n) as OpenCV's BORDER_REFLECT (fedcba|abcdef)."""
    if i < 0:
        return -i - 1
    if i >= n:
        return 2 * n - i - 1
    return i


@njit(cache=True, error_model="numpy")
def _add_source_cost(warped, top, ref, mean_r, half_over_r, radius, y0, best, second, seen, first):
    """One warped source's cost ½ (1 − NCC) over the (2·radius + 1)² window for the reference rows
    y0 … y0 + len(best) − 1, folded into the running smallest two per pixel (``best``, ``second``; set
    instead of folded when ``first``) and counted in ``seen`` where the source sees the pixel
    (``warped`` ≥ 0; elsewhere the cost is 1 and the sample counts as 0 in its neighbours' windows).
    ``warped`` holds the reference rows from ``top`` on, those windows included. Window sums: running
    sums down the columns (float64), then direct sums along the rows; borders reflected."""
    h, w = ref.shape
    size = 2 * radius + 1
    scale = np.float32(1.0 / (size * size))
    zero, one, half = np.float32(0), np.float32(1), np.float32(0.5)
    run1 = np.zeros(w, np.float64)  # running sums over the window's rows of x, x², x·ref
    run2 = np.zeros(w, np.float64)
    run12 = np.zeros(w, np.float64)
    col1 = np.empty(w + 2 * radius, np.float32)  # the same as float32, padded by reflection
    col2 = np.empty(w + 2 * radius, np.float32)
    col12 = np.empty(w + 2 * radius, np.float32)
    in1, in2, in12 = col1[radius:radius + w], col2[radius:radius + w], col12[radius:radius + w]
    sum1 = np.empty(w, np.float32)  # window sums of one row
    sum2 = np.empty(w, np.float32)
    sum12 = np.empty(w, np.float32)
    cost_row = np.empty(w, np.float32)
    for k in range(-radius, radius + 1):
        yy = _reflect(y0 + k, h)
        wr, rr = warped[yy - top], ref[yy]
        for c in range(w):
            x = np.float64(max(wr[c], zero))
            run1[c] += x
            run2[c] += x * x
            run12[c] += x * rr[c]
    for y in range(y0, y0 + best.shape[0]):
        if y > y0:  # the row entering the window, less the one leaving it
            y_in, y_out = _reflect(y + radius, h), _reflect(y - radius - 1, h)
            w_in, r_in, w_out, r_out = warped[y_in - top], ref[y_in], warped[y_out - top], ref[y_out]
            for c in range(w):
                x_in, x_out = np.float64(max(w_in[c], zero)), np.float64(max(w_out[c], zero))
                run1[c] += x_in - x_out
                run2[c] += x_in * x_in - x_out * x_out
                run12[c] += x_in * r_in[c] - x_out * r_out[c]
        for c in range(w):
            in1[c], in2[c], in12[c] = run1[c], run2[c], run12[c]
        for k in range(radius):
            col1[radius - 1 - k], col1[w + radius + k] = col1[radius + k], col1[w + radius - 1 - k]
            col2[radius - 1 - k], col2[w + radius + k] = col2[radius + k], col2[w + radius - 1 - k]
            col12[radius - 1 - k], col12[w + radius + k] = col12[radius + k], col12[w + radius - 1 - k]
        sum1[:] = 0
        sum2[:] = 0
        sum12[:] = 0
        for k in range(size):
            for c in range(w):
                sum1[c] += col1[c + k]
                sum2[c] += col2[c + k]
                sum12[c] += col12[c + k]
        wr, mr, hr = warped[y - top], mean_r[y], half_over_r[y]
        b, s, n = best[y - y0], second[y - y0], seen[y - y0]
        for c in range(w):
            mean_s = sum1[c] * scale
            cov = sum12[c] * scale - mean_s * mr[c]
            var = sum2[c] * scale - mean_s * mean_s
            std_s = np.sqrt(var if var > zero else zero) + np.float32(1e-3)
            cost_row[c] = half - min(max(cov * hr[c] / std_s, -half), half) if wr[c] >= zero else one
        if first:
            for c in range(w):
                b[c] = cost_row[c]
                s[c] = one
                n[c] = 1 if wr[c] >= zero else 0
        else:
            for c in range(w):
                s[c] = min(s[c], max(b[c], cost_row[c]))
                b[c] = min(b[c], cost_row[c])
                n[c] += 1 if wr[c] >= zero else 0


@njit(cache=True)
def _quantised_plane(best, second, seen, use_two, single_source_penalty, volume, d):
    """Plane d's cost per pixel in COST_LEVELS units, into ``volume[:, :, d]``: the mean of the best two
    sources where two see the pixel, else the best one raised by ``single_source_penalty`` (the scene's
    edges; one comparison is weaker evidence than two); only the best one when ``use_two`` is false."""
    h, w = best.shape
    penalty = np.float32(single_source_penalty)
    for y in range(h):
        for c in range(w):
            if not use_two:
                cost = best[y, c]
            elif seen[y, c] >= 2:
                cost = (best[y, c] + second[y, c]) * np.float32(0.5)
            else:
                cost = min(best[y, c] + penalty, np.float32(1))
            volume[y, c, d] = np.uint8(np.rint(cost * np.float32(COST_LEVELS)))


def _smoothed_minimum(volume, guide, options, band_voxels=SGM_BAND_VOXELS):
    """Winner-take-all plane index (sub-plane, ``inf`` where not unique) of the semi-globally smoothed
    cost volume (four paths), a band of rows at a time so that only one band's sums are held; each band
    is aggregated with ``SGM_OVERLAP`` more rows on each side, so that its vertical paths come from
    there and not from the band's edge."""
    h, w, n = volume.shape
    rows = max(SGM_OVERLAP, band_voxels // (w * n))
    index = np.empty((h, w), np.float32)
    for y0 in range(0, h, rows):
        y1 = min(y0 + rows, h)
        top, bottom = max(y0 - SGM_OVERLAP, 0), min(y1 + SGM_OVERLAP, h)
        smoothed = aggregate(volume[top:bottom], guide[top:bottom], options.p1, options.p2,
                             paths=((0, 1), (0, -1), (1, 0), (-1, 0)))
        index[y0:y1] = winner_take_all(smoothed, options.uniqueness)[y0 - top:y1 - top]
        del smoothed  # before the next band's sums
    return index


def _sweep_family(ref, mean_r, std_r, Kr, K_ref, sources, normal, c_range, options):
    """One plane family's (WTA index, NCC at it, validity, swept 1/c values)."""
    h, w = ref.shape
    k = min(options.best_k, len(sources))
    near, far = c_range
    n = num_planes(K_ref, w, h, sources, c_range, options, normal)
    inv = np.linspace(1.0 / near, 1.0 / far, n)
    volume = np.empty((h, w, n), np.uint8)  # every plane's quantised cost, pixel-major for the aggregation
    half_over_r = np.float32(0.5) / (std_r + np.float32(1e-3))
    # H(1/c) = K_src (R_rel + t_rel nᵀ / c) K_ref⁻¹ = A + B / c for every plane at once
    homographies, Kr_inv = [], np.linalg.inv(Kr)
    for _, K_src, R_rel, t_rel in sources:
        Ks = integer_centred(K_src)
        A, B = Ks @ R_rel @ Kr_inv, Ks @ np.outer(t_rel, normal) @ Kr_inv
        homographies.append(A[None] + inv[:, None, None] * B[None])
    radius = options.window // 2
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    for y0 in range(0, h, BAND_ROWS):
        y1 = min(y0 + BAND_ROWS, h)
        if h - y1 < radius:  # a last band shorter than the window's reach joins this one
            y1 = h
        top, bottom = max(y0 - radius, 0), min(y1 + radius, h)
        shift = np.array([[1.0, 0, 0], [0, 1, top], [0, 0, 1]])  # warped row i is reference row top + i
        best, second = np.empty((y1 - y0, w), np.float32), np.empty((y1 - y0, w), np.float32)
        seen = np.empty((y1 - y0, w), np.uint8)  # sources that see the pixel on this plane
        for d in range(n):
            for s, (img, *_) in enumerate(sources):
                warped = cv2.warpPerspective(img, homographies[s][d] @ shift, (w, bottom - top), flags=flags,
                                             borderMode=cv2.BORDER_CONSTANT, borderValue=OUTSIDE)
                _add_source_cost(warped, top, ref, mean_r, half_over_r, radius, y0, best, second, seen, s == 0)
            _quantised_plane(best, second, seen, k == 2, options.single_source_penalty, volume[y0:y1], d)
        if y1 == h:
            break
    index = _smoothed_minimum(volume, np.clip(ref, 0, 255).astype(np.uint8), options)
    valid = np.isfinite(index) & (std_r > options.min_texture)
    i0 = np.clip(np.nan_to_num(np.round(index), posinf=0).astype(int), 0, n - 1)
    raw = np.take_along_axis(volume, i0[:, :, None], 2)[:, :, 0].astype(np.float32) / COST_LEVELS
    ncc = 1 - 2 * raw
    valid &= ncc >= options.min_ncc
    return np.where(valid, index, 0), np.where(valid, ncc, 0).astype(np.float32), valid, inv
