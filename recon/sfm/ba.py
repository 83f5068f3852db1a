"""Bundle adjustment: sparse Levenberg–Marquardt with analytic Jacobians and the Schur complement.

Unknowns: image poses ``cam_from_world`` (R, t; updated as R ← exp([δθ]) R, t ← exp([δθ]) t + δt),
3D points, and per camera the free intrinsics (``param_maps``: focal, distortion, principal point).
Residuals are reprojection errors in pixels under a Cauchy loss of scale ``loss_scale`` (iteratively
reweighted). Each iteration eliminates the points (3×3 blocks) and solves the reduced camera system
by Cholesky factorisation: banded for the poses, with the intrinsics eliminated after them, where the
images that share points can be ordered along a band (reverse Cuthill–McKee) narrow enough to pay;
else dense, or above ``dense_limit`` unknowns by conjugate gradients, Jacobi preconditioned.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
from numba import get_num_threads, set_num_threads
from scipy.linalg import cho_factor, cho_solve, cho_solve_banded, cholesky_banded
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import reverse_cuthill_mckee

from recon.geometry import rotations_from_vectors
from recon.sfm.ba_kernels import (
    cauchy_cost,
    linearize,
    normal_equations,
    point_steps,
    reduced_system,
    reprojection_errors,
    row_bounds,
)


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


def total_cost(p: BAProblem, options: BAOptions | None = None) -> float:
    """The problem's Cauchy cost, as ``solve`` minimises it."""
    s2 = (options or BAOptions()).loss_scale ** 2
    return cauchy_cost(p.R, p.t, p.points, p.unified, np.ascontiguousarray(p.obs_image, np.int64),
                       np.ascontiguousarray(p.obs_point, np.int64), np.ascontiguousarray(p.obs_xy, np.float64),
                       np.ascontiguousarray(p.image_camera, np.int64), s2)


def observation_errors(p: BAProblem) -> tuple[np.ndarray, np.ndarray]:
    """Per observation of the problem: its reprojection error (px) and depth."""
    return reprojection_errors(p.R, p.t, p.points, p.unified, np.ascontiguousarray(p.obs_image, np.int64),
                               np.ascontiguousarray(p.obs_point, np.int64), np.ascontiguousarray(p.obs_xy, np.float64),
                               np.ascontiguousarray(p.image_camera, np.int64))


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


@dataclass
class _Layout:
    """Where each unknown lives (see ``solve``) and the observation arrays the kernels take."""

    pose_col: np.ndarray  # (n_images,) first column of a variable image's pose, else -1
    intr_col: np.ndarray  # (n_cameras,) first column of a camera's free intrinsics, else -1
    intr_k: np.ndarray  # (n_cameras,) free intrinsics per camera
    pt_col: np.ndarray  # (n_points,) index of a variable point, else -1
    n_c: int  # camera-side unknowns
    n_p: int  # variable points
    maps: np.ndarray  # (n_cameras, 8, d - 6) padded free-parameter maps
    oi: np.ndarray
    op: np.ndarray
    obs_xy: np.ndarray
    image_camera: np.ndarray
    obs_cols: np.ndarray  # (N, d) camera-side columns of each observation
    obs_pt: np.ndarray  # (N,) variable point of each observation, or -1
    point_obs: np.ndarray  # observations sorted by variable point
    point_starts: np.ndarray  # (n_p + 1,) where each point's observations start in point_obs
    image_obs: np.ndarray  # observations sorted by image
    image_starts: np.ndarray  # (n_images + 1,) where each image's observations start in image_obs
    row_bounds: np.ndarray  # the reduced system's rows per thread (``recon.sfm.ba_kernels.row_bounds``)
    band: int  # the pose block's upper bandwidth in unknowns where it is factorised banded, else -1


BANDED_MIN_POSES = 100  # variable images from which a banded factorisation is considered
BANDED_MAX_FRACTION = 0.6  # ... and chosen where the band is at most this share of the pose unknowns


