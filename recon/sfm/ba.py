"""Bundle adjustment: sparse Levenberg–Marquardt with analytic Jacobians and the Schur complement.

Unknowns: image poses ``cam_from_world`` (R, t; updated as R ← exp([δθ]) R, t ← exp([δθ]) t + δt),
3D points, and per camera the free intrinsics (focal, optionally distortion; principal point fixed).
Residuals are reprojection errors in pixels under a Cauchy loss of scale ``loss_scale`` (iteratively
reweighted). Each iteration eliminates the points (3×3 blocks) and solves the reduced camera system
with a dense Cholesky factorisation (sparse conjugate gradients, block-Jacobi preconditioned, above
``dense_limit`` unknowns).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.sparse.linalg import LinearOperator, cg
from scipy.spatial.transform import Rotation

from recon.camera.projection import project


@dataclass
class BAProblem:
    """Arrays describing one problem; ``R, t, points, unified`` are updated in place by ``solve``."""

    R: np.ndarray  # (n_images, 3, 3) cam_from_world
    t: np.ndarray  # (n_images, 3)
    points: np.ndarray  # (n_points, 3)
    unified: np.ndarray  # (n_cameras, 8) see recon.camera.projection
    param_maps: list[np.ndarray]  # per camera: (8, k) free-parameter map (k may be 0)
    obs_image: np.ndarray  # (N,) image index of each observation
    obs_point: np.ndarray  # (N,) point index
    obs_xy: np.ndarray  # (N, 2) pixels
    image_camera: np.ndarray  # (n_images,) camera index of each image
    variable_images: np.ndarray  # (n_images,) bool
    variable_points: np.ndarray | None = None  # (n_points,) bool, default all


@dataclass
class BAOptions:
    loss_scale: float = 1.0  # pixels
    max_iterations: int = 50
    function_tolerance: float = 1e-5
    dense_limit: int = 4000


@dataclass
class BAReport:
    initial_cost: float
    final_cost: float
    iterations: int
    seconds: float
    history: list[float] = field(default_factory=list)


def _cost(r2: np.ndarray, s2: float) -> float:
    return float(s2 * np.log1p(r2 / s2).sum())


def _residuals(p: BAProblem):
    Xc = np.einsum("nij,nj->ni", p.R[p.obs_image], p.points[p.obs_point]) + p.t[p.obs_image]
    pix = project(Xc, p.unified[p.image_camera[p.obs_image]])
    return pix - p.obs_xy


def total_cost(p: BAProblem, options: BAOptions | None = None) -> float:
    s2 = (options or BAOptions()).loss_scale ** 2
    return _cost((_residuals(p) ** 2).sum(1), s2)


def _inverse_3x3(M: np.ndarray) -> np.ndarray:
    """Inverses of a stack (n, 3, 3) by cofactors (several times faster than np.linalg.inv on 3×3)."""
    a, b, c = M[:, 0, 0], M[:, 0, 1], M[:, 0, 2]
    d, e, f = M[:, 1, 0], M[:, 1, 1], M[:, 1, 2]
    g, h, i = M[:, 2, 0], M[:, 2, 1], M[:, 2, 2]
    cof = np.stack([e * i - f * h, c * h - b * i, b * f - c * e,
                    f * g - d * i, a * i - c * g, c * d - a * f,
                    d * h - e * g, b * g - a * h, a * e - b * d], axis=1).reshape(-1, 3, 3)
    det = a * cof[:, 0, 0] + b * cof[:, 1, 0] + c * cof[:, 2, 0]
    return cof / det[:, None, None]


def _camera_columns(p: BAProblem, pose_col, intr_col, intr_k, n_c: int) -> np.ndarray:
    """Per image, the camera-side columns its observations touch: 6 pose then its camera's free
    intrinsics, padded with ``n_c`` (a discarded slot) where fixed."""
    k_max = int(intr_k.max()) if len(intr_k) else 0
    cols = np.full((len(p.R), 6 + k_max), n_c, np.int64)
    var = pose_col >= 0
    cols[var, :6] = pose_col[var, None] + np.arange(6)
    for c in np.nonzero(intr_k)[0]:
        cols[p.image_camera == c, 6 : 6 + intr_k[c]] = intr_col[c] + np.arange(intr_k[c])
    return cols


def _runs(keys: np.ndarray) -> np.ndarray:
    """Start of each run of equal values in ``keys`` (sorted)."""
    return np.nonzero(np.r_[True, keys[1:] != keys[:-1]])[0] if len(keys) else np.zeros(0, np.int64)


def _image_pair_runs(link_point: np.ndarray, link_image: np.ndarray, n_img: int) -> list:
    """Every pair (a, b) of observations of one point with image(a) ≤ image(b), as positions in the
    point-sorted ``link`` arrays, grouped by image pair: a list of (i, j, a, b)."""
    starts = _runs(link_point)
    lengths = np.diff(np.r_[starts, len(link_point)])
    first, second = [], []
    for L in np.unique(lengths):
        track = starts[lengths == L][:, None] + np.arange(L)  # (points, L)
        u, v = (x.ravel() for x in np.meshgrid(np.arange(L), np.arange(L), indexing="ij"))
        a, b = track[:, u].ravel(), track[:, v].ravel()
        keep = link_image[a] <= link_image[b]
        first.append(a[keep])
        second.append(b[keep])
    if not first:
        return []
    a, b = np.concatenate(first), np.concatenate(second)
    key = link_image[a] * n_img + link_image[b]
    order = np.argsort(key, kind="stable")
    a, b, key = a[order], b[order], key[order]
    cut = np.r_[_runs(key), len(key)]
    return [(int(key[s]) // n_img, int(key[s]) % n_img, a[s:e], b[s:e]) for s, e in zip(cut[:-1], cut[1:])]


def _sum_by_point(values: np.ndarray, starts: np.ndarray, present: np.ndarray, n_p: int) -> np.ndarray:
    """Σ over each point's observations (``values`` sorted by point, runs at ``starts``) into (n_p, ...)."""
    out = np.zeros((n_p, *values.shape[1:]))
    if len(values):
        out[present] = np.add.reduceat(values, starts, axis=0)
    return out


