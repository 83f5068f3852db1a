"""Compiled loops of the bundle adjuster (Numba): linearisation, normal equations, Schur complement.

Every loop runs over observations or points in a fixed order, single-threaded, so results do not
depend on thread counts. Layouts (see ``recon.sfm.ba.solve``): an observation's camera-side columns
``obs_cols[n]`` (6 pose columns, then its camera's free intrinsics) index the reduced camera system,
with ``n_c`` a discarded slot for fixed ones; ``obs_pt[n]`` is its variable point or -1. Projection
is ``recon.camera.projection``'s unified model; residuals are pixels, weighted by √w of the Cauchy
loss (IRLS).
"""

from __future__ import annotations

import numpy as np
from numba import njit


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
    JX = np.empty((2, 3))
    JP = np.empty((2, 8))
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
        JX[0, 0], JX[0, 1], JX[0, 2] = fxz * a, fxz * b, -fxz * (a * u + b * v)
        JX[1, 0], JX[1, 1], JX[1, 2] = fyz * cc, fyz * d, -fyz * (cc * u + d * v)
        for row in range(2):
            j0, j1, j2 = JX[row, 0], JX[row, 1], JX[row, 2]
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
        if k:
            JP[0, 0], JP[1, 0] = du, 0.0
            JP[0, 1], JP[1, 1] = 0.0, dv
            JP[0, 2], JP[1, 2] = 1.0, 0.0
            JP[0, 3], JP[1, 3] = 0.0, 1.0
            JP[0, 4], JP[1, 4] = fx * u * r2, fy * v * r2
            JP[0, 5], JP[1, 5] = fx * u * r2 * r2, fy * v * r2 * r2
            JP[0, 6], JP[1, 6] = fx * 2.0 * uv, fy * (r2 + 2.0 * vv)
            JP[0, 7], JP[1, 7] = fx * (r2 + 2.0 * uu), fy * 2.0 * uv
            for row in range(2):
                for col in range(k):
                    s = 0.0
                    for q in range(8):
                        s += JP[row, q] * maps[c, q, col]
                    Jc[n, row, 6 + col] = w * s
    return total


@njit(cache=True)
def normal_equations(Jc, Jp, r, obs_cols, obs_pt, U, g_c, V, g_p, Wt):
    """Into U (n_c+1)², g_c (n_c+1,), V (n_p, 3, 3), g_p (n_p, 3) and Wᵀ = Jpᵀ Jc per observation
    (N, 3, d; zero for fixed points), overwriting them."""
    N, d = Jc.shape[0], Jc.shape[2]
    n_c = len(g_c) - 1
    U[:] = 0.0
    g_c[:] = 0.0
    V[:] = 0.0
    g_p[:] = 0.0
    for n in range(N):
        cols = obs_cols[n]
        for a in range(d):
            ca = cols[a]
            if ca == n_c:
                continue
            g_c[ca] += Jc[n, 0, a] * r[n, 0] + Jc[n, 1, a] * r[n, 1]
            for b in range(d):
                U[ca, cols[b]] += Jc[n, 0, a] * Jc[n, 0, b] + Jc[n, 1, a] * Jc[n, 1, b]
        p = obs_pt[n]
        if p < 0:
            Wt[n] = 0.0
            continue
        for a in range(3):
            g_p[p, a] += Jp[n, 0, a] * r[n, 0] + Jp[n, 1, a] * r[n, 1]
            for b in range(3):
                V[p, a, b] += Jp[n, 0, a] * Jp[n, 0, b] + Jp[n, 1, a] * Jp[n, 1, b]
            for b in range(d):
                Wt[n, a, b] = Jp[n, 0, a] * Jc[n, 0, b] + Jp[n, 1, a] * Jc[n, 1, b]


@njit(cache=True)
def _damped_inverse(V, lam):
    """Inverse of V + λ·diag(max(diag V, 1e-9)) (3×3, by cofactors)."""
    M = V.copy()
    for q in range(3):
        M[q, q] += lam * max(V[q, q], 1e-9)
    a, b, c = M[0, 0], M[0, 1], M[0, 2]
    d, e, f = M[1, 0], M[1, 1], M[1, 2]
    g, h, i = M[2, 0], M[2, 1], M[2, 2]
    out = np.empty((3, 3))
    out[0, 0], out[0, 1], out[0, 2] = e * i - f * h, c * h - b * i, b * f - c * e
    out[1, 0], out[1, 1], out[1, 2] = f * g - d * i, a * i - c * g, c * d - a * f
    out[2, 0], out[2, 1], out[2, 2] = d * h - e * g, b * g - a * h, a * e - b * d
    det = a * out[0, 0] + b * out[1, 0] + c * out[2, 0]
    return out / det