def _pose_order(p: BAProblem, var_pt: np.ndarray) -> tuple[np.ndarray, int]:
    """The variable images in the order of their pose columns, and the pose block's upper bandwidth
    in unknowns, -1 where it is not worth a banded factorisation (then in index order): reverse
    Cuthill–McKee on the graph of images that share a variable point."""
    images = np.flatnonzero(p.variable_images)
    if len(images) < BANDED_MIN_POSES:
        return images, -1
    index = np.full(len(p.R), -1)
    index[images] = np.arange(len(images))
    vi = index[p.obs_image]
    keep = (vi >= 0) & var_pt[p.obs_point]
    incidence = csr_matrix((np.ones(int(keep.sum())), (vi[keep], p.obs_point[keep])),
                           shape=(len(images), len(p.points)))
    shared = (incidence @ incidence.T).tocsr()
    order = reverse_cuthill_mckee(shared, symmetric_mode=True)
    rank = np.empty(len(images), np.int64)
    rank[order] = np.arange(len(images))
    a, b = shared.nonzero()
    band = 6 * int(np.abs(rank[a] - rank[b]).max(initial=0)) + 5
    if band + 1 > BANDED_MAX_FRACTION * 6 * len(images):
        return images, -1
    return images[order], band


def _solve_banded(S: np.ndarray, rhs: np.ndarray, n_pose: int, band: int) -> np.ndarray:
    """Solve S x = rhs (S symmetric positive definite, both triangles filled) whose pose block (the
    first ``n_pose`` unknowns) has upper bandwidth ``band``: the band's Cholesky factor, then the
    intrinsics (the remaining unknowns) from their Schur complement. Raises LinAlgError where S is
    not positive definite."""
    packed = np.zeros((band + 1, n_pose))
    poses = S[:n_pose, :n_pose]
    for k in range(band + 1):  # LAPACK's upper band storage: packed[band + i - j, j] = S[i, j]
        packed[band - k, k:] = np.diagonal(poses, k)
    factor = cholesky_banded(packed, overwrite_ab=True, lower=False, check_finite=False)
    coupling = S[:n_pose, n_pose:]
    y = cho_solve_banded((factor, False), np.c_[coupling, rhs[:n_pose]], check_finite=False)
    if len(S) == n_pose:
        return y[:, 0]
    schur = S[n_pose:, n_pose:] - coupling.T @ y[:, :-1]
    intrinsics = cho_solve(cho_factor(schur, check_finite=False), rhs[n_pose:] - coupling.T @ y[:, -1],
                           check_finite=False)
    return np.r_[y[:, -1] - y[:, :-1] @ intrinsics, intrinsics]


def _layout(p: BAProblem) -> _Layout:
    n_img, n_pt, n_cam = len(p.R), len(p.points), len(p.unified)
    var_pt = np.ones(n_pt, bool) if p.variable_points is None else p.variable_points
    # camera-side variable layout: 6 per variable image (in ``_pose_order``), k per camera with free intrinsics
    pose_order, band = _pose_order(p, var_pt)
    pose_col = -np.ones(n_img, np.int64)
    pose_col[pose_order] = 6 * np.arange(len(pose_order))
    n_c = 6 * len(pose_order)
    intr_col = -np.ones(n_cam, np.int64)
    intr_k = np.array([m.shape[1] for m in p.param_maps])
    for c in range(n_cam):
        if intr_k[c]:
            intr_col[c] = n_c
            n_c += intr_k[c]
    pt_col = -np.ones(n_pt, np.int64)
    pt_col[var_pt] = np.arange(var_pt.sum())
    n_p = int(var_pt.sum())

    oi = np.ascontiguousarray(p.obs_image, np.int64)
    op = np.ascontiguousarray(p.obs_point, np.int64)
    image_cols = _camera_columns(p, pose_col, intr_col, intr_k, n_c)
    d = image_cols.shape[1]
    maps = np.zeros((n_cam, 8, d - 6))
    for c in range(n_cam):
        maps[c, :, : intr_k[c]] = p.param_maps[c]
    obs_cols = image_cols[oi]
    obs_pt = pt_col[op]
    point_obs = np.nonzero(obs_pt >= 0)[0]
    point_obs = point_obs[np.argsort(obs_pt[point_obs], kind="stable")]
    point_starts = np.searchsorted(obs_pt[point_obs], np.arange(n_p + 1))
    image_obs = np.argsort(oi, kind="stable")
    image_starts = np.searchsorted(oi[image_obs], np.arange(n_img + 1))
    n_pose = 6 * int(p.variable_images.sum())
    bounds = row_bounds(obs_cols, point_obs, point_starts, n_pose, n_c, get_num_threads())
    return _Layout(pose_col, intr_col, intr_k, pt_col, n_c, n_p, maps, oi, op,
                   np.ascontiguousarray(p.obs_xy, np.float64), np.ascontiguousarray(p.image_camera, np.int64),
                   obs_cols, obs_pt, point_obs, point_starts, image_obs, image_starts, bounds, band)


