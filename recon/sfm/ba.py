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
from recon.geometry import skew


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


def _sum_blocks(index: np.ndarray, blocks: np.ndarray, n: int) -> np.ndarray:
    """Σ of ``blocks[k]`` (any trailing shape) into slot ``index[k]`` of an (n, ...) array (bincount,
    far faster than np.add.at)."""
    size = int(np.prod(blocks.shape[1:]))
    flat = (index[:, None] * size + np.arange(size)).ravel()
    return np.bincount(flat, weights=blocks.reshape(-1), minlength=n * size).reshape((n, *blocks.shape[1:]))


def _block_index(rows: np.ndarray, cols: np.ndarray, n: int) -> np.ndarray:
    """Flat indices into an (n, n) matrix of blocks placed at rows[k] × cols[k] (each (d,) indices)."""
    return (rows[:, :, None] * n + cols[:, None, :]).ravel()


def _sum_matrix(flat_index: np.ndarray, blocks: np.ndarray, n: int) -> np.ndarray:
    """Dense (n, n) Σ of ``blocks`` at the positions of ``_block_index``."""
    return np.bincount(flat_index, weights=blocks.ravel(), minlength=n * n).reshape(n, n)


def _observation_columns(p: BAProblem, pose_col, intr_col, intr_k, n_c: int) -> np.ndarray:
    """Per observation, the camera-side columns it touches: 6 pose then k intrinsics, padded with n_c."""
    k_max = int(intr_k.max()) if len(intr_k) else 0
    oi = p.obs_image
    oc = p.image_camera[oi]
    cols = np.full((len(oi), 6 + k_max), n_c, np.int64)
    var = pose_col[oi] >= 0
    cols[var, :6] = pose_col[oi[var]][:, None] + np.arange(6)
    for c in np.nonzero(intr_k)[0]:
        m = oc == c
        cols[m, 6 : 6 + intr_k[c]] = intr_col[c] + np.arange(intr_k[c])
    return cols


def _groups_by_track_length(obs_point_col: np.ndarray) -> list[np.ndarray]:
    """Observations of the variable points, as (points, L) index arrays, one per track length L."""
    valid = np.nonzero(obs_point_col >= 0)[0]
    order = valid[np.argsort(obs_point_col[valid], kind="stable")]
    keys = obs_point_col[order]
    starts = np.r_[0, np.nonzero(np.diff(keys))[0] + 1]
    lengths = np.diff(np.r_[starts, len(order)])
    groups = []
    for L in np.unique(lengths):
        first = starts[lengths == L]
        groups.append(order[first[:, None] + np.arange(L)])
    return groups


