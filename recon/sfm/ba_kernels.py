"""Compiled loops of the bundle adjuster (Numba): linearisation, normal equations, Schur complement.

The reduced camera system, the costliest loop, runs on Numba's threads (all cores unless
``NUMBA_NUM_THREADS`` says otherwise), and its result does not depend on how many there are: each
thread fills its own range of rows and every entry is summed in the same order whatever the
partition. The other loops run on one thread. Layouts (see ``recon.sfm.ba.solve``): an observation's
camera-side columns ``obs_cols[n]`` (6 pose columns, then its camera's free intrinsics) index the
reduced camera system, with ``n_c`` a discarded slot for fixed ones; ``obs_pt[n]`` is its variable
point or -1. Projection is ``recon.camera.projection``'s unified model; residuals are pixels,
weighted by √w of the Cauchy loss (IRLS).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, error_model="numpy")
def _project_one(X0, X1, X2, P):
    """Pixel (x, y) of a camera-frame point through unified parameters ``P`` (8,)."""
    iz = 1.0 / X2
    u, v = X0 * iz, X1 * iz
    uu, vv, uv = u * u, v * v, u * v
    r2 = uu + vv
    radial = 1.0 + P[4] * r2 + P[5] * r2 * r2
    du = u * radial + 2.0 * P[6] * uv + P[7] * (r2 + 2.0 * uu)
    dv = v * radial + P[6] * (r2 + 2.0 * vv) + 2.0 * P[7] * uv
    return P[0] * du + P[2], P[1] * dv + P[3]


@njit(cache=True, error_model="numpy")
def error_and_depth(X, R, t, P, pixel):
    """Reprojection error (px) and depth of world point X (3,) in a camera R (3, 3), t (3,), P (8,)
    observing it at ``pixel`` (a point at or behind the camera plane is projected from (1e-9, 1e-9,
    1e-9), as ``recon.sfm.mapper`` does)."""
    x0 = R[0, 0] * X[0] + R[0, 1] * X[1] + R[0, 2] * X[2] + t[0]
    x1 = R[1, 0] * X[0] + R[1, 1] * X[1] + R[1, 2] * X[2] + t[1]
    x2 = R[2, 0] * X[0] + R[2, 1] * X[1] + R[2, 2] * X[2] + t[2]
    if x2 > 1e-9:
        u, v = _project_one(x0, x1, x2, P)
    else:
        u, v = _project_one(1e-9, 1e-9, 1e-9, P)
    ex, ey = u - pixel[0], v - pixel[1]
    return np.sqrt(ex * ex + ey * ey), x2


@njit(cache=True, error_model="numpy")
def reprojection_errors(R, t, points, unified, obs_image, obs_point, obs_xy, image_camera):
    """Per observation, ``error_and_depth``: (n,) errors and (n,) depths."""
    n = len(obs_image)
    errors, depths = np.empty(n), np.empty(n)
    for k in range(n):
        i = obs_image[k]
        errors[k], depths[k] = error_and_depth(points[obs_point[k]], R[i], t[i], unified[image_camera[i]], obs_xy[k])
    return errors, depths


@njit(cache=True, error_model="numpy")
def cauchy_cost(R, t, points, unified, obs_image, obs_point, obs_xy, image_camera, s2):
    """Σ s² log(1 + ‖r‖²/s²) over all observations."""
    total = 0.0
    for n in range(len(obs_image)):
        i, p = obs_image[n], obs_point[n]
        X = points[p]
        X0 = R[i, 0, 0] * X[0] + R[i, 0, 1] * X[1] + R[i, 0, 2] * X[2] + t[i, 0]
        X1 = R[i, 1, 0] * X[0] + R[i, 1, 1] * X[1] + R[i, 1, 2] * X[2] + t[i, 1]
        X2 = R[i, 2, 0] * X[0] + R[i, 2, 1] * X[1] + R[i, 2, 2] * X[2] + t[i, 2]
        x, y = _project_one(X0, X1, X2, unified[image_camera[i]])
        ex, ey = x - obs_xy[n, 0], y - obs_xy[n, 1]
        total += s2 * np.log1p((ex * ex + ey * ey) / s2)
    return total


@njit(cache=True, error_model="numpy")
def linearize(R, t, points, unified, maps, obs_image, obs_point, obs_xy, image_camera, pose_variable, s2,
              r, Jc, Jp):
    """Weighted residuals ``r`` (N, 2), camera-side Jacobians ``Jc`` (N, 2, 6 + k) — rotation δθ,
    translation, then the free intrinsics through ``maps`` (n_cameras, 8, k) — and point Jacobians
    ``Jp`` (N, 2, 3), written in place; returns the Cauchy cost."""
    k = maps.shape[2]
    total = 0.0
    for n in range(len(obs_image)):
        i, c = obs_image[n], image_camera[obs_image[n]]
        X = points[obs_point[n]]
        X0 = R[i, 0, 0] * X[0] + R[i, 0, 1] * X[1] + R[i, 0, 2] * X[2] + t[i, 0]
        X1 = R[i, 1, 0] * X[0] + R[i, 1, 1] * X[1] + R[i, 1, 2] * X[2] + t[i, 1]
        X2 = R[i, 2, 0] * X[0] + R[i, 2, 1] * X[1] + R[i, 2, 2] * X[2] + t[i, 2]
        P = unified[c]
        fx, fy, k1, k2, p1, p2 = P[0], P[1], P[4], P[5], P[6], P[7]
        iz = 1.0 / X2
        u, v = X0 * iz, X1 * iz
        uu, vv, uv = u * u, v * v, u * v
        r2 = uu + vv
        radial = 1.0 + k1 * r2 + k2 * r2 * r2
        du = u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * uu)
        dv = v * radial + p1 * (r2 + 2.0 * vv) + 2.0 * p2 * uv
        ex, ey = fx * du + P[2] - obs_xy[n, 0], fy * dv + P[3] - obs_xy[n, 1]
        e2 = ex * ex + ey * ey
        total += s2 * np.log1p(e2 / s2)
        w = np.sqrt(1.0 / (1.0 + e2 / s2))
        r[n, 0], r[n, 1] = w * ex, w * ey
        drad = k1 + 2.0 * k2 * r2
        a = radial + 2.0 * u * u * drad + 2.0 * p1 * v + 6.0 * p2 * u
        b = 2.0 * u * v * drad + 2.0 * p1 * u + 2.0 * p2 * v
        cc = 2.0 * v * u * drad + 2.0 * p1 * u + 2.0 * p2 * v
        d = radial + 2.0 * v * v * drad + 6.0 * p1 * v + 2.0 * p2 * u
        fxz, fyz = fx * iz, fy * iz
        for row in range(2):
            if row == 0:  # the row of ∂pixel/∂X_cam
                j0, j1, j2 = fxz * a, fxz * b, -fxz * (a * u + b * v)
            else:
                j0, j1, j2 = fyz * cc, fyz * d, -fyz * (cc * u + d * v)
            if pose_variable[i]:
                # J_X @ -[Xc]x: the rotation columns, then the translation ones
                Jc[n, row, 0] = w * (X1 * j2 - X2 * j1)
                Jc[n, row, 1] = w * (X2 * j0 - X0 * j2)
                Jc[n, row, 2] = w * (X0 * j1 - X1 * j0)
                Jc[n, row, 3], Jc[n, row, 4], Jc[n, row, 5] = w * j0, w * j1, w * j2
            else:
                for col in range(6):
                    Jc[n, row, col] = 0.0
            for col in range(3):
                Jp[n, row, col] = w * (j0 * R[i, 0, col] + j1 * R[i, 1, col] + j2 * R[i, 2, col])
        # ∂pixel/∂(fx, fy, cx, cy, k1, k2, p1, p2), through the camera's free-parameter map
        for col in range(k):
            m = maps[c, :, col]
            Jc[n, 0, 6 + col] = w * (du * m[0] + m[2] + fx * u * r2 * (m[4] + r2 * m[5])
                                     + fx * 2.0 * uv * m[6] + fx * (r2 + 2.0 * uu) * m[7])
            Jc[n, 1, 6 + col] = w * (dv * m[1] + m[3] + fy * v * r2 * (m[4] + r2 * m[5])
                                     + fy * (r2 + 2.0 * vv) * m[6] + fy * 2.0 * uv * m[7])
    return total


@njit(cache=True)
def normal_equations(Jc, Jp, r, obs_cols, obs_pt, image_obs, image_starts, point_obs, point_starts,
                     U, g_c, V, g_p, Wt):
    """Into U (n_c+1)², g_c (n_c+1,), V (n_p, 3, 3), g_p (n_p, 3) and Wᵀ = Jpᵀ Jc per observation
    (N, 3, d; zero for fixed points), overwriting them. ``image_obs[image_starts[i]:image_starts[i + 1]]``
    are image i's observations (all with the same columns), summed per image first; likewise
    ``point_obs`` per variable point."""
    d = Jc.shape[2]
    n_c = len(g_c) - 1
    n_img = len(image_starts) - 1
    U_img = np.zeros((n_img, d, d))
    g_img = np.zeros((n_img, d))
    for i in range(n_img):
        for x in range(image_starts[i], image_starts[i + 1]):
            n = image_obs[x]
            for a in range(d):
                if obs_cols[n, a] == n_c:
                    continue
                g_img[i, a] += Jc[n, 0, a] * r[n, 0] + Jc[n, 1, a] * r[n, 1]
                for b in range(d):
                    U_img[i, a, b] += Jc[n, 0, a] * Jc[n, 0, b] + Jc[n, 1, a] * Jc[n, 1, b]
            if obs_pt[n] < 0:
                Wt[n] = 0.0
    U[:] = 0.0
    g_c[:] = 0.0
    for i in range(n_img):
        if image_starts[i] == image_starts[i + 1]:
            continue
        cols = obs_cols[image_obs[image_starts[i]]]
        for a in range(d):
            if cols[a] == n_c:
                continue
            g_c[cols[a]] += g_img[i, a]
            for b in range(d):
                U[cols[a], cols[b]] += U_img[i, a, b]
    for p in range(len(V)):
        V[p] = 0.0
        g_p[p] = 0.0
        for x in range(point_starts[p], point_starts[p + 1]):
            n = point_obs[x]
            for a in range(3):
                g_p[p, a] += Jp[n, 0, a] * r[n, 0] + Jp[n, 1, a] * r[n, 1]
                for b in range(3):
                    V[p, a, b] += Jp[n, 0, a] * Jp[n, 0, b] + Jp[n, 1, a] * Jp[n, 1, b]
                for b in range(d):
                    Wt[n, a, b] = Jp[n, 0, a] * Jc[n, 0, b] + Jp[n, 1, a] * Jc[n, 1, b]


@njit(cache=True)
def _damped_inverse(V, lam, out):
    """out ← inverse of V + λ·diag(max(diag V, 1e-9)) (3×3, by cofactors)."""
    a, b, c = V[0, 0] + lam * max(V[0, 0], 1e-9), V[0, 1], V[0, 2]
    d, e, f = V[1, 0], V[1, 1] + lam * max(V[1, 1], 1e-9), V[1, 2]
    g, h, i = V[2, 0], V[2, 1], V[2, 2] + lam * max(V[2, 2], 1e-9)
    c00, c01, c02 = e * i - f * h, c * h - b * i, b * f - c * e
    c10, c11, c12 = f * g - d * i, a * i - c * g, c * d - a * f
    c20, c21, c22 = d * h - e * g, b * g - a * h, a * e - b * d
    det = a * c00 + b * c10 + c * c20
    out[0, 0], out[0, 1], out[0, 2] = c00 / det, c01 / det, c02 / det
    out[1, 0], out[1, 1], out[1, 2] = c10 / det, c11 / det, c12 / det
    out[2, 0], out[2, 1], out[2, 2] = c20 / det, c21 / det, c22 / det


@njit(cache=True)
def _subtract_symmetric(S, r, c, v):
    """S −= v at (r, c) and (c, r) of a symmetric matrix of which only the upper triangle is kept."""
    if r < c:
        S[r, c] -= v
    elif r > c:
        S[c, r] -= v
    else:
        S[r, r] -= 2.0 * v


@njit(cache=True, parallel=True)
def _complete_symmetric(S, U, lam, block=64):
    """S ← S + U + λ·diag(max(diag U, 1e-9)) on the upper triangle, then the lower one mirrored
    (in tiles, to stay in cache)."""
    n = len(S)
    for a in prange(n):
        for b in range(a, n):
            S[a, b] += U[a, b]
        S[a, a] += lam * max(U[a, a], 1e-9)
    for tile in prange((n + block - 1) // block):
        a0 = tile * block
        for b0 in range(a0, n, block):
            for a in range(a0, min(a0 + block, n)):
                for b in range(max(b0, a + 1), min(b0 + block, n)):
                    S[b, a] = S[a, b]


@njit(cache=True)
def row_work(obs_cols, point_obs, point_starts, n_c):
    """``reduced_system``'s work in a row of S (in pose blocks of 6 × 6; the last entry: the intrinsics
    rows'), to balance its threads: per first column of a variable image's pose, one per observation
    and one per pair x ≤ y of a point's observations whose lower pose column it is."""
    work = np.zeros(n_c + 1)
    for p in range(len(point_starts) - 1):
        for x in range(point_starts[p], point_starts[p + 1]):
            cols = obs_cols[point_obs[x]]
            if len(cols) > 6 and cols[6] < n_c:
                work[n_c] += 1.0
            px = cols[0]
            if px == n_c:
                continue
            work[px] += 1.0
            for y in range(point_starts[p], point_starts[p + 1]):
                py = obs_cols[point_obs[y], 0]
                if py != n_c and (py > px or (py == px and y >= x)):
                    work[px] += 1.0
    return work


