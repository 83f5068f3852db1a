"""Geometric-consistency filtering and fusion of depth maps into one cloud (in the spirit of
COLMAP's stereo fusion).

A reference pixel with depth is kept when at least ``min_consistent`` other views agree: its 3D
point, projected into the other view, lands within ``max_reproj_error`` px of where that view's own
depth at that pixel projects back to the reference, with relative depth difference below
``max_depth_error``; where only one other view frames the point (the scene's edges), that one
agreeing suffices when the pixel's confidence is at least ``confident``. A kept pixel becomes one
point, the mean of its consistent observations (position, colour, normal), and the matched pixels of
the other views are consumed so that a surface seen by many views is not duplicated. Views are
processed in order.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from recon.geometry.cloud import voxel_down
from recon.io.ply import PointCloud


@dataclass
class FusionOptions:
    min_consistent: int = 2          # other views that must agree
    max_depth_error: float = 0.01    # relative
    max_reproj_error: float = 1.0    # px
    voxel_size: float = 0.0          # optional down-sampling of the fused cloud (model units)
    confident: float = 0.0           # a confident pixel that one other view only frames needs that one


@dataclass
class DepthView:
    K: np.ndarray                    # COLMAP pixel convention
    R: np.ndarray
    t: np.ndarray
    depth: np.ndarray                # H×W, inf where unknown
    colors: np.ndarray               # H×W×3 uint8 RGB
    normals: np.ndarray | None = None  # H×W×3 world-frame unit normals
    confidence: np.ndarray | None = None  # H×W, the depth map's (NCC of the chosen depth)


def backproject(view: DepthView, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """World points of pixels (rows, cols) at their depths."""
    z = view.depth[rows, cols].astype(np.float64)
    x = (cols + 0.5 - view.K[0, 2]) / view.K[0, 0] * z
    y = (rows + 0.5 - view.K[1, 2]) / view.K[1, 1] * z
    return (np.stack([x, y, z], 1) - view.t) @ view.R


def project(view: DepthView, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, z) of world points in ``view`` (COLMAP pixel coordinates)."""
    Xc = X @ view.R.T + view.t
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = view.K[0, 0] * Xc[:, 0] / z + view.K[0, 2]
        v = view.K[1, 1] * Xc[:, 1] / z + view.K[1, 2]
    return u, v, z