def solve(p: BAProblem, options: BAOptions | None = None) -> BAReport:
    """Run LM until the relative cost decrease is below ``function_tolerance``.

    The reduced camera system is assembled per pair of images that see a common point, one matrix
    product each, and the point sums run over observations sorted by point."""
    options = options or BAOptions()
    t0 = time.perf_counter()
    s2 = options.loss_scale**2
    n_img, n_pt, n_cam = len(p.R), len(p.points), len(p.unified)
    var_pt = np.ones(n_pt, bool) if p.variable_points is None else p.variable_points
    # camera-side variable layout: 6 per variable image, k per camera with free intrinsics
    pose_col = -np.ones(n_img, np.int64)
    pose_col[p.variable_images] = 6 * np.arange(p.variable_images.sum())
    n_c = 6 * int(p.variable_images.sum())
    intr_col = -np.ones(n_cam, np.int64)
    intr_k = np.array([m.shape[1] for m in p.param_maps])
    for c in range(n_cam):
        if intr_k[c]:
            intr_col[c] = n_c
            n_c += intr_k[c]
    pt_col = -np.ones(n_pt, np.int64)
    pt_col[var_pt] = np.arange(var_pt.sum())
    n_p = int(var_pt.sum())

    oi, op = p.obs_image, p.obs_point
    oc = p.image_camera[oi]
    image_cols = _camera_columns(p, pose_col, intr_col, intr_k, n_c)
    d = image_cols.shape[1]
    k_max = d - 6
    camera_side = (image_cols < n_c).any(axis=1)  # images with a variable column
    opc = pt_col[op]
    maps = np.zeros((n_cam, 8, k_max))
    for c in range(n_cam):
        maps[c, :, : intr_k[c]] = p.param_maps[c]
    by_camera = [(c, np.nonzero(oc == c)[0]) for c in range(n_cam)] if n_cam > 1 else [(0, slice(None))]
    fixed_pose = np.nonzero(pose_col[oi] < 0)[0]
    # observations per image with a variable column (U and its gradient: one product per image)
    by_image_order = np.argsort(oi, kind="stable")
    bounds = np.searchsorted(oi[by_image_order], np.arange(n_img + 1))
    by_image = [(image_cols[i], by_image_order[bounds[i] : bounds[i + 1]])
                for i in np.nonzero(camera_side)[0] if bounds[i + 1] > bounds[i]]
    # observations of variable points, sorted by point; "link" ones also touch a camera column (in a
    # local BA most observations of a point are in fixed images: they count in V, not in S)
    pt_obs = np.nonzero(opc >= 0)[0]
    pt_obs = pt_obs[np.argsort(opc[pt_obs], kind="stable")]
    pt_starts = _runs(opc[pt_obs])
    pt_present = opc[pt_obs[pt_starts]]
    link = pt_obs[camera_side[oi[pt_obs]]]
    link_point = opc[link]
    link_starts = _runs(link_point)
    link_present = link_point[link_starts]
    link_cols = image_cols[oi[link]]
    pairs = _image_pair_runs(link_point, oi[link], n_img)

    residual = _residuals(p)
    cost = _cost((residual**2).sum(1), s2)
    report = BAReport(cost, cost, 0, 0.0, [cost])
    lam, nu = 1e-4, 2.0
    for iteration in range(options.max_iterations):
        R_o = p.R[oi]
        Xc = np.einsum("nij,nj->ni", R_o, p.points[op]) + p.t[oi]
        pix, J_X, J_U = project(Xc, p.unified[oc], jacobians=True)
        r = pix - p.obs_xy
        # camera-side Jacobian per observation: (N, 2, d) = [pose 6 | free intrinsics k_max]
        Jc = np.empty((len(oi), 2, d))
        Jc[:, :, :3] = np.cross(Xc[:, None, :], J_X)  # = J_X @ -[Xc]×, the rotation columns
        Jc[:, :, 3:6] = J_X
        for c, obs in by_camera:
            Jc[obs, :, 6:] = J_U[obs] @ maps[c]
        Jc[fixed_pose, :, :6] = 0.0
        J_pt = J_X @ R_o  # (N, 2, 3)
        # IRLS for the Cauchy loss: Gauss–Newton on residuals and Jacobians scaled by √w
        sw = np.sqrt(1.0 / (1.0 + (r**2).sum(1) / s2))
        r, Jc, J_pt = r * sw[:, None], Jc * sw[:, None, None], J_pt * sw[:, None, None]
        # normal-equation blocks
        U = np.zeros((n_c + 1, n_c + 1))
        g_c = np.zeros(n_c + 1)
        for cols, obs in by_image:
            J = Jc[obs].reshape(-1, d)
            U[np.ix_(cols, cols)] += J.T @ J
            g_c[cols] += J.T @ r[obs].ravel()
        U, g_c = U[:n_c, :n_c], g_c[:n_c]
        JpT = J_pt[pt_obs].transpose(0, 2, 1)  # (n, 3, 2)
        V = _sum_by_point(JpT @ J_pt[pt_obs], pt_starts, pt_present, n_p)
        g_p = _sum_by_point((JpT @ r[pt_obs, :, None])[:, :, 0], pt_starts, pt_present, n_p)
        Wt = J_pt[link].transpose(0, 2, 1) @ Jc[link]  # (n_link, 3, d) = Wᵀ
        while True:
            Ud = U + lam * np.diag(np.maximum(np.diag(U), 1e-9))
            Vd = V + lam * np.maximum(np.einsum("nii->ni", V), 1e-9)[:, :, None] * np.eye(3)
            Vinv = _inverse_3x3(Vd)
            # reduced camera system S = U - Σ_points W Vinv Wᵀ, rhs = -(g_c - Σ W Vinv g_p)
            Zt = Vinv[link_point] @ Wt
            S = np.zeros((n_c + 1, n_c + 1))
            for i, j, a, b in pairs:
                block = Zt[a].reshape(-1, d).T @ Wt[b].reshape(-1, d)
                S[np.ix_(image_cols[i], image_cols[j])] -= block
                if i != j:
                    S[np.ix_(image_cols[j], image_cols[i])] -= block.T
            S = Ud + S[:n_c, :n_c]
            Vg = (Vinv @ g_p[:, :, None])[:, :, 0]
            wvg = (Vg[link_point][:, None, :] @ Wt)[:, 0, :]  # (n_link, d)
            rhs = -(g_c - np.bincount(link_cols.ravel(), weights=wvg.ravel(), minlength=n_c + 1)[:n_c])
            try:
                if n_c <= options.dense_limit:
                    dc = cho_solve(cho_factor(S), rhs) if n_c else np.zeros(0)
                else:
                    pre = 1.0 / np.maximum(np.diag(S), 1e-12)
                    dc, _ = cg(S, rhs, M=LinearOperator(S.shape, lambda x: pre * x), maxiter=500)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            dc_full = np.r_[dc, 0.0]
            back = _sum_by_point((Wt @ dc_full[link_cols][:, :, None])[:, :, 0], link_starts, link_present, n_p)
            dp = (Vinv @ (-g_p - back)[:, :, None])[:, :, 0]
            saved = _parameters(p)
            _apply(p, dc, dp, pose_col, intr_col, intr_k, pt_col)
            new_residual = _residuals(p)
            new_cost = _cost((new_residual**2).sum(1), s2)
            if np.isfinite(new_cost) and new_cost < cost:
                # Nielsen's update from the gain ratio of actual to predicted decrease (the model's
                # decrease hᵀ(λDh − g) is of Σ r², the scale of the cost, twice the ½‖r‖² of LM's model)
                predicted = (dc @ (lam * np.maximum(np.diag(U), 1e-9) * dc - g_c)
                             + np.sum(dp * (lam * np.maximum(np.einsum("nii->ni", V), 1e-9) * dp - g_p)))
                rho = (cost - new_cost) / max(predicted, 1e-300)
                lam *= max(1 / 3, 1 - (2 * rho - 1) ** 3)
                lam = max(lam, 1e-12)
                nu = 2.0
                if rho > 1.0:  # the model underestimates the decrease (IRLS steps fall short): extend
                    new_cost = _extend_step(p, dc, dp, new_cost, s2, (pose_col, intr_col, intr_k, pt_col))
                break
            _restore(p, saved)
            lam *= nu
            nu *= 2
            if lam > 1e12:
                new_cost = cost
                break
        report.iterations = iteration + 1
        decrease = (cost - new_cost) / max(cost, 1e-300)
        cost = new_cost
        report.history.append(cost)
        if decrease < options.function_tolerance:
            break
    report.final_cost = cost
    report.seconds = time.perf_counter() - t0
    return report


