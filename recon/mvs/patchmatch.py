"""PatchMatch multi-view stereo: a depth and a normal per pixel (a slanted plane), in the manner of
ACMH/ACMM (Xu & Tao 2019).

Every pixel holds a plane nᵀX = c of the reference camera's frame (n facing the camera). A plane is
scored against each source through its homography H = K_src (R_rel + t_rel nᵀ / c) K_ref⁻¹ by
bilaterally weighted NCC over a ``window``×``window`` patch sampled every ``window_step`` px; its
multi-view cost is the mean of the best ``best_k`` sources' 1 − NCC (occlusion-robust: a source that
does not see the patch is left out). Red-black checkerboard iterations: all pixels of one colour at
once read only the other colour's planes (so the result does not depend on the visiting order), take
the best of their own plane, the planes of eight neighbours (near and far, along the rows and
columns) re-evaluated at their own pixel, and random perturbations of depth and normal that shrink
with the iterations. Coarse to fine (``levels``): a half-resolution pass is upsampled plane by plane
into the next, which helps weakly textured areas. Seeds: the sparse points the view observes (their
depth, facing the camera), or random planes within the depth range. Pixels whose best NCC is below
``min_ncc`` or whose window has no texture get no depth; fusion's multi-view consistency does the rest.

Geometric consistency (``patchmatch_geometric``, ACMM's and COLMAP's second pass): once every view has
its photometric depth map, each view iterates again from its own planes, a hypothesis now costing its
photometric cost plus, per source, ``geom_weight`` × the forward–backward reprojection error (px,
capped at ``geom_max_error``) through that source's depth map: the pixel's point projected into the
source, lifted with the source's depth there and projected back.

Randomness is a hash of (pixel, iteration, draw): runs are reproducible and independent of threads.
Pixel coordinates in the kernels are OpenCV's (centres at integers); K is upper-triangular (PINHOLE).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from recon.camera import integer_centred

NO_COST = 4.0  # cost of a plane that no source sees (above any photometric plus geometric cost)


@dataclass
class PatchMatchOptions:
    window: int = 9            # patch (px, odd) ...
    window_step: int = 2       # ... sampled every this many px
    iterations: int = 2        # red-black iterations at full resolution
    coarse_iterations: int = 3  # at each coarser level
    levels: int = 2            # resolution levels (1: full resolution only)
    best_k: int = 2            # best sources averaged per plane
    min_ncc: float = 0.4       # of the final plane (the dense stage passes dense.min_ncc)
    min_texture: float = 1.5   # grey-level std over the patch
    sigma_color: float = 12.0  # bilateral weights: grey levels ...
    sigma_space: float = 5.0   # ... and px
    max_slant_deg: float = 80.0  # normals at most this far from facing the camera
    seed: int = 0
    geometric_iterations: int = 2  # red-black iterations of the geometric pass
    geom_weight: float = 0.3   # cost per px of forward-backward reprojection error ...
    geom_max_error: float = 3.0  # ... capped at this (px)


@njit(cache=True)
def _uniform(seed, y, x, it, k):
    """A reproducible uniform number in [0, 1) from its indices (splitmix64)."""
    z = np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(y) * np.uint64(0xBF58476D1CE4E5B9)
    z += np.uint64(x) * np.uint64(0x94D049BB133111EB) + np.uint64(it) * np.uint64(0x2545F4914F6CDD1D)
    z += np.uint64(k) * np.uint64(0x9E3779B97F4A7C15)
    z ^= z >> np.uint64(30)
    z *= np.uint64(0xBF58476D1CE4E5B9)
    z ^= z >> np.uint64(27)
    z *= np.uint64(0x94D049BB133111EB)
    z ^= z >> np.uint64(31)
    return (z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def _facing(n0, n1, n2, r0, r1, max_cos):
    """The unit normal (n0, n1, n2) turned to face the camera along the ray (r0, r1, 1), or (0, 0, 0)
    when it is more than the slant limit (cos ``max_cos``) from facing it."""
    norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    if norm < 1e-12:
        return 0.0, 0.0, 0.0
    n0, n1, n2 = n0 / norm, n1 / norm, n2 / norm
    rn = np.sqrt(r0 * r0 + r1 * r1 + 1.0)
    cos = (n0 * r0 + n1 * r1 + n2) / rn
    if cos > 0:
        n0, n1, n2, cos = -n0, -n1, -n2, -cos
    if -cos < max_cos:
        return 0.0, 0.0, 0.0
    return n0, n1, n2


@njit(cache=True)
def _random_normal(seed, y, x, it, k, r0, r1, max_cos):
    """A random normal facing the camera within the slant limit."""
    for attempt in range(8):
        a = 2.0 * np.pi * _uniform(seed, y, x, it, k + 16 * attempt)
        zc = _uniform(seed, y, x, it, k + 16 * attempt + 1)
        zc = max_cos + (1.0 - max_cos) * zc  # cos of the angle to the (negated, unit) ray
        sc = np.sqrt(1.0 - zc * zc)
        # a frame around the negated ray
        rn = np.sqrt(r0 * r0 + r1 * r1 + 1.0)
        a0, a1, a2 = -r0 / rn, -r1 / rn, -1.0 / rn
        if abs(a0) < 0.9:
            u0, u1, u2 = 0.0, -a2, a1
        else:
            u0, u1, u2 = a2, 0.0, -a0
        un = np.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
        u0, u1, u2 = u0 / un, u1 / un, u2 / un
        v0, v1, v2 = a1 * u2 - a2 * u1, a2 * u0 - a0 * u2, a0 * u1 - a1 * u0
        n0 = zc * a0 + sc * (np.cos(a) * u0 + np.sin(a) * v0)
        n1 = zc * a1 + sc * (np.cos(a) * u1 + np.sin(a) * v1)
        n2 = zc * a2 + sc * (np.cos(a) * u2 + np.sin(a) * v2)
        n0, n1, n2 = _facing(n0, n1, n2, r0, r1, max_cos)
        if n0 != 0.0 or n1 != 0.0 or n2 != 0.0:
            return n0, n1, n2
    return -r0 / np.sqrt(r0 * r0 + r1 * r1 + 1.0), -r1 / np.sqrt(r0 * r0 + r1 * r1 + 1.0), \
        -1.0 / np.sqrt(r0 * r0 + r1 * r1 + 1.0)


@njit(cache=True)
def _ray(Kinv, x, y):
    """(x, y) of the ray K⁻¹ (x, y, 1) through pixel (x, y), whose z is 1 (K upper-triangular)."""
    return Kinv[0, 0] * x + Kinv[0, 1] * y + Kinv[0, 2], Kinv[1, 1] * y + Kinv[1, 2]


@njit(cache=True)
def _patch(ref, x, y, radius, step, sigma_color, sigma_space, offsets, values, weights):
    """The reference patch around (x, y): sample offsets inside the image, their grey values and
    bilateral weights; returns their count."""
    h, w = ref.shape
    centre = ref[y, x]
    count = 0
    for dy in range(-radius, radius + 1, step):
        yy = y + dy
        if yy < 0 or yy >= h:
            continue
        for dx in range(-radius, radius + 1, step):
            xx = x + dx
            if xx < 0 or xx >= w:
                continue
            r = ref[yy, xx]
            d = r - centre
            wt = np.exp(-(d * d) / (2.0 * sigma_color * sigma_color) - (dx * dx + dy * dy) / (2.0 * sigma_space * sigma_space))
            offsets[count, 0], offsets[count, 1] = dx, dy
            values[count], weights[count] = r, wt
            count += 1
    return count


@njit(cache=True)
def _cost(x, y, depth, n0, n1, n2, Kinv, A, b, srcs, shapes, count, offsets, values, weights, best_k, costs, geo):
    """Multi-view cost (mean of the best ``best_k`` sources' 1 − NCC, each plus its geometric term when
    ``geo`` holds the sources' depth maps) of the plane through pixel (x, y) at ``depth`` with normal n,
    for the reference patch given by ``offsets``/``values``/``weights``; ``NO_COST`` where it is not
    seen."""
    r0, r1 = _ray(Kinv, x, y)
    c = depth * (n0 * r0 + n1 * r1 + n2)
    if depth <= 0 or c >= -1e-12:
        return NO_COST
    # H = A + b mᵀ with m = K_ref⁻ᵀ n / c
    m0 = Kinv[0, 0] * n0 / c
    m1 = (Kinv[0, 1] * n0 + Kinv[1, 1] * n1) / c
    m2 = (Kinv[0, 2] * n0 + Kinv[1, 2] * n1 + n2) / c
    n_src = A.shape[0]
    for s in range(n_src):
        h00, h01, h02 = A[s, 0, 0] + b[s, 0] * m0, A[s, 0, 1] + b[s, 0] * m1, A[s, 0, 2] + b[s, 0] * m2
        h10, h11, h12 = A[s, 1, 0] + b[s, 1] * m0, A[s, 1, 1] + b[s, 1] * m1, A[s, 1, 2] + b[s, 1] * m2
        h20, h21, h22 = A[s, 2, 0] + b[s, 2] * m0, A[s, 2, 1] + b[s, 2] * m1, A[s, 2, 2] + b[s, 2] * m2
        hs, ws = shapes[s, 0], shapes[s, 1]
        sw = swr = swrr = sws = swss = swrs = 0.0
        used = 0
        # the patch centre's homogeneous source point; samples step from it linearly
        cx, cy, cz = h00 * x + h01 * y + h02, h10 * x + h11 * y + h12, h20 * x + h21 * y + h22
        u_max, v_max = ws - 1.0, hs - 1.0
        img = srcs[s]
        for k in range(count):
            ox, oy = offsets[k, 0], offsets[k, 1]
            q = cz + h20 * ox + h21 * oy
            if q <= 0:
                continue
            iq = 1.0 / q
            u = (cx + h00 * ox + h01 * oy) * iq
            v = (cy + h10 * ox + h11 * oy) * iq
            if not (u >= 0 and v >= 0 and u < u_max and v < v_max):
                continue
            u0, v0 = int(u), int(v)
            fu, fv = u - u0, v - v0
            p00, p01, p10, p11 = img[v0, u0], img[v0, u0 + 1], img[v0 + 1, u0], img[v0 + 1, u0 + 1]
            top = p00 + fu * (p01 - p00)
            bottom = p10 + fu * (p11 - p10)
            val = top + fv * (bottom - top)
            wt, r = weights[k], values[k]
            sw += wt
            swr += wt * r
            swrr += wt * r * r
            sws += wt * val
            swss += wt * val * val
            swrs += wt * r * val
            used += 1
        cost = NO_COST
        if 2 * used > count:
            var_r = sw * swrr - swr * swr
            var_s = sw * swss - sws * sws
            if var_r > 1e-6 and var_s > 1e-6:
                ncc = (sw * swrs - swr * sws) / np.sqrt(var_r * var_s)
                cost = 1.0 - max(-1.0, min(1.0, ncc))
        if geo is not None and cost < NO_COST:  # (compiled apart for geo None: no test in the photometric pass)
            cost += geo[3] * _reprojection_error(x, y, cx / cz, cy / cz, s, geo)
        costs[s] = cost
    # the mean of the best k seen
    total, taken = 0.0, 0
    for _ in range(min(best_k, n_src)):
        j = 0
        for s in range(1, n_src):
            if costs[s] < costs[j]:
                j = s
        if costs[j] >= NO_COST:
            break
        total += costs[j]
        taken += 1
        costs[j] = 1e9
    return total / taken if taken else NO_COST


@njit(cache=True)
def _reprojection_error(x, y, u, v, s, geo):
    """Forward-backward error (px) of reference pixel (x, y), seen at (u, v) in source s: lifted with the
    source's depth at its nearest pixel and projected back (ref pixel ∝ D M (u, v, 1) − g); the cap
    where the source has no depth there. ``geo``: (source depth maps S×H×W, M S×3×3, g S×3, weight,
    cap)."""
    depths, M, g, cap = geo[0], geo[1], geo[2], geo[4]
    iu, iv = int(u + 0.5), int(v + 0.5)
    if not (0 <= iu < depths.shape[2] and 0 <= iv < depths.shape[1]) or depths[s, iv, iu] <= 0:
        return cap
    D = depths[s, iv, iu]
    q0 = D * (M[s, 0, 0] * u + M[s, 0, 1] * v + M[s, 0, 2]) - g[s, 0]
    q1 = D * (M[s, 1, 0] * u + M[s, 1, 1] * v + M[s, 1, 2]) - g[s, 1]
    q2 = D * (M[s, 2, 0] * u + M[s, 2, 1] * v + M[s, 2, 2]) - g[s, 2]
    if q2 <= 0:
        return cap
    return min(cap, np.sqrt((q0 / q2 - x) ** 2 + (q1 / q2 - y) ** 2))


@njit(cache=True)
def _unpack(params):
    """(patch radius, sample step, best k, σ colour, σ space, cos of the largest slant, seed)."""
    return (int(params[0]), int(params[1]), int(params[2]), params[3], params[4], params[5], int(params[6]))


@njit(cache=True)
def _scratch(radius, step, n_sources):
    """Buffers for one pixel's patch (offsets, values, weights) and its per-source costs."""
    size = (2 * radius // step + 1) ** 2
    return np.empty((size, 2), np.int64), np.empty(size), np.empty(size), np.empty(n_sources)


# neighbours of the other colour a pixel takes planes from: near and far along the rows and columns
_NEIGHBOURS = np.array([[0, -1], [0, 1], [-1, 0], [1, 0], [0, -5], [0, 5], [-5, 0], [5, 0]], np.int64)


@njit(cache=True)
def _iterate(ref, srcs, shapes, A, b, Kinv, depth, normal, cost, textured, near, far, it, params, geo):
    """One red-black iteration: each colour in turn, every pixel of it takes the best of its plane, its
    neighbours' planes and random perturbations."""
    h, w = ref.shape
    radius, step, best_k, sigma_color, sigma_space, max_cos, seed = _unpack(params)
    offsets, values, weights, costs = _scratch(radius, step, A.shape[0])
    shrink = 0.5 ** it
    for colour in range(2):
        for y in range(h):
            for x in range((y + colour) % 2, w, 2):
                if not textured[y, x]:
                    continue
                count = _patch(ref, x, y, radius, step, sigma_color, sigma_space, offsets, values, weights)
                r0, r1 = _ray(Kinv, x, y)
                bd, b0, b1, b2, bc = depth[y, x], normal[y, x, 0], normal[y, x, 1], normal[y, x, 2], cost[y, x]
                # propagation: the planes of the neighbours, at this pixel
                for k in range(_NEIGHBOURS.shape[0]):
                    yy, xx = y + _NEIGHBOURS[k, 0], x + _NEIGHBOURS[k, 1]
                    if yy < 0 or yy >= h or xx < 0 or xx >= w or cost[yy, xx] >= NO_COST:
                        continue
                    q0, q1, q2 = normal[yy, xx, 0], normal[yy, xx, 1], normal[yy, xx, 2]
                    s0, s1 = _ray(Kinv, xx, yy)
                    c = depth[yy, xx] * (q0 * s0 + q1 * s1 + q2)
                    facing = q0 * r0 + q1 * r1 + q2
                    if facing >= -1e-9:
                        continue
                    d = c / facing
                    if d < near or d > far:
                        continue
                    value = _cost(x, y, d, q0, q1, q2, Kinv, A, b, srcs, shapes, count, offsets, values, weights,
                                  best_k, costs, geo)
                    if value < bc:
                        bd, b0, b1, b2, bc = d, q0, q1, q2, value
                # refinement: a random plane, and the best one's depth, normal or both perturbed
                for k in range(4):
                    if k == 0:
                        inv = 1.0 / far + _uniform(seed, y, x, it, 0) * (1.0 / near - 1.0 / far)
                        d = 1.0 / inv
                        m0, m1, m2 = _random_normal(seed, y, x, it, 1, r0, r1, max_cos)
                    else:
                        d, m0, m1, m2 = bd, b0, b1, b2
                        if k != 2:
                            d = bd * (1.0 + 0.1 * shrink * (2.0 * _uniform(seed, y, x, it, 8 + k) - 1.0))
                        if k != 1:
                            spread = 0.3 * shrink
                            m0, m1, m2 = _facing(b0 + spread * (2.0 * _uniform(seed, y, x, it, 12 + k) - 1.0),
                                                 b1 + spread * (2.0 * _uniform(seed, y, x, it, 14 + k) - 1.0),
                                                 b2 + spread * (2.0 * _uniform(seed, y, x, it, 16 + k) - 1.0),
                                                 r0, r1, max_cos)
                            if m0 == 0.0 and m1 == 0.0 and m2 == 0.0:
                                continue
                    if d < near or d > far:
                        continue
                    value = _cost(x, y, d, m0, m1, m2, Kinv, A, b, srcs, shapes, count, offsets, values, weights,
                                  best_k, costs, geo)
                    if value < bc:
                        bd, b0, b1, b2, bc = d, m0, m1, m2, value
                depth[y, x], cost[y, x] = bd, bc
                normal[y, x, 0], normal[y, x, 1], normal[y, x, 2] = b0, b1, b2


@njit(cache=True)
def _initialise(ref, srcs, shapes, A, b, Kinv, depth, normal, cost, textured, near, far, seeds, params, geo):
    """Random planes within the depth range, the sparse ``seeds`` (x, y, depth; OpenCV pixels) facing
    the camera where they are; then every pixel's cost."""
    h, w = ref.shape
    radius, step, best_k, sigma_color, sigma_space, max_cos, seed = _unpack(params)
    offsets, values, weights, costs = _scratch(radius, step, A.shape[0])
    for y in range(h):
        for x in range(w):
            r0, r1 = _ray(Kinv, x, y)
            if depth[y, x] <= 0:  # not given by a coarser level
                inv = 1.0 / far + _uniform(seed, y, x, 1000, 0) * (1.0 / near - 1.0 / far)
                depth[y, x] = 1.0 / inv
                normal[y, x, 0], normal[y, x, 1], normal[y, x, 2] = _random_normal(seed, y, x, 1000, 1, r0, r1, max_cos)
    for k in range(seeds.shape[0]):
        x, y = int(seeds[k, 0] + 0.5), int(seeds[k, 1] + 0.5)
        if 0 <= x < w and 0 <= y < h and near <= seeds[k, 2] <= far:
            r0, r1 = _ray(Kinv, x, y)
            rn = np.sqrt(r0 * r0 + r1 * r1 + 1.0)
            depth[y, x] = seeds[k, 2]
            normal[y, x, 0], normal[y, x, 1], normal[y, x, 2] = -r0 / rn, -r1 / rn, -1.0 / rn
    for y in range(h):
        for x in range(w):
            if not textured[y, x]:
                cost[y, x] = NO_COST
                continue
            count = _patch(ref, x, y, radius, step, sigma_color, sigma_space, offsets, values, weights)
            cost[y, x] = _cost(x, y, depth[y, x], normal[y, x, 0], normal[y, x, 1], normal[y, x, 2], Kinv, A, b,
                               srcs, shapes, count, offsets, values, weights, best_k, costs, geo)


@njit(cache=True)
def _upsample(depth_c, normal_c, Kinv_c, Kinv, depth, normal):
    """Each pixel takes the plane of the coarse pixel under it, re-evaluated along its own ray."""
    h, w = depth.shape
    hc, wc = depth_c.shape
    for y in range(h):
        yc = min(hc - 1, (y * hc) // h)
        for x in range(w):
            xc = min(wc - 1, (x * wc) // w)
            n0, n1, n2 = normal_c[yc, xc, 0], normal_c[yc, xc, 1], normal_c[yc, xc, 2]
            s0, s1 = _ray(Kinv_c, xc, yc)
            c = depth_c[yc, xc] * (n0 * s0 + n1 * s1 + n2)
            r0, r1 = _ray(Kinv, x, y)
            facing = n0 * r0 + n1 * r1 + n2
            if depth_c[yc, xc] > 0 and facing < -1e-9:
                depth[y, x] = c / facing
                normal[y, x, 0], normal[y, x, 1], normal[y, x, 2] = n0, n1, n2
            else:
                depth[y, x] = 0.0


def _scaled(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """COLMAP-convention K of an image resized by (sx, sy)."""
    return np.diag([sx, sy, 1.0]) @ K


def _level(ref, K_ref, sources, scale, options):
    """One resolution level: (reference as float64, K⁻¹ of its OpenCV pixels, sources padded into one
    array, their shapes, A = K_src R_rel K_ref⁻¹ and b = K_src t_rel per source, textured pixels)."""
    h, w = ref.shape
    wl, hl = max(8, int(round(w * scale))), max(8, int(round(h * scale)))
    ref_l = ref if scale == 1 else cv2.resize(ref, (wl, hl), interpolation=cv2.INTER_AREA)
    src_l = [img if scale == 1 else cv2.resize(img, (max(8, int(round(img.shape[1] * scale))),
                                                     max(8, int(round(img.shape[0] * scale)))),
                                               interpolation=cv2.INTER_AREA) for img, *_ in sources]
    Kinv = np.linalg.inv(integer_centred(_scaled(K_ref, wl / w, hl / h)))
    shapes = np.array([img.shape for img in src_l], np.int64)
    srcs = np.zeros((len(src_l), shapes[:, 0].max(), shapes[:, 1].max()), np.float32)
    A = np.empty((len(sources), 3, 3))
    b = np.empty((len(sources), 3))
    for s, (img, (full, K_src, R_rel, t_rel)) in enumerate(zip(src_l, sources)):
        srcs[s, : img.shape[0], : img.shape[1]] = img
        Ks = integer_centred(_scaled(K_src, img.shape[1] / full.shape[1], img.shape[0] / full.shape[0]))
        A[s] = Ks @ R_rel @ Kinv
        b[s] = Ks @ t_rel
    mean = cv2.boxFilter(ref_l, -1, (options.window, options.window), borderType=cv2.BORDER_REFLECT)
    sq = cv2.boxFilter(ref_l * ref_l, -1, (options.window, options.window), borderType=cv2.BORDER_REFLECT)
    textured = np.sqrt(np.maximum(sq - mean * mean, 0)) > options.min_texture
    return ref_l.astype(np.float64), Kinv, srcs, shapes, A, b, textured


def _params(options: PatchMatchOptions) -> np.ndarray:
    return np.array([options.window // 2, options.window_step, options.best_k, options.sigma_color,
                     options.sigma_space, np.cos(np.radians(options.max_slant_deg)), options.seed], np.float64)


_NO_GEOMETRY = None  # the photometric pass's ``geo``


def _result(depth, normal, cost, options):
    """(depth with inf where unknown, NCC, normals with 0 where unknown), float32: pixels seen, with a
    depth and an NCC of at least ``min_ncc``."""
    ncc = 1.0 - cost
    valid = (cost < NO_COST) & (ncc >= options.min_ncc) & (depth > 0)
    return (np.where(valid, depth, np.inf).astype(np.float32), np.where(valid, ncc, 0).astype(np.float32),
            np.where(valid[..., None], normal, 0).astype(np.float32))


def patchmatch(ref: np.ndarray, K_ref: np.ndarray, sources: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
               depth_range: tuple[float, float], options: PatchMatchOptions,
               seeds: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth H×W float32 with inf where unknown, NCC of the chosen plane H×W float32, unit normals
    H×W×3 float32 in the reference camera's frame, 0 where unknown).

    ``ref``: grey float32 image; ``sources``: (grey float32 image, K_src, R_rel, t_rel) with
    X_src = R_rel X_ref + t_rel; K in COLMAP's pixel convention. ``seeds``: N×3 (x, y, depth) of the
    sparse points the view observes, COLMAP pixels."""
    h, w = ref.shape
    near, far = depth_range
    params = _params(options)
    seeds = np.zeros((0, 3)) if seeds is None else np.asarray(seeds, np.float64)
    depth = normal = None
    Kinv_prev = None
    for level in range(options.levels - 1, -1, -1):
        ref64, Kinv, srcs, shapes, A, b, textured = _level(ref, K_ref, sources, 0.5**level, options)
        hl, wl = ref64.shape
        depth_l = np.zeros((hl, wl))
        normal_l = np.zeros((hl, wl, 3))
        if depth is not None:
            _upsample(depth, normal, Kinv_prev, Kinv, depth_l, normal_l)
        cost_l = np.empty((hl, wl))
        seeds_l = seeds * np.array([wl / w, hl / h, 1.0]) - np.array([0.5, 0.5, 0.0])
        _initialise(ref64, srcs, shapes, A, b, Kinv, depth_l, normal_l, cost_l, textured, near, far,
                    seeds_l if depth is None else np.zeros((0, 3)), params, _NO_GEOMETRY)
        iterations = options.iterations if level == 0 else options.coarse_iterations
        for it in range(iterations):
            _iterate(ref64, srcs, shapes, A, b, Kinv, depth_l, normal_l, cost_l, textured, near, far,
                     it + (0 if depth is None else 1), params, _NO_GEOMETRY)
        depth, normal, cost, Kinv_prev = depth_l, normal_l, cost_l, Kinv
    return _result(depth, normal, cost, options)


def patchmatch_geometric(ref: np.ndarray, K_ref: np.ndarray,
                         sources: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                         depth_range: tuple[float, float], options: PatchMatchOptions, depth: np.ndarray,
                         normal: np.ndarray, source_depths: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The geometric pass, at full resolution, from the view's photometric ``depth`` (H×W, 0 or inf
    where none) and ``normal`` (H×W×3); ``source_depths``: each source's photometric depth map (its
    image's size, 0 where none). Returns as ``patchmatch``; the NCC is the final plane's photometric one."""
    near, far = depth_range
    params = _params(options)
    ref64, Kinv, srcs, shapes, A, b, textured = _level(ref, K_ref, sources, 1, options)
    Kr = np.linalg.inv(Kinv)
    maps = np.zeros((len(sources), shapes[:, 0].max(), shapes[:, 1].max()), np.float32)
    M, g = np.empty((len(sources), 3, 3)), np.empty((len(sources), 3))
    for s, (src_depth, (_, K_src, R_rel, t_rel)) in enumerate(zip(source_depths, sources)):
        maps[s, : src_depth.shape[0], : src_depth.shape[1]] = np.where(np.isfinite(src_depth), src_depth, 0)
        M[s] = Kr @ R_rel.T @ np.linalg.inv(integer_centred(K_src))
        g[s] = Kr @ R_rel.T @ t_rel
    geo = (maps, M, g, float(options.geom_weight), float(options.geom_max_error))
    known = np.isfinite(depth) & (depth > 0)
    depth = np.where(known, depth, 0).astype(np.float64)
    normal = np.where(known[..., None], normal, 0).astype(np.float64)
    cost = np.empty(depth.shape)
    _initialise(ref64, srcs, shapes, A, b, Kinv, depth, normal, cost, textured, near, far, np.zeros((0, 3)),
                params, geo)
    for it in range(options.geometric_iterations):  # perturbations as small as after the photometric pass
        _iterate(ref64, srcs, shapes, A, b, Kinv, depth, normal, cost, textured, near, far,
                 options.iterations + it, params, geo)
    _initialise(ref64, srcs, shapes, A, b, Kinv, depth, normal, cost, textured, near, far, np.zeros((0, 3)),
                params, _NO_GEOMETRY)  # the final planes' photometric cost, for the NCC and the filter
    return _result(depth, normal, cost, options)