@dataclass
class _Buffers:
    """What one LM iteration fills, allocated once per solve (the reduced system alone is 8·n_c² bytes;
    fresh memory of that size costs more to fault in than to fill)."""

    r: np.ndarray  # (N, 2) weighted residuals
    Jc: np.ndarray  # (N, 2, d) camera-side Jacobians
    Jp: np.ndarray  # (N, 2, 3) point Jacobians
    U: np.ndarray  # (n_c + 1, n_c + 1)
    g_c: np.ndarray  # (n_c + 1,)
    V: np.ndarray  # (n_p, 3, 3)
    g_p: np.ndarray  # (n_p, 3)
    Wt: np.ndarray  # (N, 3, d)
    S: np.ndarray  # (n_c, n_c) reduced camera system
    rhs: np.ndarray  # (n_c,)
    Vinv: np.ndarray  # (n_p, 3, 3)

    @classmethod
    def of(cls, lay: _Layout) -> _Buffers:
        N, d, n_c, n_p = len(lay.oi), lay.obs_cols.shape[1], lay.n_c, lay.n_p
        return cls(np.empty((N, 2)), np.empty((N, 2, d)), np.empty((N, 2, 3)), np.empty((n_c + 1, n_c + 1)),
                   np.empty(n_c + 1), np.empty((n_p, 3, 3)), np.empty((n_p, 3)), np.empty((N, 3, d)),
                   np.empty((n_c, n_c)), np.empty(n_c), np.empty((n_p, 3, 3)))


def _linear_system(p: BAProblem, lay: _Layout, s2: float, buf: _Buffers) -> None:
    """Linearise at the current values: weighted residuals, Jacobians and the normal equations'
    blocks, into ``buf``."""
    linearize(p.R, p.t, p.points, p.unified, lay.maps, lay.oi, lay.op, lay.obs_xy, lay.image_camera,
              lay.pose_col >= 0, s2, buf.r, buf.Jc, buf.Jp)
    normal_equations(buf.Jc, buf.Jp, buf.r, lay.obs_cols, lay.obs_pt, lay.image_obs, lay.image_starts, lay.point_obs,
                     lay.point_starts, buf.U, buf.g_c, buf.V, buf.g_p, buf.Wt)


def _reduced_system(lay: _Layout, buf: _Buffers, lam: float) -> None:
    """The damped reduced camera system of ``buf``'s normal equations, into ``buf.S``, ``buf.rhs``
    and ``buf.Vinv`` (``recon.sfm.ba_kernels.reduced_system``)."""
    reduced_system(buf.U, buf.g_c, buf.V, buf.g_p, buf.Wt, lay.obs_cols, lay.point_obs, lay.point_starts, lam,
                   lay.row_bounds, buf.S, buf.rhs, buf.Vinv)