def row_bounds(obs_cols, point_obs, point_starts, n_pose: int, n_c: int, parts: int) -> np.ndarray:
    """Rows [bounds[k], bounds[k + 1]) of S's pose columns for ``parts`` threads, cut at pose blocks
    where the cumulative ``row_work`` reaches each k/parts of the total; the last thread also fills the
    intrinsics rows (from ``n_pose``). Any cut gives the same S."""
    if parts <= 1 or n_pose == 0:
        return np.array([0, n_pose], np.int64)
    work = row_work(obs_cols, point_obs, point_starts, n_c)
    cumulative = np.cumsum(work[:n_pose:6])
    total = cumulative[-1] + work[n_c]
    cuts = np.searchsorted(cumulative, total * np.arange(1, parts) / parts) * 6
    return np.unique(np.r_[0, np.minimum(cuts, n_pose), n_pose]).astype(np.int64)


@njit(cache=True, parallel=True)
def reduced_system(U, g_c, V, g_p, Wt, obs_cols, point_obs, point_starts, lam, bounds, S, rhs, Vinv):
    """Into S (n_c, n_c), rhs (n_c,) and Vinv (n_p, 3, 3), overwriting them: the damped reduced
    camera system S dc = rhs, S = U + λD − Σ_p W_p V_p⁻¹ W_pᵀ, rhs = −(g_c − Σ_p W_p V_p⁻¹ g_p),
    and V_p⁻¹ (damped). ``point_obs[point_starts[p]:point_starts[p + 1]]`` are point p's observations.

    Only S's upper triangle is formed, and mirrored at the end. An observation's columns are two
    runs: its pose (6, absent when fixed) and its camera's free intrinsics, which come after every
    pose column (from ``bounds[-1]``). Thread k fills the pose rows [bounds[k], bounds[k + 1])
    (``row_bounds``), going through the points seen in them; the last also the intrinsics rows."""
    n_p, n_c = len(V), len(S)
    for p in prange(n_p):
        _damped_inverse(V[p], lam, Vinv[p])
    full_rhs = np.empty(len(g_c))  # n_c + 1: the last is the discarded slot of fixed columns
    parts = len(bounds) - 1
    for part in prange(parts):
        _pose_rows(g_c, g_p, Wt, obs_cols, point_obs, point_starts, Vinv, bounds[part], bounds[part + 1],
                   S, full_rhs)
        if part == parts - 1:
            _intrinsics_rows(g_c, g_p, Wt, obs_cols, point_obs, point_starts, Vinv, bounds[-1], S, full_rhs)
    _complete_symmetric(S, U, lam)
    rhs[:] = full_rhs[:n_c]


