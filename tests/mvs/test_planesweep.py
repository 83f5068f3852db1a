"""The plane sweep's compiled kernels against plain references: the windowed NCC cost of one warped
source (against OpenCV box filters), the semi-global path sums (against the recurrence written out
pixel by pixel) and their band-by-band minimum (against the whole volume at once)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from recon.mvs.planesweep import (
    COST_LEVELS,
    OUTSIDE,
    PlaneSweepOptions,
    _add_source_cost,
    _smoothed_minimum,
)
from recon.stereo.sgm import PATHS, aggregate


def _box_filter_cost(warped, ref, window):
    """½ (1 − NCC) over the window by OpenCV box filters, 1 where the source does not see the pixel;
    samples outside the source count as 0 in their neighbours' windows."""
    box = lambda a: cv2.boxFilter(a, -1, (window, window), borderType=cv2.BORDER_REFLECT)  # noqa: E731
    inside = warped >= 0
    x = np.where(inside, warped, 0).astype(np.float32)
    mean_r, mean_s = box(ref), box(x)
    std_r = np.sqrt(np.maximum(box(ref * ref) - mean_r**2, 0)) + 1e-3
    std_s = np.sqrt(np.maximum(box(x * x) - mean_s**2, 0)) + 1e-3
    ncc = (box(x * ref) - mean_s * mean_r) / (std_r * std_s)
    return np.where(inside, 0.5 - np.clip(ncc / 2, -0.5, 0.5), 1.0), inside


@pytest.mark.parametrize("band", [200, 17, 4])
def test_source_cost_kernel_matches_box_filter_ncc_in_any_band(band):
    rng = np.random.default_rng(3)
    h, w, window = 53, 71, 7
    ref = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32) * 255, (0, 0), 1.5)
    sources = [ref + rng.normal(0, 2, (h, w)).astype(np.float32), 255 - ref]  # a match, an inverse
    for img in sources:
        img[:, :5] = OUTSIDE  # a border the source does not see
    radius = window // 2
    box = lambda a: cv2.boxFilter(a, -1, (window, window), borderType=cv2.BORDER_REFLECT)  # noqa: E731
    mean_r = box(ref)
    half_over_r = np.float32(0.5) / (np.sqrt(np.maximum(box(ref * ref) - mean_r * mean_r, 0)) + np.float32(1e-3))
    costs = [_box_filter_cost(img, ref, window) for img in sources]
    best, second = np.empty((h, w), np.float32), np.empty((h, w), np.float32)
    seen = np.empty((h, w), np.uint8)
    for y0 in range(0, h, band):  # each band warped with its windows' rows, as the sweep does
        y1 = min(y0 + band, h)
        top, bottom = max(y0 - radius, 0), min(y1 + radius, h)
        for s, img in enumerate(sources):
            _add_source_cost(np.ascontiguousarray(img[top:bottom]), top, ref, mean_r, half_over_r, radius, y0,
                             best[y0:y1], second[y0:y1], seen[y0:y1], s == 0)
    stack = np.stack([c for c, _ in costs])
    np.testing.assert_allclose(best, stack.min(0), atol=2e-4)
    np.testing.assert_allclose(second, stack.max(0), atol=2e-4)
    np.testing.assert_array_equal(seen, sum(inside for _, inside in costs))
    assert np.median(best[:, 10:]) < 0.05 and (second[:, 10:] > 0.9).mean() > 0.9  # the match, the inverse


def _path_sums_by_hand(cost, gray, paths, p1, p2):
    """Σ over paths of L_r(p, d) = C(p, d) + min(L_r(p − r, d), L_r(p − r, d ± 1) + P1,
    min L_r(p − r) + P2') − min L_r(p − r), L_r = C where p − r is outside the image."""
    h, w, n = cost.shape
    total = np.zeros((h, w, n), np.int64)
    for dy, dx in paths:
        L = np.zeros((h, w, n), np.int64)
        ys = range(h) if dy >= 0 else range(h - 1, -1, -1)
        xs = list(range(w) if dx >= 0 else range(w - 1, -1, -1))
        for y in ys:
            for x in xs:
                py, px = y - dy, x - dx
                if not (0 <= py < h and 0 <= px < w):
                    L[y, x] = cost[y, x]
                    continue
                prev = L[py, px]
                edge = abs(int(gray[y, x]) - int(gray[py, px]))
                jump = prev.min() + max(p1 + 1, p2 // (1 + edge // 8))
                for d in range(n):
                    near = min(prev[d - 1] if d > 0 else 10**9, prev[d + 1] if d < n - 1 else 10**9) + p1
                    L[y, x, d] = cost[y, x, d] + min(prev[d], near, jump) - prev.min()
        total += L
    return total


@pytest.mark.parametrize("paths", [PATHS[:4], PATHS])
def test_semi_global_path_sums_follow_the_recurrence(paths):
    rng = np.random.default_rng(5)
    cost = rng.integers(0, 64, (6, 7, 5)).astype(np.uint8)
    gray = rng.integers(0, 255, (6, 7)).astype(np.uint8)
    np.testing.assert_array_equal(aggregate(cost, gray, 2, 24, paths), _path_sums_by_hand(cost, gray, paths, 2, 24))


def test_smoothed_minimum_band_by_band_matches_one_band():
    """Bands aggregated with their overlap give the same planes as the whole volume at once."""
    rng = np.random.default_rng(7)
    h, w, n = 150, 40, 24
    yy, xx = np.mgrid[0:h, 0:w]
    true = 4 + 12 * (0.5 + 0.5 * np.sin(yy / 23.0) * np.cos(xx / 17.0))  # a smooth surface, in planes
    cost = np.abs(np.arange(n)[None, None, :] - true[:, :, None]) * 4 + rng.normal(0, 3, (h, w, n))
    cost[40:70] = rng.integers(20, 40, (30, w, n))  # a textureless stretch: the rows around it decide
    volume = np.clip(cost, 0, COST_LEVELS).astype(np.uint8)
    guide = rng.integers(0, 255, (h, w)).astype(np.uint8)
    options = PlaneSweepOptions()
    whole = _smoothed_minimum(volume, guide, options, band_voxels=h * w * n)
    banded = _smoothed_minimum(volume, guide, options, band_voxels=20 * w * n)  # 20-row bands
    same = (whole == banded) | (np.isinf(whole) & np.isinf(banded))
    assert same.mean() > 0.999
    error = np.abs(np.where(np.isfinite(whole), whole, 0) - true)
    error[~np.isfinite(whole)] = np.nan
    assert np.nanmean(np.r_[error[:40], error[70:]]) < 0.5  # and the planes follow the surface
