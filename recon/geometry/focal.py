"""Focal self-calibration from fundamental matrices, for cameras whose focal is only the 1.2 × size guess:
the focal that makes ``E = Kᵀ F K`` closest to an essential matrix (two equal singular values) over
the non-planar pairs, then refined on the robust Sampson error of the best pairs."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from recon.config import GeometryOptions
from recon.geometry.two_view import (
    essential_from_pose,
    refine_relative_poses,
    sampson_errors,
)


def self_calibrate_focal(fundamentals: list[np.ndarray], width: int, height: int,
                         weights: list[float]) -> dict | None:
    """Focal length (pixels) shared by both views of every F, principal point at the image centre.

    Minimises the weighted median over pairs of (s1 - s2) / (s1 + s2), the singular values of
    ``Kᵀ F K``. Returns ``{"focal", "cost", "sharpness"}`` — sharpness is the cost at focal / 1.5 and
    × 1.5 over the cost at the minimum, near 1 when the views cannot tell the focal (e.g. all optical
    axes through one point, as on a ring around an object) — or None with fewer than three pairs.
    """
    if len(fundamentals) < 3:
        return None
    size = max(width, height)
    cx, cy = width / 2.0, height / 2.0
    w = np.asarray(weights, float)

    stack = np.asarray(fundamentals, float)

    def cost(f: float) -> float:
        K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        s = np.linalg.svd(K.T @ stack @ K, compute_uv=False)
        c = (s[:, 0] - s[:, 1]) / np.maximum(s[:, 0] + s[:, 1], 1e-300)
        order = np.argsort(c)
        cum = np.cumsum(w[order])
        return float(c[order][np.searchsorted(cum, cum[-1] / 2)])

    grid = np.geomspace(0.3, 8.0, 160) * size
    costs = np.array([cost(f) for f in grid])
    i = int(np.argmin(costs))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    fine = np.linspace(lo, hi, 41)
    fine_costs = np.array([cost(f) for f in fine])
    j = int(np.argmin(fine_costs))
    focal, best = float(fine[j]), float(fine_costs[j])
    sharpness = min(cost(focal / 1.5), cost(focal * 1.5)) / max(best, 1e-12)
    return {"focal": focal, "cost": best, "sharpness": float(sharpness)}


@dataclass
class FocalCurveTask:
    """One pair's inlier sample (pixels) and the trial focal lengths of ``focal_cost_curve``."""
    x1: np.ndarray
    x2: np.ndarray
    focals: np.ndarray
    cx: float
    cy: float
    max_error: float


def focal_cost_curve(task: FocalCurveTask) -> np.ndarray:
    """A pair's Cauchy-robust Sampson cost (1 px scale) at each trial focal, its relative pose refined at
    each (all at once, from the pose RANSAC finds at the middle focal). Zeros when no essential matrix
    is found."""
    focals = np.asarray(task.focals, float)
    centre = np.array([task.cx, task.cy])
    n1 = (task.x1 - centre) / focals[:, None, None]  # (k, n, 2)
    n2 = (task.x2 - centre) / focals[:, None, None]
    middle = len(focals) // 2
    f = focals[middle]
    E, _ = cv2.findEssentialMat(n1[middle], n2[middle], np.eye(3), cv2.RANSAC, 0.999, task.max_error / f)
    if E is None or E.shape != (3, 3):
        return np.zeros(len(focals))
    _, R, t, _ = cv2.recoverPose(E, n1[middle], n2[middle], np.eye(3))
    Rs, ts = refine_relative_poses(n1, n2, R, t.ravel(), 1.0 / focals)
    r = np.array([sampson_errors(essential_from_pose(Rk, tk), a, b) for Rk, tk, a, b in zip(Rs, ts, n1, n2)])
    return np.log1p((r * focals[:, None]) ** 2).sum(axis=1)


def _parabola_vertex(values: np.ndarray, j: int) -> float:
    """Offset (in grid steps, within ±1) of the vertex of the parabola through ``values[j - 1 : j + 2]``."""
    c0, c1, c2 = values[j - 1 : j + 2]
    curvature = c0 - 2 * c1 + c2
    return float(np.clip(0.5 * (c0 - c2) / curvature, -1, 1)) if curvature > 0 else 0.0


def refine_focal(executor, points: list[tuple[np.ndarray, np.ndarray]], weights: list[float], focal: float,
                 cx: float, cy: float, opts: GeometryOptions) -> float:
    """Refine a self-calibrated focal by minimising the robust Sampson error (pixels) of the best 15 pairs,
    each with its own refined relative pose, over focal lengths within -20 %/+25 %: the summed cost on
    a grid of 7 focals (7.7 % apart) and the vertex of the parabola (in log-focal) through the best of
    them and its neighbours, then again on three focals 1.5 % apart about that vertex. The pairs run in
    parallel on ``executor``."""
    best = np.argsort(weights)[::-1][:15]

    def total(focals: np.ndarray) -> np.ndarray:
        tasks = [FocalCurveTask(points[i][0], points[i][1], focals, cx, cy, opts.max_error) for i in best]
        return sum(curve for _, curve in executor.map_unordered(focal_cost_curve, tasks))

    coarse = focal * np.geomspace(0.8, 1.25, 7)
    costs = total(coarse)
    j = int(np.clip(np.argmin(costs), 1, len(coarse) - 2))
    centre = coarse[j] * (coarse[1] / coarse[0]) ** _parabola_vertex(costs, j)
    fine = centre * 1.015 ** np.array([-1.0, 0.0, 1.0])
    return float(centre * 1.015 ** _parabola_vertex(total(fine), 1))