def _parameters(p: BAProblem) -> tuple:
    """A copy of the problem's variables (poses, points, intrinsics), for ``_restore``."""
    return p.R.copy(), p.t.copy(), p.points.copy(), p.unified.copy()


def _restore(p: BAProblem, saved: tuple) -> None:
    p.R[:], p.t[:], p.points[:], p.unified[:] = saved


def _extend_step(p: BAProblem, dc, dp, cost: float, s2: float, layout, doublings: int = 3) -> float:
    """After an accepted step h: try 2h, 4h, ... (up to ``doublings`` times) along the same direction
    while the cost keeps falling; returns the cost where it stopped. Under a Cauchy loss whose scale
    is below most residuals, the IRLS normal equations overstate the curvature and the accepted
    steps come out too short (the actual decrease exceeds the model's); on sceaux's BAs this cut the
    iterations by a quarter and ended at lower costs."""
    scale = 1.0
    for _ in range(doublings):
        kept = _parameters(p)
        _apply(p, scale * dc, scale * dp, *layout)
        trial = _cost((_residuals(p) ** 2).sum(1), s2)
        if not trial < cost:
            _restore(p, kept)
            break
        cost, scale = trial, 2 * scale
    return cost


def _apply(p, dc, dp, pose_col, intr_col, intr_k, pt_col) -> None:
    for i in np.nonzero(pose_col >= 0)[0]:
        d = dc[pose_col[i] : pose_col[i] + 6]
        dR = Rotation.from_rotvec(d[:3]).as_matrix()
        p.R[i] = dR @ p.R[i]
        p.t[i] = dR @ p.t[i] + d[3:]
    for c in np.nonzero(intr_k)[0]:
        p.unified[c] += p.param_maps[c] @ dc[intr_col[c] : intr_col[c] + intr_k[c]]
    var = pt_col >= 0
    p.points[var] += dp[pt_col[var]]


