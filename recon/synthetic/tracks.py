"""Synthetic SfM inputs without images: a long camera sequence and its exact, noisy keypoint matches.

``sequence_input(n)`` places n cameras (640×480, f = 600 px, SIMPLE_RADIAL k = −0.02) on a gently
curving street, looking sideways at random points 5–15 m away (a quarter of them on the ground); every
point is observed where it projects inside an image (Gaussian pixel noise), and consecutive images up
to ``window`` apart are matched on their common points, with a share of wrong matches added. It
returns the mapper's input with the usual untrusted focal prior (1.2 × 640), and the true poses
(``cam_from_world``). Used to test and benchmark the cluster-split SfM, where rendering 200 views would
be slow and the images add nothing. ``aerial_input(n)`` is a drone survey over terrain with
buildings, the grid-shaped view graph (many loops) that a sequence lacks. ``courtyard_input(n)`` is a
walk round a courtyard whose opposite façades and whose bays are alike, matched as a descriptor
matcher and a verification would: the repeated structure gives pairs whose verified matches are
wrong but consistent.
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
    keypoints, seen = _keypoints(X, Rs, ts, noise, rng)
    geoms = {}
    for i, j in candidates:
        common = sorted(set(seen[i]) & set(seen[j]))
        if len(common) < 30:
            continue
        pairs = np.array([[seen[i][p], seen[j][p]] for p in common])
        geoms[(i, j)] = TwoViewGeometry(3, _with_wrong(pairs, keypoints[i], keypoints[j], outliers, rng))
    prior = np.array([1.2 * WIDTH, 1.2 * WIDTH, WIDTH / 2, HEIGHT / 2, 0, 0, 0, 0], float)
    return SfmInput(keypoints, np.zeros(len(Rs), int), [2], prior[None], geoms)


def _keypoints(X: np.ndarray, Rs, ts, noise: float, rng) -> tuple[list[np.ndarray], list[dict]]:
    """Per camera: the pixels (SIMPLE_RADIAL, k = −0.02, Gaussian noise) of the points it sees, and
    point index → keypoint index."""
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
    return keypoints, seen


def _with_wrong(pairs: np.ndarray, kp_i: np.ndarray, kp_j: np.ndarray, share: float, rng) -> np.ndarray:
    """The matches with ``share`` as many random keypoint pairs appended, as uint32."""
    n_bad = int(share * len(pairs))
    if n_bad:
        bad = np.stack([rng.integers(0, len(kp_i), n_bad), rng.integers(0, len(kp_j), n_bad)], 1)
        pairs = np.concatenate([pairs, bad])
    return pairs.astype(np.uint32)


def courtyard_input(n_images: int = 60, half_side: float = 15.0, bays: int = 4, bay_points: int = 250,
                    repeated_share: float = 0.5, unique_share: float = 2.0, ground_points: int = 3000,
                    radius: float = 6.0, max_view_change_deg: float = 40.0, focal_prior: float = 1.02 * FOCAL,
                    noise: float = 0.5, outliers: float = 0.05, seed: int = 0):
    """A courtyard ``2 half_side`` metres square whose opposite walls (12 m high) are the same façade
    of ``bays`` alike bays: a bay holds each of the façade's ``bay_points`` points with probability
    ``repeated_share`` (within 0.3 m of the wall plane), and ``unique_share`` as many points of its own;
    the floor is paved with unique points. n cameras on a circle of ``radius`` metres around a point
    2 m and 1.5 m off the centre, 1.6 m up, looking outward and 10° up.
    Every pair is matched as descriptors would be — a point of the façade matches the point at the
    same place of any bay of either wall showing that façade, where each image sees one such point (the
    ratio test) and the two views of it differ by less than ``max_view_change_deg`` relative to its
    wall — and verified as RANSAC would: of the matches' rigid explanations (the true one, or the
    façade turned to the opposite wall and shifted by whole bays) the largest is kept if it has 30
    matches, plus a share of wrong ones. Pairs that see alike bays are verified with a wrong but
    consistent geometry, as in real courtyards. The focal prior is an EXIF one, 2 % off (the other
    scenes' 28 % off prior makes this ring of views a self-calibration problem instead: README).
    Same output as ``sequence_input``."""
    rng = np.random.default_rng(seed)
    bay = 2 * half_side / bays
    motifs = [np.c_[rng.uniform(0, bay, bay_points), rng.uniform(0.5, 12.0, bay_points),
                    rng.uniform(0, 0.3, bay_points)] for _ in range(2)]
    n_unique = int(unique_share * bay_points)
    frames = np.zeros((5, 3, 3))  # per wall (and the floor, last): rows along, up, outward normal
    X, desc, wall_of, bay_of = [], [], [], []
    next_id = 2 * bay_points
    for w in range(4):  # wall w: the outward normal turned by 90° w from +x; bays counter-clockwise
        angle = np.pi / 2 * w
        normal = np.array([np.cos(angle), np.sin(angle), 0.0])
        along = np.array([-np.sin(angle), np.cos(angle), 0.0])
        frames[w] = np.stack([along, [0, 0, 1.0], normal])
        corner = half_side * normal - half_side * along
        for b in range(bays):
            present = np.flatnonzero(rng.random(bay_points) < repeated_share)
            unique = np.c_[rng.uniform(0, bay, n_unique), rng.uniform(0.5, 12.0, n_unique),
                           rng.uniform(0, 0.3, n_unique)]
            local = np.r_[motifs[w % 2][present], unique]
            X.append(corner + (b * bay + local[:, :1]) * along + local[:, 1:2] * [0, 0, 1.0] + local[:, 2:3] * normal)
            desc.append(np.r_[(w % 2) * bay_points + present, next_id + np.arange(n_unique)])
            next_id += n_unique
            wall_of.append(np.full(len(local), w))
            bay_of.append(np.full(len(local), b))
    frames[4] = np.eye(3)
    floor = np.c_[rng.uniform(-half_side, half_side, (ground_points, 2)), np.zeros(ground_points)]
    X = np.concatenate(X + [floor])
    desc = np.concatenate(desc + [next_id + np.arange(ground_points)])
    wall_of = np.concatenate(wall_of + [np.full(ground_points, 4)])
    bay_of = np.concatenate(bay_of + [np.zeros(ground_points, np.int64)])
    Rs, ts, centres = [], [], []
    for k in range(n_images):
        heading = 2 * np.pi * k / n_images
        out = np.array([np.cos(heading), np.sin(heading), 0.0])
        z = np.cos(np.radians(10)) * out + np.sin(np.radians(10)) * np.array([0, 0, 1.0])
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        centres.append(np.array([2.0, 1.5, 1.6]) + radius * out)
        Rs.append(R)
        ts.append(-R @ centres[-1])
    keypoints, seen = _keypoints(X, Rs, ts, noise, rng)
    geoms = {}
    scene = (X, desc, wall_of, bay_of, frames, np.cos(np.radians(max_view_change_deg)))
    for i in range(n_images):
        for j in range(i + 1, n_images):
            pairs, labels = _descriptor_matches(seen[i], seen[j], centres[i], centres[j], *scene)
            if not len(pairs):
                continue
            kinds, counts = np.unique(labels, axis=0, return_counts=True)
            if counts.max() < 30:
                continue
            pairs = pairs[(labels == kinds[np.argmax(counts)]).all(1)]
            geoms[(i, j)] = TwoViewGeometry(3, _with_wrong(pairs, keypoints[i], keypoints[j], outliers, rng))
    prior = np.array([focal_prior, focal_prior, WIDTH / 2, HEIGHT / 2, 0, 0, 0, 0], float)
    return SfmInput(keypoints, np.zeros(n_images, int), [2], prior[None], geoms), Rs, ts


def _descriptor_matches(seen_i: dict, seen_j: dict, centre_i, centre_j, X, desc, wall_of, bay_of, frames,
                        min_cos):
    """Keypoint pairs (m, 2) of points with the same descriptor that each image sees once and from
    directions (in the points' wall frames) within ``arccos(min_cos)``, and each match's explanation
    (m, 3): (-1, 0, 0) for the same point, else (walls turned, bays shifted, wall in image i)."""
    pi, pj = np.fromiter(seen_i, np.int64), np.fromiter(seen_j, np.int64)
    di, dj = desc[pi], desc[pj]
    ui, ci = np.unique(di, return_counts=True)
    uj, cj = np.unique(dj, return_counts=True)
    once = np.intersect1d(ui[ci == 1], uj[cj == 1])
    in_i, in_j = np.isin(di, once), np.isin(dj, once)
    a = pi[in_i][np.argsort(di[in_i])]
    b = pj[in_j][np.argsort(dj[in_j])]
    ray_a = np.einsum("nij,nj->ni", frames[wall_of[a]], X[a] - centre_i)
    ray_b = np.einsum("nij,nj->ni", frames[wall_of[b]], X[b] - centre_j)
    cos = (ray_a * ray_b).sum(1) / np.linalg.norm(ray_a, axis=1) / np.linalg.norm(ray_b, axis=1)
    a, b = a[cos > min_cos], b[cos > min_cos]
    same = a == b
    labels = np.stack([np.where(same, -1, (wall_of[b] - wall_of[a]) % 4), np.where(same, 0, bay_of[b] - bay_of[a]),
                       np.where(same, 0, wall_of[a])], 1)
    pairs = np.stack([[seen_i[int(p)] for p in a], [seen_j[int(p)] for p in b]], 1).reshape(-1, 2)
    return pairs, labels
