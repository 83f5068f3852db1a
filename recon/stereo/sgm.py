"""Census-transform matching cost (NumPy) with semi-global aggregation (Hirschmüller 2008, compiled).

For rectified pairs: a left pixel (x, y) matches the right pixel (x − d, y), d in [0, num_disparities).
The census cost (Hamming distance of 7×9 census descriptors) is insensitive to exposure and gain
differences between the cameras; eight aggregation paths with penalties P1 (|Δd| = 1) and P2 (larger
jumps, reduced at intensity edges) regularise it. Outputs are float32 disparities (px) with sub-pixel
parabola refinement; pixels that fail the uniqueness test are ``inf``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

CENSUS_WINDOW = (7, 9)  # rows × columns: 62 comparisons, one uint64 per pixel


def census(gray: np.ndarray, window: tuple[int, int] = CENSUS_WINDOW) -> np.ndarray:
    """uint64 census descriptor per pixel: one bit per window neighbour darker than the centre."""
    h, w = gray.shape
    ry, rx = window[0] // 2, window[1] // 2
    padded = np.pad(gray.astype(np.int16), ((ry, ry), (rx, rx)), mode="edge")
    out = np.zeros((h, w), np.uint64)
    bit = np.uint64(1)
    for dy in range(-ry, ry + 1):
        for dx in range(-rx, rx + 1):
            if dy == 0 and dx == 0:
                continue
            neighbour = padded[ry + dy: ry + dy + h, rx + dx: rx + dx + w]
            out |= np.where(neighbour < gray, bit, np.uint64(0))
            bit <<= np.uint64(1)
    return out


def cost_volume(left: np.ndarray, right: np.ndarray, num_disparities: int) -> np.ndarray:
    """(H, W, D) uint8 Hamming costs of left census against right census shifted by d."""
    cl, cr = census(left), census(right)
    h, w = left.shape
    bits = CENSUS_WINDOW[0] * CENSUS_WINDOW[1] - 1
    cost = np.full((h, w, num_disparities), bits, np.uint8)
    for d in range(num_disparities):
        cost[:, d:, d] = np.bitwise_count(cl[:, d:] ^ cr[:, : w - d])
    return cost


@njit(cache=True)
def _path_step(prev, c, edge, p1, p2, out):
    """One step of a path: L(d) = c(d) + min(L'(d), L'(d ± 1) + P1, min L' + P2') − min L', with L' the
    previous pixel's path costs and P2' = max(P1 + 1, P2 / (1 + edge / 8)) lowered at intensity edges."""
    n = len(c)
    best = prev[0]
    for d in range(1, n):
        best = min(best, prev[d])
    jump = best + max(p1 + 1, p2 // (1 + edge // 8))
    for d in range(n):
        step = prev[d]
        if d > 0:
            step = min(step, prev[d - 1] + p1)
        if d < n - 1:
            step = min(step, prev[d + 1] + p1)
        out[d] = min(step, jump) - best + c[d]


@njit(cache=True)
def _add_path(cost, gray, dy, dx, p1, p2, total):
    """Add the path costs L_r along direction (dy, dx) to ``total``, row by row (one row of L_r held, or
    one pixel's for horizontal paths); a path starts (L_r = cost) where its previous pixel is outside."""
    h, w, n = cost.shape
    prev = np.empty((w, n), np.int32)
    cur = np.empty((w, n), np.int32)
    for i in range(h):
        y = i if dy >= 0 else h - 1 - i
        for j in range(w):
            x = j if dx >= 0 else w - 1 - j
            py, px = y - dy, x - dx
            c, out = cost[y, x], cur[x]
            if px < 0 or px >= w or py < 0 or py >= h:
                for d in range(n):
                    out[d] = c[d]
            else:
                edge = abs(np.int32(gray[y, x]) - np.int32(gray[py, px]))
                _path_step(prev[px] if dy != 0 else cur[px], c, edge, p1, p2, out)
            t = total[y, x]
            for d in range(n):
                t[d] += out[d]
        if dy != 0:
            prev, cur = cur, prev


PATHS = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (-1, 1), (1, -1), (-1, -1))