@njit(cache=True)
def _gather(Wt, obs_cols, point_obs, start, stop, n_c, W, pose, intr, n_intr):
    """A point's observations that touch S (a variable pose or free intrinsics): their Wᵀ blocks into
    ``W``, first pose column (or -1), first intrinsics column and number; returns how many."""
    d = Wt.shape[2]
    L = 0
    for x in range(start, stop):
        n = point_obs[x]
        cols = obs_cols[n]
        k = 0
        while k < d - 6 and cols[6 + k] < n_c:
            k += 1
        if cols[0] == n_c and k == 0:
            continue  # a fixed image: the observation only adds to V
        pose[L] = cols[0] if cols[0] < n_c else -1
        intr[L] = cols[6] if k else 0
        n_intr[L] = k
        W[L] = Wt[n]
        L += 1
    return L


@njit(cache=True)
def _shares_intrinsics(intr, n_intr, L):
    """Whether every one of the L observations has the same camera's free intrinsics."""
    shared = L > 0 and n_intr[0] > 0
    for x in range(1, L):
        shared = shared and intr[x] == intr[0] and n_intr[x] == n_intr[0]
    return shared


@njit(cache=True)
def _work_arrays(point_starts, d):
    L_max = 0
    for p in range(len(point_starts) - 1):
        L_max = max(L_max, point_starts[p + 1] - point_starts[p])
    return (np.empty((L_max, 3, d)), np.empty((L_max, 3, 6)), np.empty(L_max, np.int64),
            np.empty(L_max, np.int64), np.empty(L_max, np.int64))