def solve(p: BAProblem, options: BAOptions | None = None) -> BAReport:
    """Run LM until the relative cost decrease is below ``function_tolerance``."""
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
    cols = _observation_columns(p, pose_col, intr_col, intr_k, n_c)
    d = cols.shape[1]
    opc = pt_col[op]
    # the reduced camera system only needs the observations with a variable camera column (in a
    # local BA most observations of a point are in fixed images: they count in V, not in S)
    touches_camera = (pose_col[oi] >= 0) | (intr_k[oc] > 0)
    groups = _groups_by_track_length(np.where(touches_camera, opc, -1))
    k_max = d - 6
    maps = np.zeros((n_cam, 8, k_max))
    for c in range(n_cam):
        maps[c, :, : intr_k[c]] = p.param_maps[c]
    residual = _residuals(p)
    cost = _cost((residual**2).sum(1), s2)
    report = BAReport(cost, cost, 0, 0.0, [cost])
    lam, nu = 1e-4, 2.0
    has_pt = opc >= 0
    u_index = _block_index(cols, cols, n_c + 1)
    # per group: the flat positions in S of its points' (L·d) × (L·d) blocks
    s_index = [_block_index(cols[g].reshape(len(g), -1), cols[g].reshape(len(g), -1), n_c + 1) for g in groups]
    for iteration in range(options.max_iterations):
        R_o = p.R[oi]
        Xc = np.einsum("nij,nj->ni", R_o, p.points[op]) + p.t[oi]
        pix, J_X, J_U = project(Xc, p.unified[oc], jacobians=True)
        r = pix - p.obs_xy
        w = 1.0 / (1.0 + (r**2).sum(1) / s2)  # IRLS weights of the Cauchy loss
        # camera-side Jacobian per observation: (N, 2, d) = [pose 6 | free intrinsics k_max]
        Jc = np.concatenate([J_X @ -skew(Xc), J_X, J_U @ maps[oc]], axis=2)  # (N, 2, d)
        Jc[:, :, :6] *= (pose_col[oi] >= 0)[:, None, None]
        J_pt = J_X @ R_o  # (N, 2, 3)
        # normal-equation blocks
        JcT_w = Jc.transpose(0, 2, 1) * w[:, None, None]  # (N, d, 2)
        JpT_w = J_pt.transpose(0, 2, 1) * w[:, None, None]  # (N, 3, 2)
        U = _sum_matrix(u_index, JcT_w @ Jc, n_c + 1)[:n_c, :n_c]
        g_c = np.bincount(cols.ravel(), weights=(JcT_w @ r[:, :, None]).ravel(), minlength=n_c + 1)[:n_c]
        Wo = JcT_w @ J_pt  # (N, d, 3)
        V = _sum_blocks(opc[has_pt], (JpT_w @ J_pt)[has_pt], n_p)
        g_p = _sum_blocks(opc[has_pt], (JpT_w @ r[:, :, None])[has_pt, :, 0], n_p)
        while True:
            Ud = U + lam * np.diag(np.maximum(np.diag(U), 1e-9))
            Vd = V + lam * np.maximum(np.einsum("nii->ni", V), 1e-9)[:, :, None] * np.eye(3)
            Vinv = np.linalg.inv(Vd)
            # reduced camera system S = U - Σ_points W Vinv Wᵀ, rhs = -(g_c - Σ W Vinv g_p)
            reduction = np.zeros((n_c + 1) ** 2)
            for g, index in zip(groups, s_index):
                n_g, L = g.shape
                Wg = Wo[g].reshape(n_g, L * d, 3)  # the point's W, stacked over its observations
                blocks = (Wg @ Vinv[opc[g[:, 0]]]) @ Wg.transpose(0, 2, 1)
                reduction += np.bincount(index, weights=blocks.ravel(), minlength=(n_c + 1) ** 2)
            S = Ud - reduction.reshape(n_c + 1, n_c + 1)[:n_c, :n_c]
            Vg = (Vinv @ g_p[:, :, None])[:, :, 0]
            wvg = (Wo[has_pt] @ Vg[opc[has_pt]][:, :, None])[:, :, 0]
            rhs = -(g_c - np.bincount(cols[has_pt].ravel(), weights=wvg.ravel(), minlength=n_c + 1)[:n_c])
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
            back = _sum_blocks(opc[has_pt], (Wo[has_pt].transpose(0, 2, 1) @ dc_full[cols[has_pt]][:, :, None])[:, :, 0], n_p)
            dp = (Vinv @ (-g_p - back)[:, :, None])[:, :, 0]
            saved = (p.R.copy(), p.t.copy(), p.points.copy(), p.unified.copy())
            _apply(p, dc, dp, pose_col, intr_col, intr_k, pt_col)
            new_residual = _residuals(p)
            new_cost = _cost((new_residual**2).sum(1), s2)
            if np.isfinite(new_cost) and new_cost < cost:
                # Nielsen's update from the gain ratio of actual to predicted decrease
                predicted = 0.5 * (dc @ (lam * np.maximum(np.diag(U), 1e-9) * dc - g_c)
                                   + np.sum(dp * (lam * np.maximum(np.einsum("nii->ni", V), 1e-9) * dp - g_p)))
                rho = (cost - new_cost) / max(predicted, 1e-300)
                lam *= max(1 / 3, 1 - (2 * rho - 1) ** 3)
                lam = max(lam, 1e-12)
                nu = 2.0
                break
            p.R[:], p.t[:], p.points[:], p.unified[:] = saved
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