def depth_normals(view: DepthView) -> np.ndarray:
    """World-frame unit normals from the depth map (cross product of neighbouring points), facing the
    camera; zero where a neighbour has no depth."""
    h, w = view.depth.shape
    rows, cols = np.mgrid[0:h, 0:w]
    finite = np.isfinite(view.depth)
    z = np.where(finite, view.depth, 0).astype(np.float64)
    x = (cols + 0.5 - view.K[0, 2]) / view.K[0, 0] * z
    y = (rows + 0.5 - view.K[1, 2]) / view.K[1, 1] * z
    P = np.stack([x, y, z], -1)
    du = np.zeros_like(P)
    dv = np.zeros_like(P)
    du[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dv[1:-1] = P[2:] - P[:-2]
    n = np.cross(du, dv)
    ok = finite.copy()
    ok[:, 1:-1] &= finite[:, 2:] & finite[:, :-2]
    ok[1:-1] &= finite[2:] & finite[:-2]
    ok[[0, -1]] = False
    ok[:, [0, -1]] = False
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(ok[..., None] & (norm > 0), n / np.where(norm > 0, norm, 1), 0)
    n = np.where((np.sum(n * P, -1) > 0)[..., None], -n, n)  # face the camera
    return n @ view.R  # camera → world: Rᵀ n, row-wise


class _ViewWindow:
    """The views fusion works on: ``views[i]`` (which may read it from disk) taken on first use with its
    normals and its mask of unavailable pixels; the ``capacity`` most recently used are held, the masks
    of the others are kept packed to bits (1/8 byte a pixel), so memory does not grow with the views'
    depth maps, images and normals. ``capacity`` must cover a reference and all its neighbours."""

    def __init__(self, views: Sequence[DepthView], capacity: int):
        self._views, self._capacity = views, capacity
        self._held: OrderedDict[int, tuple[DepthView, np.ndarray, np.ndarray]] = OrderedDict()
        self._packed: dict[int, tuple[np.ndarray, tuple[int, int]]] = {}

    def __getitem__(self, i: int) -> tuple[DepthView, np.ndarray, np.ndarray]:
        """(view, world normals H×W×3 float32, unavailable H×W bool: no depth, or consumed)."""
        if i in self._held:
            self._held.move_to_end(i)
            return self._held[i]
        view = self._views[i]
        normals = view.normals if view.normals is not None else depth_normals(view).astype(np.float32)
        if i in self._packed:
            bits, shape = self._packed.pop(i)
            used = np.unpackbits(bits, count=shape[0] * shape[1]).reshape(shape).astype(bool)
        else:
            used = ~np.isfinite(view.depth)
        self._held[i] = (view, normals, used)
        while len(self._held) > self._capacity:
            j, (_, _, mask) = self._held.popitem(last=False)
            self._packed[j] = (np.packbits(mask), mask.shape)
        return self._held[i]


def fuse(views: Sequence[DepthView], neighbours: list[list[int]], options: FusionOptions, progress=None,
         references: list[int] | None = None) -> PointCloud:
    """One cloud from the depth maps of ``references`` (default: all views), in order; ``neighbours[i]``
    lists the views checked against view i. ``views`` may read each view when indexed (a few are held
    at a time)."""
    window = _ViewWindow(views, 2 * (1 + max(map(len, neighbours), default=0)))
    out_points, out_colors, out_normals, out_support = [], [], [], []
    for r in range(len(views)) if references is None else references:
        ref, ref_normals, ref_used = window[r]
        rows, cols = np.nonzero(~ref_used)
        if len(rows) == 0:
            continue
        X = backproject(ref, rows, cols)
        z_ref = ref.depth[rows, cols].astype(np.float64)
        sum_X = X.copy()
        sum_c = ref.colors[rows, cols].astype(np.float64)
        sum_n = ref_normals[rows, cols].astype(np.float64)
        count = np.zeros(len(rows), np.int32)
        framed = np.zeros(len(rows), np.int32)  # neighbours whose image the point falls in
        matches = []
        for s in neighbours[r]:
            src, src_normals, _ = window[s]
            u, v, z = project(src, X)
            h, w = src.depth.shape
            ci, ri = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
            inside = (z > 0) & (ci >= 0) & (ci < w) & (ri >= 0) & (ri < h)
            framed += inside
            idx = np.flatnonzero(inside)
            zs = src.depth[ri[idx], ci[idx]].astype(np.float64)
            ok = np.isfinite(zs) & (np.abs(zs - z[idx]) <= options.max_depth_error * z[idx])
            idx, zs = idx[ok], zs[ok]
            Xs = backproject(src, ri[idx], ci[idx])
            ub, vb, zb = project(ref, Xs)
            err = np.hypot(ub - (cols[idx] + 0.5), vb - (rows[idx] + 0.5))
            good = (err <= options.max_reproj_error) & (np.abs(zb - z_ref[idx]) <= options.max_depth_error * z_ref[idx])
            idx = idx[good]
            sum_X[idx] += Xs[good]
            sum_c[idx] += src.colors[ri[idx], ci[idx]]
            sum_n[idx] += src_normals[ri[idx], ci[idx]]
            count[idx] += 1
            matches.append((s, idx, ri[idx], ci[idx]))
        keep = count >= options.min_consistent
        if options.confident > 0 and ref.confidence is not None:
            # seen by one other view only (at the scene's edges): that one agreeing suffices when confident
            keep |= (count >= 1) & (framed <= 1) & (ref.confidence[rows, cols] >= options.confident)
        n = (count + 1)[keep][:, None]
        out_points.append(sum_X[keep] / n)
        out_colors.append(np.round(sum_c[keep] / n).astype(np.uint8))
        nn = sum_n[keep]
        length = np.linalg.norm(nn, axis=1, keepdims=True)
        # no view had a depth normal there (a neighbour without depth): the point faces the reference camera
        towards = (-ref.R.T @ ref.t) - out_points[-1]
        nn = np.where(length > 1e-6, nn, towards)
        out_normals.append((nn / np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-12)).astype(np.float32))
        out_support.append(count[keep] + 1)
        ref_used[rows, cols] = True
        for s, idx, ri_s, ci_s in matches:
            sel = keep[idx]
            window[s][2][ri_s[sel], ci_s[sel]] = True
        if progress:
            progress(1)
    if not out_points:
        return PointCloud(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros((0, 3)),
                          {"views": np.zeros(0, np.uint16)})
    cloud = PointCloud(np.vstack(out_points), np.vstack(out_colors), np.vstack(out_normals),
                       {"views": np.concatenate(out_support).astype(np.uint16)})
    return voxel_down(cloud, options.voxel_size) if options.voxel_size else cloud