@njit(cache=True)
def _subtract_symmetric(S, r, c, v):
    """S −= v at (r, c) and (c, r) of a symmetric matrix of which only the upper triangle is kept."""
    if r < c:
        S[r, c] -= v
    elif r > c:
        S[c, r] -= v
    else:
        S[r, r] -= 2.0 * v


@njit(cache=True)
def _shared_intrinsics_coupling(S, Z, W, pose, L, intr, k):
    """A point's coupling terms of the intrinsics columns ``intr .. intr + k`` that all its ``L``
    observations share, into the upper triangle of ``S``: with z = Σ_x Z_x and w = Σ_y W_y over the
    intrinsics columns, the block pose_y × intr gets (zᵀ W_y)ᵀ (every ordered pair at once) and
    intr × intr zᵀ w — O(L) where the pairs are O(L²)."""
    z = np.zeros((3, k))
    w = np.zeros((3, k))
    for x in range(L):
        for a in range(3):
            for q in range(k):
                z[a, q] += Z[x, a, 6 + q]
                w[a, q] += W[x, a, 6 + q]
    for q in range(k):
        for s in range(k):
            zw = z[0, q] * w[0, s] + z[1, q] * w[1, s] + z[2, q] * w[2, s]
            _subtract_symmetric(S, intr + q, intr + s, 0.5 * zw)
        for y in range(L):
            if pose[y] < 0:
                continue
            for s in range(6):
                S[pose[y] + s, intr + q] -= z[0, q] * W[y, 0, s] + z[1, q] * W[y, 1, s] + z[2, q] * W[y, 2, s]


@njit(cache=True)
def _complete_symmetric(S, U, lam, block=64):
    """S ← S + U + λ·diag(max(diag U, 1e-9)) on the upper triangle, then the lower one mirrored
    (in tiles, to stay in cache)."""
    n = len(S)
    for a in range(n):
        for b in range(a, n):
            S[a, b] += U[a, b]
        S[a, a] += lam * max(U[a, a], 1e-9)
    for a0 in range(0, n, block):
        for b0 in range(a0, n, block):
            for a in range(a0, min(a0 + block, n)):
                for b in range(max(b0, a + 1), min(b0 + block, n)):
                    S[b, a] = S[a, b]