PARALLEL_MIN_OBSERVATIONS = 100_000  # smaller problems run the compiled loops on one thread


@contextmanager
def _kernel_threads(n_observations: int):
    """Numba's threads for a problem of this size: all of them from ``PARALLEL_MIN_OBSERVATIONS``, else
    one. Below that, waking the threads costs more than they save, and while LAPACK's threads still
    spin after a factorisation, two pools fight over the cores. The results are the same either way."""
    previous = get_num_threads()
    set_num_threads(previous if n_observations >= PARALLEL_MIN_OBSERVATIONS else 1)
    try:
        yield
    finally:
        set_num_threads(previous)


def intrinsics_covariance(p: BAProblem, options: BAOptions, cameras: list[int]) -> dict[int, np.ndarray]:
    """For each camera of ``cameras``, the covariance of its free intrinsics (``p.param_maps[c]``'s
    columns) in the whole problem's estimate linearised at the current values: the camera's block of
    the inverse reduced system, per unit variance of the (loss-weighted) pixel residuals — times σ²
    (px²) it is the estimate's. None for a camera where the system cannot be factorised."""
    with _kernel_threads(len(p.obs_image)):
        lay = _layout(p)
        buf = _Buffers.of(lay)
        _linear_system(p, lay, options.loss_scale**2, buf)
        factor = None
        for lam in (1e-9, 1e-7, 1e-5):  # the scale gauge leaves the system singular in one direction: damp it
            _reduced_system(lay, buf, lam)
            try:
                factor = cho_factor(buf.S, overwrite_a=True, check_finite=False)
                break
            except np.linalg.LinAlgError:
                continue
    out = {}
    for c in cameras:
        cols = lay.intr_col[c] + np.arange(lay.intr_k[c])
        if factor is None:
            out[c] = None
            continue
        unit = np.zeros((lay.n_c, len(cols)))
        unit[cols, np.arange(len(cols))] = 1.0
        out[c] = cho_solve(factor, unit)[cols]
    return out


def multiple_correlation(cov: np.ndarray) -> np.ndarray:
    """Per parameter of a covariance matrix, its multiple correlation with the others: near 1 where
    another explains it as well (a principal point against the focal length in a survey looking down
    at one tilt), so the data does not fix it."""
    r2 = 1.0 - 1.0 / (np.diag(cov) * np.diag(np.linalg.inv(cov)))
    return np.sqrt(np.clip(r2, 0.0, 1.0))


def solve(p: BAProblem, options: BAOptions | None = None) -> BAReport:
    """Run LM until the relative cost decrease is below ``function_tolerance``.

    Linearisation, the normal equations and the Schur complement are compiled loops
    (``recon.sfm.ba_kernels``); the reduced camera system is solved by LAPACK."""
    with _kernel_threads(len(p.obs_image)):
        return _solve(p, options)