def problem_from_reconstruction(rec, free_params: set[str]) -> tuple[BAProblem, list, list]:
    """A BAProblem of every registered image and point of a ``pycolmap.Reconstruction`` (first image
    fixed), with ``free_params`` (COLMAP parameter names) refined; also the image and point ids in order."""
    from recon.camera.projection import param_map, to_unified

    image_ids = sorted(i for i, im in rec.images.items() if im.has_pose)
    camera_ids = sorted(rec.cameras)
    cam_index = {c: k for k, c in enumerate(camera_ids)}
    img_index = {i: k for k, i in enumerate(image_ids)}
    point_ids = sorted(rec.points3D)
    oi, op, xy = [], [], []
    for n, pid in enumerate(point_ids):
        for el in rec.points3D[pid].track.elements:
            oi.append(img_index[el.image_id])
            op.append(n)
            xy.append(rec.images[el.image_id].points2D[el.point2D_idx].xy)
    poses = [rec.images[i].cam_from_world() for i in image_ids]
    var = np.ones(len(image_ids), bool)
    var[0] = False
    model_ids = [int(rec.cameras[c].model.value) for c in camera_ids]
    problem = BAProblem(
        R=np.stack([p.rotation.matrix() for p in poses]), t=np.stack([np.asarray(p.translation) for p in poses]),
        points=np.stack([rec.points3D[p].xyz for p in point_ids]),
        unified=np.stack([to_unified(m, rec.cameras[c].params) for m, c in zip(model_ids, camera_ids)]),
        param_maps=[param_map(m, free_params) for m in model_ids],
        obs_image=np.array(oi), obs_point=np.array(op), obs_xy=np.array(xy),
        image_camera=np.array([cam_index[rec.images[i].camera_id] for i in image_ids]), variable_images=var,
    )
    return problem, image_ids, point_ids


def update_reconstruction(rec, problem: BAProblem, image_ids: list, point_ids: list) -> None:
    """Write a problem's poses, points and intrinsics back into the reconstruction."""
    import pycolmap

    from recon.camera.projection import from_unified

    for k, i in enumerate(image_ids):
        rec.frames[rec.images[i].frame_id].rig_from_world = pycolmap.Rigid3d(
            pycolmap.Rotation3d(problem.R[k]), problem.t[k])
    for n, pid in enumerate(point_ids):
        rec.points3D[pid].xyz = problem.points[n]
    for k, c in enumerate(sorted(rec.cameras)):
        rec.cameras[c].params = from_unified(int(rec.cameras[c].model.value), problem.unified[k])