@njit(cache=True)
def _pose_rows(g_c, g_p, Wt, obs_cols, point_obs, point_starts, Vinv, lo, hi, S, full_rhs):
    """``reduced_system``'s pose rows [lo, hi) of S's upper triangle and of the right-hand side: per
    point, with Z_x = V⁻¹ W_xᵀ over the pose columns, the block of each observation pair x ≤ y (half of
    an x = y block, which is symmetric) in the row of the lower pose column, and the pose × intrinsics
    blocks; where every observation shares one camera's intrinsics, the latter as W_yᵀ V⁻¹ Σ_x W_x
    over them (O(L), where the pairs are O(L²))."""
    n_c, d = len(S), Wt.shape[2]
    S[lo:hi] = 0.0
    for q in range(lo, hi):
        full_rhs[q] = -g_c[q]
    W, Z, pose, intr, n_intr = _work_arrays(point_starts, d)
    w, z = np.empty((3, d - 6)), np.empty((3, d - 6))  # Σ W and V⁻¹ Σ W over shared intrinsics
    for p in range(len(Vinv)):
        seen = False
        for x in range(point_starts[p], point_starts[p + 1]):
            seen = seen or lo <= obs_cols[point_obs[x], 0] < hi
        if not seen:
            continue
        Vi = Vinv[p]
        L = _gather(Wt, obs_cols, point_obs, point_starts[p], point_starts[p + 1], n_c, W, pose, intr, n_intr)
        vg0 = Vi[0, 0] * g_p[p, 0] + Vi[0, 1] * g_p[p, 1] + Vi[0, 2] * g_p[p, 2]
        vg1 = Vi[1, 0] * g_p[p, 0] + Vi[1, 1] * g_p[p, 1] + Vi[1, 2] * g_p[p, 2]
        vg2 = Vi[2, 0] * g_p[p, 0] + Vi[2, 1] * g_p[p, 1] + Vi[2, 2] * g_p[p, 2]
        for x in range(L):
            if pose[x] < 0:
                continue
            for q in range(6):
                w0, w1, w2 = W[x, 0, q], W[x, 1, q], W[x, 2, q]
                if lo <= pose[x] < hi:
                    full_rhs[pose[x] + q] += w0 * vg0 + w1 * vg1 + w2 * vg2
                Z[x, 0, q] = Vi[0, 0] * w0 + Vi[0, 1] * w1 + Vi[0, 2] * w2
                Z[x, 1, q] = Vi[1, 0] * w0 + Vi[1, 1] * w1 + Vi[1, 2] * w2
                Z[x, 2, q] = Vi[2, 0] * w0 + Vi[2, 1] * w1 + Vi[2, 2] * w2
        shared = _shares_intrinsics(intr, n_intr, L)
        if shared:
            k, c0 = n_intr[0], intr[0]
            _summed_intrinsics(W, L, Vi, k, w, z)
            for y in range(L):
                if lo <= pose[y] < hi:
                    for q in range(k):
                        for s in range(6):
                            S[pose[y] + s, c0 + q] -= z[0, q] * W[y, 0, s] + z[1, q] * W[y, 1, s] + z[2, q] * W[y, 2, s]
        for x in range(L):
            for y in range(x, L):
                h = 0.5 if x == y else 1.0  # a diagonal block is symmetric: half of it, twice
                px, py = pose[x], pose[y]
                if px >= 0 and py >= 0 and lo <= min(px, py) < hi:
                    for q in range(6):
                        z0, z1, z2 = h * Z[x, 0, q], h * Z[x, 1, q], h * Z[x, 2, q]
                        for s in range(6):
                            v = z0 * W[y, 0, s] + z1 * W[y, 1, s] + z2 * W[y, 2, s]
                            if px < py:
                                S[px + q, py + s] -= v
                            elif px > py:
                                S[py + s, px + q] -= v
                            else:
                                _subtract_symmetric(S, px + q, py + s, v)
                if shared:
                    continue
                if px >= 0 and lo <= px < hi:  # pose x × intrinsics y: Z_x W_y
                    for q in range(6):
                        for s in range(n_intr[y]):
                            S[px + q, intr[y] + s] -= h * (Z[x, 0, q] * W[y, 0, 6 + s] + Z[x, 1, q] * W[y, 1, 6 + s]
                                                           + Z[x, 2, q] * W[y, 2, 6 + s])
                if py >= 0 and lo <= py < hi:  # pose y × intrinsics x: (V⁻¹ W_x)ᵀ W_y = W_xᵀ Z_y
                    for q in range(n_intr[x]):
                        for s in range(6):
                            S[py + s, intr[x] + q] -= h * (W[x, 0, 6 + q] * Z[y, 0, s] + W[x, 1, 6 + q] * Z[y, 1, s]
                                                           + W[x, 2, 6 + q] * Z[y, 2, s])