def _solve(p: BAProblem, options: BAOptions | None) -> BAReport:
    options = options or BAOptions()
    t0 = time.perf_counter()
    s2 = options.loss_scale**2
    lay = _layout(p)
    n_c = lay.n_c
    buf = _Buffers.of(lay)

    def cost_now() -> float:
        return total_cost(p, options)

    cost = cost_now()
    report = BAReport(cost, cost, 0, 0.0, [cost])
    layout = _StepLayout.of(lay)
    lam, nu = 1e-4, 2.0
    for iteration in range(options.max_iterations):
        _linear_system(p, lay, s2, buf)
        U_diag = np.maximum(np.diag(buf.U)[:n_c], 1e-9)
        V_diag = np.maximum(np.einsum("nii->ni", buf.V), 1e-9)
        g_cam, g_p = buf.g_c[:n_c], buf.g_p
        while True:
            _reduced_system(lay, buf, lam)
            try:
                if lay.band >= 0:
                    dc = _solve_banded(buf.S, buf.rhs, 6 * len(layout.images), lay.band)
                elif n_c <= options.dense_limit:  # S is refilled at every step: factorise it in place
                    factor = cho_factor(buf.S, overwrite_a=True, check_finite=False) if n_c else None
                    dc = cho_solve(factor, buf.rhs) if n_c else np.zeros(0)
                else:
                    from scipy.sparse.linalg import LinearOperator, cg

                    pre = 1.0 / np.maximum(np.diag(buf.S), 1e-12)
                    dc, _ = cg(buf.S, buf.rhs, M=LinearOperator(buf.S.shape, lambda x: pre * x), maxiter=500)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            dp = point_steps(buf.Vinv, g_p, buf.Wt, np.r_[dc, 0.0], lay.obs_cols, lay.point_obs, lay.point_starts)
            saved = _parameters(p)
            _apply(p, dc, dp, layout)
            new_cost = cost_now()
            if np.isfinite(new_cost) and new_cost < cost:
                # Nielsen's update from the gain ratio of actual to predicted decrease (the model's
                # decrease hᵀ(λDh − g) is of Σ r², the scale of the cost, twice the ½‖r‖² of LM's model)
                predicted = dc @ (lam * U_diag * dc - g_cam) + np.sum(dp * (lam * V_diag * dp - g_p))
                rho = (cost - new_cost) / max(predicted, 1e-300)
                lam *= max(1 / 3, 1 - (2 * rho - 1) ** 3)
                lam = max(lam, 1e-12)
                nu = 2.0
                if rho > 1.0:  # the model underestimates the decrease (IRLS steps fall short): extend
                    new_cost = _extend_step(p, dc, dp, new_cost, layout, cost_now)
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


def _extend_step(p: BAProblem, dc, dp, cost: float, layout, cost_now, doublings: int = 3) -> float:
    """After an accepted step h: try 2h, 4h, ... (up to ``doublings`` times) along the same direction
    while the cost keeps falling; returns the cost where it stopped. Under a Cauchy loss whose scale
    is below most residuals, the IRLS normal equations overstate the curvature and the accepted
    steps come out too short (the actual decrease exceeds the model's); on sceaux's BAs this cut the
    iterations by a quarter and ended at lower costs."""
    scale = 1.0
    for _ in range(doublings):
        kept = _parameters(p)
        _apply(p, scale * dc, scale * dp, layout)
        trial = cost_now()
        if not trial < cost:
            _restore(p, kept)
            break
        cost, scale = trial, 2 * scale
    return cost


@dataclass
class _StepLayout:
    """Where a step's entries go, computed once per solve: the variable images and their 6 columns
    (rotation, translation), each camera's free intrinsics' columns, the variable points (None: all)."""

    images: np.ndarray
    pose_cols: np.ndarray
    intrinsics: list[tuple[int, slice]]
    points: np.ndarray | None

    @classmethod
    def of(cls, lay: _Layout) -> _StepLayout:
        images = np.flatnonzero(lay.pose_col >= 0)
        variable = lay.pt_col >= 0
        intrinsics = [(int(c), slice(lay.intr_col[c], lay.intr_col[c] + lay.intr_k[c]))
                      for c in np.flatnonzero(lay.intr_k)]
        return cls(images, lay.pose_col[images, None] + np.arange(6), intrinsics,
                   None if variable.all() else np.flatnonzero(variable))


def _apply(p, dc, dp, layout: _StepLayout) -> None:
    """Add the step (dc: camera side, dp: points) to the problem's variables; rotations as δθ on the left."""
    if len(layout.images):
        d = dc[layout.pose_cols]
        dR = rotations_from_vectors(d[:, :3])
        p.R[layout.images] = dR @ p.R[layout.images]
        p.t[layout.images] = np.einsum("nij,nj->ni", dR, p.t[layout.images]) + d[:, 3:]
    for c, cols in layout.intrinsics:
        p.unified[c] += p.param_maps[c] @ dc[cols]
    if layout.points is None:
        p.points += dp
    else:
        p.points[layout.points] += dp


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