@njit(cache=True)
def reduced_system(U, g_c, V, g_p, Wt, obs_cols, point_obs, point_starts, lam, S, rhs, Vinv):
    """Into S (n_c, n_c), rhs (n_c,) and Vinv (n_p, 3, 3), overwriting them: the damped reduced
    camera system S dc = rhs, S = U + λD − Σ_p W_p V_p⁻¹ W_pᵀ, rhs = −(g_c − Σ_p W_p V_p⁻¹ g_p),
    and V_p⁻¹ (damped). ``point_obs[point_starts[p]:point_starts[p + 1]]`` are point p's observations.

    Per point, only the blocks of observation pairs x ≤ y are formed (half of each x = y block,
    which is symmetric), and only into S's upper triangle, mirrored at the end. An observation's
    columns are two runs: its pose (6, absent when fixed) and its camera's free intrinsics, which
    come after every pose column."""
    n_p, d, n_c = len(V), Wt.shape[2], len(S)
    k_max = d - 6
    S[:] = 0.0
    full_rhs = -g_c  # n_c + 1: the last is the discarded slot of fixed columns
    L_max = 0
    for p in range(n_p):
        L_max = max(L_max, point_starts[p + 1] - point_starts[p])
    Z = np.empty((L_max, 3, d))
    W = np.empty((L_max, 3, d))
    pose = np.empty(L_max, np.int64)  # first pose column, or -1
    intr = np.empty(L_max, np.int64)  # first intrinsics column
    n_intr = np.empty(L_max, np.int64)
    for p in range(n_p):
        Vi = _damped_inverse(V[p], lam)
        Vinv[p] = Vi
        vg0 = Vi[0, 0] * g_p[p, 0] + Vi[0, 1] * g_p[p, 1] + Vi[0, 2] * g_p[p, 2]
        vg1 = Vi[1, 0] * g_p[p, 0] + Vi[1, 1] * g_p[p, 1] + Vi[1, 2] * g_p[p, 2]
        vg2 = Vi[2, 0] * g_p[p, 0] + Vi[2, 1] * g_p[p, 1] + Vi[2, 2] * g_p[p, 2]
        L = 0
        for x in range(point_starts[p], point_starts[p + 1]):
            n = point_obs[x]
            cols = obs_cols[n]
            k = 0
            while k < k_max and cols[6 + k] < n_c:
                k += 1
            if cols[0] == n_c and k == 0:
                continue  # a fixed image: the observation only adds to V
            pose[L] = cols[0] if cols[0] < n_c else -1
            intr[L] = cols[6] if k else 0
            n_intr[L] = k
            for q in range(d):
                w0, w1, w2 = Wt[n, 0, q], Wt[n, 1, q], Wt[n, 2, q]
                W[L, 0, q], W[L, 1, q], W[L, 2, q] = w0, w1, w2
                full_rhs[cols[q]] += w0 * vg0 + w1 * vg1 + w2 * vg2
                Z[L, 0, q] = Vi[0, 0] * w0 + Vi[0, 1] * w1 + Vi[0, 2] * w2
                Z[L, 1, q] = Vi[1, 0] * w0 + Vi[1, 1] * w1 + Vi[1, 2] * w2
                Z[L, 2, q] = Vi[2, 0] * w0 + Vi[2, 1] * w1 + Vi[2, 2] * w2
            L += 1
        shared = L > 0 and n_intr[0] > 0
        for x in range(1, L):
            shared = shared and intr[x] == intr[0] and n_intr[x] == n_intr[0]
        if shared:  # one camera's intrinsics in every observation: its coupling sums over them first
            _shared_intrinsics_coupling(S, Z, W, pose, L, intr[0], n_intr[0])
        for x in range(L):
            for y in range(x, L):
                h = 0.5 if x == y else 1.0  # a diagonal block is symmetric: half of it, twice
                px, py = pose[x], pose[y]
                if px >= 0:
                    for q in range(6):
                        z0, z1, z2 = h * Z[x, 0, q], h * Z[x, 1, q], h * Z[x, 2, q]
                        if py >= 0:
                            for s in range(6):
                                v = z0 * W[y, 0, s] + z1 * W[y, 1, s] + z2 * W[y, 2, s]
                                if px < py:
                                    S[px + q, py + s] -= v
                                elif px > py:
                                    S[py + s, px + q] -= v
                                else:
                                    _subtract_symmetric(S, px + q, py + s, v)
                        if not shared:
                            for s in range(n_intr[y]):
                                S[px + q, intr[y] + s] -= (z0 * W[y, 0, 6 + s] + z1 * W[y, 1, 6 + s]
                                                           + z2 * W[y, 2, 6 + s])
                if shared:
                    continue
                for q in range(n_intr[x]):
                    z0, z1, z2 = h * Z[x, 0, 6 + q], h * Z[x, 1, 6 + q], h * Z[x, 2, 6 + q]
                    row = intr[x] + q
                    if py >= 0:
                        for s in range(6):
                            S[py + s, row] -= z0 * W[y, 0, s] + z1 * W[y, 1, s] + z2 * W[y, 2, s]
                    for s in range(n_intr[y]):
                        _subtract_symmetric(S, row, intr[y] + s, z0 * W[y, 0, 6 + s] + z1 * W[y, 1, 6 + s]
                                            + z2 * W[y, 2, 6 + s])
    _complete_symmetric(S, U, lam)
    rhs[:] = full_rhs[:n_c]


@njit(cache=True)
def point_steps(Vinv, g_p, Wt, dc_full, obs_cols, point_obs, point_starts):
    """Back-substitution: dp_p = V_p⁻¹ (−g_p − Σ W_p dc)."""
    n_p, d = len(Vinv), Wt.shape[2]
    dp = np.empty((n_p, 3))
    rhs = np.empty(3)
    for p in range(n_p):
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