@njit(cache=True)
def _summed_intrinsics(W, L, Vi, k, w, z):
    """w = Σ_x W_x and z = V⁻¹ w over the first k intrinsics columns of the L observations."""
    for q in range(k):
        w0 = w1 = w2 = 0.0
        for x in range(L):
            w0 += W[x, 0, 6 + q]
            w1 += W[x, 1, 6 + q]
            w2 += W[x, 2, 6 + q]
        w[0, q], w[1, q], w[2, q] = w0, w1, w2
        z[0, q] = Vi[0, 0] * w0 + Vi[0, 1] * w1 + Vi[0, 2] * w2
        z[1, q] = Vi[1, 0] * w0 + Vi[1, 1] * w1 + Vi[1, 2] * w2
        z[2, q] = Vi[2, 0] * w0 + Vi[2, 1] * w1 + Vi[2, 2] * w2


@njit(cache=True)
def _intrinsics_rows(g_c, g_p, Wt, obs_cols, point_obs, point_starts, Vinv, n_pose, S, full_rhs):
    """``reduced_system``'s intrinsics rows (from ``n_pose``) of S's upper triangle and of the
    right-hand side: per point, the intrinsics × intrinsics blocks of its observation pairs, or where
    every observation shares one camera's, (Σ_x W_x)ᵀ V⁻¹ Σ_y W_y over them."""
    n_c, d = len(S), Wt.shape[2]
    S[n_pose:] = 0.0
    for q in range(n_pose, n_c):
        full_rhs[q] = -g_c[q]
    if n_pose == n_c:
        return
    W, Z, pose, intr, n_intr = _work_arrays(point_starts, d)
    w, z = np.empty((3, d - 6)), np.empty((3, d - 6))  # Σ W and V⁻¹ Σ W over shared intrinsics
    for p in range(len(Vinv)):
        L = _gather(Wt, obs_cols, point_obs, point_starts[p], point_starts[p + 1], n_c, W, pose, intr, n_intr)
        Vi = Vinv[p]
        vg0 = Vi[0, 0] * g_p[p, 0] + Vi[0, 1] * g_p[p, 1] + Vi[0, 2] * g_p[p, 2]
        vg1 = Vi[1, 0] * g_p[p, 0] + Vi[1, 1] * g_p[p, 1] + Vi[1, 2] * g_p[p, 2]
        vg2 = Vi[2, 0] * g_p[p, 0] + Vi[2, 1] * g_p[p, 1] + Vi[2, 2] * g_p[p, 2]
        for x in range(L):
            for q in range(n_intr[x]):
                full_rhs[intr[x] + q] += W[x, 0, 6 + q] * vg0 + W[x, 1, 6 + q] * vg1 + W[x, 2, 6 + q] * vg2
        if _shares_intrinsics(intr, n_intr, L):
            k, c0 = n_intr[0], intr[0]
            _summed_intrinsics(W, L, Vi, k, w, z)
            for q in range(k):
                for s in range(q, k):
                    S[c0 + q, c0 + s] -= z[0, q] * w[0, s] + z[1, q] * w[1, s] + z[2, q] * w[2, s]
            continue
        for x in range(L):
            for q in range(n_intr[x]):
                w0, w1, w2 = W[x, 0, 6 + q], W[x, 1, 6 + q], W[x, 2, 6 + q]
                z[0, q] = Vi[0, 0] * w0 + Vi[0, 1] * w1 + Vi[0, 2] * w2
                z[1, q] = Vi[1, 0] * w0 + Vi[1, 1] * w1 + Vi[1, 2] * w2
                z[2, q] = Vi[2, 0] * w0 + Vi[2, 1] * w1 + Vi[2, 2] * w2
            for y in range(x, L):
                h = 0.5 if x == y else 1.0
                for q in range(n_intr[x]):
                    for s in range(n_intr[y]):
                        _subtract_symmetric(S, intr[x] + q, intr[y] + s, h * (
                            z[0, q] * W[y, 0, 6 + s] + z[1, q] * W[y, 1, 6 + s] + z[2, q] * W[y, 2, 6 + s]))


@njit(cache=True)
def point_steps(Vinv, g_p, Wt, dc_full, obs_cols, point_obs, point_starts):
    """Back-substitution: dp_p = V_p⁻¹ (−g_p − Σ W_p dc)."""
    n_p, d = len(Vinv), Wt.shape[2]
    dp = np.empty((n_p, 3))
    for p in range(n_p):
        rhs = np.empty(3)
        for s in range(3):
            rhs[s] = -g_p[p, s]
        for x in range(point_starts[p], point_starts[p + 1]):
            n = point_obs[x]
            for s in range(3):
                acc = 0.0
                for q in range(d):
                    acc += Wt[n, s, q] * dc_full[obs_cols[n, q]]
                rhs[s] -= acc
        for s in range(3):
            dp[p, s] = Vinv[p, s, 0] * rhs[0] + Vinv[p, s, 1] * rhs[1] + Vinv[p, s, 2] * rhs[2]
    return dp