def aggregate(cost: np.ndarray, gray: np.ndarray, p1: int = 7, p2: int = 100, paths=PATHS) -> np.ndarray:
    """Sum of the path costs over ``paths`` (H×W×D): uint16 where it cannot overflow (each path cost is at
    most the largest cost plus P2), else uint32; the paths add into it, so the volume and the sum are all
    that is held (3 bytes a voxel for a uint8 cost)."""
    largest = int(np.iinfo(cost.dtype).max) if np.issubdtype(cost.dtype, np.integer) else int(cost.max())
    dtype = np.uint16 if len(paths) * (largest + max(p1, p2) + 1) < np.iinfo(np.uint16).max else np.uint32
    total = np.zeros(cost.shape, dtype)
    gray = np.ascontiguousarray(gray, np.int32)
    for dy, dx in paths:
        _add_path(cost, gray, dy, dx, p1, p2, total)
    return total


def winner_take_all(volume: np.ndarray, uniqueness: float = 0.05) -> np.ndarray:
    """Left disparities with parabola sub-pixel refinement; ``inf`` where the best cost is not lower, by
    at least the fraction ``uniqueness``, than the best cost more than one disparity away."""
    h, w, n = volume.shape
    d = volume.argmin(axis=2)

    def at(offset):
        return np.take_along_axis(volume, np.clip(d + offset, 0, n - 1)[:, :, None], 2)[:, :, 0].astype(np.float32)

    best, lo, hi = at(0), at(-1), at(1)
    second = _best_away_from(volume, d).astype(np.float32)
    denom = lo - 2 * best + hi
    inner = (d > 0) & (d < n - 1) & (denom > 0)
    offset = np.where(inner, (lo - hi) / (2 * np.where(denom > 0, denom, 1)), 0)
    disp = d + np.clip(offset, -0.5, 0.5)
    disp[best >= (1 - uniqueness) * second] = np.inf  # ties too: a flat region has no unique match
    return disp.astype(np.float32)


def _best_away_from(volume: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Per pixel the lowest cost more than one disparity away from ``d``: on copies of a few rows at a
    time (about 8 MiB, one buffer), not of the whole volume (236 MB and 0.15–0.8 s a plane family on a
    640×480 view; now 0.08 s)."""
    h, w, n = volume.shape
    top = np.iinfo(volume.dtype).max if np.issubdtype(volume.dtype, np.integer) else np.inf
    rows = max(1, (8 << 20) // max(w * n * volume.itemsize, 1))
    buffer = np.empty((min(rows, h), w, n), volume.dtype)
    out = np.empty((h, w), volume.dtype)
    for r0 in range(0, h, rows):
        chunk = buffer[: min(rows, h - r0)]
        np.copyto(chunk, volume[r0 : r0 + len(chunk)])
        for k in (-1, 0, 1):
            np.put_along_axis(chunk, np.clip(d[r0 : r0 + len(chunk)] + k, 0, n - 1)[:, :, None], top, 2)
        out[r0 : r0 + len(chunk)] = chunk.min(axis=2)
    return out


def right_disparity(volume: np.ndarray) -> np.ndarray:
    """Right-view disparities from the left volume: for right pixel x, argmin_d S(x + d, d)."""
    h, w, n = volume.shape
    shifted = np.full((h, w, n), np.iinfo(volume.dtype).max, volume.dtype)
    for d in range(n):
        shifted[:, : w - d, d] = volume[:, d:, d]
    return shifted.argmin(axis=2).astype(np.float32)


def census_sgm(left_gray: np.ndarray, right_gray: np.ndarray, num_disparities: int, p1: int = 7,
               p2: int = 100, uniqueness: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """(left disparity with sub-pixel values and inf where not unique, right integer disparity)."""
    cost = cost_volume(left_gray, right_gray, num_disparities)
    volume = aggregate(cost, left_gray, p1, p2)
    return winner_take_all(volume, uniqueness), right_disparity(volume)
