"""Robust multi-view triangulation of tracks, compiled (Numba): one loop over ragged tracks.

Each track's registered observations are given by image, normalised coordinates (x/z, y/z) and
pixel; poses are COLMAP's ``cam_from_world`` (x = K(RX + t)), intrinsics ``recon.camera.projection``'s
unified parameters. Every hypothesis pair of a track's observations proposes the point that its
two-view DLT gives (the eigenvector of the smallest eigenvalue of the summed normal matrices AᵀA, by
Jacobi rotations); the hypothesis that the most observations agree with (reprojection error below
the threshold, positive depth), among those whose pair agrees and sees the point under at least the
minimum angle, wins (ties: the smaller mean error, clipped at 100 px; then the first). Where more
than two observations agree, the multi-view DLT on them refines it, kept if they all still agree.
A track gets its point if at least two observations agree with it under the minimum angle.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from recon.sfm.ba_kernels import error_and_depth

MAX_PAIRS = 64  # hypotheses per track beyond which a fixed random subset of its pairs is tried


def hypothesis_pairs(n: int) -> np.ndarray:
    """The (a < b) observation pairs of a track of n observations tried when there are more than
    ``MAX_PAIRS``: a fixed subset (for fewer, every pair, in row-major order)."""
    a, b = np.triu_indices(n, 1)
    pairs = np.stack([a, b], axis=1)
    return pairs[np.random.default_rng(n).choice(len(pairs), MAX_PAIRS, replace=False)]


@njit(cache=True, error_model="numpy")
def smallest_eigenvector(N: np.ndarray) -> np.ndarray:
    """Unit eigenvector of the smallest eigenvalue of a symmetric 4×4 matrix (cyclic Jacobi)."""
    A = N.copy()
    V = np.eye(4)
    scale = 0.0
    for i in range(4):
        for j in range(4):
            scale += A[i, j] * A[i, j]
    for _ in range(50):
        off = 0.0
        for p in range(3):
            for q in range(p + 1, 4):
                off += A[p, q] * A[p, q]
        if off <= 1e-36 * scale:
            break
        for p in range(3):
            for q in range(p + 1, 4):
                apq = A[p, q]
                if apq == 0.0:
                    continue
                theta = (A[q, q] - A[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(4):  # A J, then Jᵀ (A J), and V J
                    akp, akq = A[k, p], A[k, q]
                    A[k, p], A[k, q] = c * akp - s * akq, s * akp + c * akq
                for k in range(4):
                    apk, aqk = A[p, k], A[q, k]
                    A[p, k], A[q, k] = c * apk - s * aqk, s * apk + c * aqk
                for k in range(4):
                    vkp, vkq = V[k, p], V[k, q]
                    V[k, p], V[k, q] = c * vkp - s * vkq, s * vkp + c * vkq
    best = 0
    for i in range(1, 4):
        if A[i, i] < A[best, best]:
            best = i
    return V[:, best].copy()


@njit(cache=True, error_model="numpy")
def _angle_deg(X, c1, c2):
    """Angle (degrees) at X between the rays from centres c1 and c2."""
    d = 0.0
    n1 = 0.0
    n2 = 0.0
    for k in range(3):
        r1, r2 = X[k] - c1[k], X[k] - c2[k]
        d += r1 * r2
        n1 += r1 * r1
        n2 += r2 * r2
    cos = d / max(math.sqrt(n1) * math.sqrt(n2), 1e-12)
    return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


@njit(cache=True, error_model="numpy")
def _point(v):
    """Euclidean point of a homogeneous one (w of magnitude below 1e-12 replaced by 1e-12)."""
    w = v[3] if abs(v[3]) >= 1e-12 else 1e-12
    return v[:3] / w


@njit(cache=True, error_model="numpy")
def triangulate_tracks(first, counts, images, uv, pixels, cameras, R_of, t_of, unified, anchored,
                       pool, pool_start, max_error, min_angle_deg):
    """Triangulate tracks whose observations lie at ``first[k]:first[k] + counts[k]`` of the
    per-observation arrays ``images`` (image index), ``uv`` (normalised), ``pixels`` and ``cameras``
    (camera index into ``unified``); ``R_of``, ``t_of``: poses by image index. Hypotheses: with
    ``anchored``, the pairs of the first observation with each other; else every pair, or for a
    track of length L whose pairs exceed ``MAX_PAIRS``, ``pool[pool_start[L]:pool_start[L] + MAX_PAIRS]``.
    Returns the points (T, 3), per observation whether it agrees with its track's point, and per
    track whether it got one (tracks of fewer than two observations do not)."""
    n_t = len(first)
    points = np.zeros((n_t, 3))
    keep = np.zeros(n_t, np.bool_)
    good = np.zeros(len(images), np.bool_)
    longest = 2
    for k in range(n_t):
        longest = max(longest, counts[k])
    normal = np.zeros((longest, 4, 4))
    centre = np.zeros((longest, 3))
    inlier = np.zeros(longest, np.bool_)
    use = np.zeros(longest, np.bool_)
    row1, row2 = np.empty(4), np.empty(4)  # an observation's two DLT rows
    for k in range(n_t):
        L, f = counts[k], first[k]
        if L < 2:
            continue
        for l in range(L):
            img = images[f + l]
            R, t = R_of[img], t_of[img]
            for i in range(3):
                centre[l, i] = -(R[0, i] * t[0] + R[1, i] * t[1] + R[2, i] * t[2])
            for j in range(4):
                p1 = R[0, j] if j < 3 else t[0]
                p2 = R[1, j] if j < 3 else t[1]
                p3 = R[2, j] if j < 3 else t[2]
                row1[j] = uv[f + l, 0] * p3 - p1
                row2[j] = uv[f + l, 1] * p3 - p2
            for i in range(4):
                for j in range(4):
                    normal[l, i, j] = row1[i] * row1[j] + row2[i] * row2[j]
        if anchored:
            n_pairs = L - 1
        elif L * (L - 1) // 2 <= MAX_PAIRS:
            n_pairs = L * (L - 1) // 2
        else:
            n_pairs = MAX_PAIRS
        best_score = -np.inf
        any_valid = False
        best = np.zeros(3)
        a, b = 0, 0
        for h in range(n_pairs):
            if anchored:
                a, b = 0, h + 1
            elif L * (L - 1) // 2 <= MAX_PAIRS:  # row-major: (0, 1), (0, 2), …, (1, 2), …
                if h == 0:
                    a, b = 0, 1
                elif b + 1 < L:
                    b += 1
                else:
                    a, b = a + 1, a + 2
            else:
                a, b = pool[pool_start[L] + h, 0], pool[pool_start[L] + h, 1]
            X = _point(smallest_eigenvector(normal[a] + normal[b]))
            n_in = 0
            clipped = 0.0
            for l in range(L):
                img = images[f + l]
                err, depth = error_and_depth(X, R_of[img], t_of[img], unified[cameras[f + l]], pixels[f + l])
                inlier[l] = err < max_error and depth > 0
                n_in += inlier[l]
                clipped += min(err, 100.0)
            valid = inlier[a] and inlier[b] and _angle_deg(X, centre[a], centre[b]) >= min_angle_deg
            score = n_in - 1e-3 * clipped / L if valid else -1.0
            any_valid = any_valid or valid
            if score > best_score:
                best_score = score
                best[:] = X
                use[:L] = inlier[:L]
        n_use = 0
        for l in range(L):
            n_use += use[l]
        if any_valid and n_use > 2:
            summed = np.zeros((4, 4))
            for l in range(L):
                if use[l]:
                    summed += normal[l]
            v = smallest_eigenvector(summed)
            if abs(v[3]) >= 1e-12:
                Xr = v[:3] / v[3]
                agree = True
                for l in range(L):
                    if use[l]:
                        img = images[f + l]
                        err, depth = error_and_depth(Xr, R_of[img], t_of[img], unified[cameras[f + l]], pixels[f + l])
                        if not (err < max_error and depth > 0):
                            agree = False
                            break
                if agree:
                    best[:] = Xr
        n_good = 0
        for l in range(L):
            img = images[f + l]
            err, depth = error_and_depth(best, R_of[img], t_of[img], unified[cameras[f + l]], pixels[f + l])
            good[f + l] = err < max_error and depth > 0
            n_good += good[f + l]
        widest = 0.0
        for i in range(L):
            for j in range(i + 1, L):
                if good[f + i] and good[f + j]:
                    widest = max(widest, _angle_deg(best, centre[i], centre[j]))
        if any_valid and n_good >= 2 and widest >= min_angle_deg:
            keep[k] = True
            points[k] = best
        else:
            for l in range(L):
                good[f + l] = False
    return points, good, keep
