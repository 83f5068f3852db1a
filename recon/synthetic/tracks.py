"""Synthetic SfM inputs without images: a long camera sequence and its exact, noisy keypoint matches.

``sequence_input(n)`` places n cameras (640×480, f = 600 px, SIMPLE_RADIAL k = −0.02) on a gently
curving street, looking sideways at random points 5–15 m away (a quarter of them on the ground); every
point is observed where it projects inside an image (Gaussian pixel noise), and consecutive images up
to ``window`` apart are matched on their common points, with a share of wrong matches added. It
returns the mapper's input with the usual untrusted focal prior (1.2 × 640), and the true poses
(``cam_from_world``). Used to test and benchmark the cluster-split SfM, where rendering 200 views would
be slow and the images add nothing. ``aerial_input(n)`` is a drone survey over terrain with
buildings, the grid-shaped view graph (many loops) that a sequence lacks.
"""

from __future__ import annotations

import numpy as np

from recon.io.database import TwoViewGeometry
from recon.sfm.mapper import SfmInput

WIDTH, HEIGHT, FOCAL = 640, 480, 600.0


def _look_sideways(centre: np.ndarray, heading: float) -> np.ndarray:
    """cam_from_world rotation of a camera at ``centre`` looking left of its direction of travel."""
    forward = np.array([np.cos(heading), np.sin(heading), 0.0])
    z = np.array([-forward[1], forward[0], 0.0])  # optical axis: to the left of the road
    y = np.array([0.0, 0.0, -1.0])  # image down = world down
    x = np.cross(y, z)
    return np.stack([x, y, z])


def sequence_input(n_images: int = 200, step: float = 0.5, points_per_metre: int = 60, window: int = 6,
                   noise: float = 0.5, outliers: float = 0.05, seed: int = 0):
    """(SfmInput, true R list, true t list) — see the module docstring."""
    rng = np.random.default_rng(seed)
    s = np.arange(n_images) * step
    heading = 0.3 * np.sin(s / (n_images * step) * np.pi)  # a gentle bend
    centres = np.stack([np.cumsum(np.cos(heading)) * step, np.cumsum(np.sin(heading)) * step,
                        np.full(n_images, 1.6)], 1)
    Rs = [_look_sideways(c, h) for c, h in zip(centres, heading)]
    ts = [-R @ c for R, c in zip(Rs, centres)]
    # the left side of the street: façades, porches and trees 5–15 m away, 0–6 m high, and the ground
    length = n_images * step + 10
    n_points = int(points_per_metre * length)
    along = rng.uniform(-5, length - 5, n_points)
    idx = np.clip(np.searchsorted(s, along), 0, n_images - 1)
    left = np.stack([-np.sin(heading[idx]), np.cos(heading[idx]), np.zeros(n_points)], 1)
    base = centres[idx] + (along - s[idx])[:, None] * np.stack([np.cos(heading[idx]), np.sin(heading[idx]),
                                                                  np.zeros(n_points)], 1)
    X = base + left * rng.uniform(5.0, 15.0, n_points)[:, None]
    X[:, 2] = rng.uniform(0.0, 6.0, n_points)
    ground = rng.random(n_points) < 0.25
    X[ground, 2] = 0.0
    candidates = [(i, j) for i in range(n_images) for j in range(i + 1, min(n_images, i + window + 1))]
    return _observe(X, Rs, ts, candidates, noise, outliers, rng), Rs, ts


def aerial_input(n_images: int = 200, altitude: float = 40.0, spacing: float = 8.0, points: int = 30000,
                 radius: float = 30.0, noise: float = 0.5, outliers: float = 0.05, seed: int = 0):
    """A drone survey: n cameras on a serpentine grid (rows ``spacing`` metres apart, about square),
    ``altitude`` metres above terrain with buildings, looking down and 10° forward; pairs are the
    images whose centres are within ``radius`` metres (what GPS-based pair selection gives) that
    share 30 points. Same output as ``sequence_input``."""
    rng = np.random.default_rng(seed)
    cols = int(np.ceil(np.sqrt(n_images)))
    rows = int(np.ceil(n_images / cols))
    grid = [(r, c if r % 2 == 0 else cols - 1 - c) for r in range(rows) for c in range(cols)][:n_images]
    centres = np.array([[c * spacing, r * spacing, altitude] for r, c in grid], float)
    Rs, ts = [], []
    for k, centre in enumerate(centres):
        heading = 0.0 if grid[k][0] % 2 == 0 else np.pi  # flight direction along the row
        forward = np.array([np.cos(heading), np.sin(heading), 0.0])
        z = np.cos(np.radians(10)) * np.array([0, 0, -1.0]) + np.sin(np.radians(10)) * forward
        x = np.cross(z, forward)  # image right
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        Rs.append(R)
        ts.append(-R @ centre)
    lo, hi = centres[:, :2].min(0) - 25, centres[:, :2].max(0) + 25
    X = np.c_[rng.uniform(lo, hi, (points, 2)), np.zeros(points)]
    X[:, 2] = 2.0 * np.sin(X[:, 0] / 23.0) * np.cos(X[:, 1] / 31.0)  # rolling terrain
    roofs = rng.random(points) < 0.3  # a third of the points on roofs 3–15 m up
    X[roofs, 2] += rng.uniform(3, 15, roofs.sum())
    near = np.linalg.norm(centres[:, None, :2] - centres[None, :, :2], axis=2) <= radius
    candidates = [(i, j) for i in range(n_images) for j in range(i + 1, n_images) if near[i, j]]
    return _observe(X, Rs, ts, candidates, noise, outliers, rng), Rs, ts


def _observe(X: np.ndarray, Rs, ts, candidates, noise: float, outliers: float, rng) -> SfmInput:
    """Keypoints of the points X in each camera (SIMPLE_RADIAL, Gaussian noise) and the matches of the
    candidate pairs sharing 30 points, with a share of wrong ones."""
    k1 = -0.02
    keypoints, seen = [], []
    for R, t in zip(Rs, ts):
        Xc = X @ R.T + t
        front = Xc[:, 2] > 0.5
        uv = Xc[:, :2] / np.where(front, Xc[:, 2], 1.0)[:, None]
        r2 = (uv**2).sum(1)
        pix = FOCAL * uv * (1 + k1 * r2)[:, None] + [WIDTH / 2, HEIGHT / 2]
        vis = front & (pix[:, 0] > 0) & (pix[:, 0] < WIDTH) & (pix[:, 1] > 0) & (pix[:, 1] < HEIGHT)
        ids = np.nonzero(vis)[0]
        keypoints.append(pix[ids] + rng.normal(0, noise, (len(ids), 2)))
        seen.append({int(p): k for k, p in enumerate(ids)})
    geoms = {}
    for i, j in candidates:
        common = sorted(set(seen[i]) & set(seen[j]))
        if len(common) < 30:
            continue
        pairs = np.array([[seen[i][p], seen[j][p]] for p in common])
        n_bad = int(outliers * len(pairs))
        if n_bad:
            bad = np.stack([rng.integers(0, len(keypoints[i]), n_bad), rng.integers(0, len(keypoints[j]), n_bad)], 1)
            pairs = np.concatenate([pairs, bad])
        geoms[(i, j)] = TwoViewGeometry(3, pairs.astype(np.uint32))
    prior = np.array([1.2 * WIDTH, 1.2 * WIDTH, WIDTH / 2, HEIGHT / 2, 0, 0, 0, 0], float)
    return SfmInput(keypoints, np.zeros(len(Rs), int), [2], prior[None], geoms)
