"""Global SfM: rotation averaging, then all camera centres and points at once, then our bundle adjustment.

0. Intrinsics: the incremental mapper's on a seed of the view graph (``SEED_IMAGES`` images around the
   best-connected one), for the cameras it holds.
1. View graph: the relative rotation of each verified pair from its essential matrix (its verified
   fundamental or essential matrix through the current intrinsics, else estimated from its
   inliers), refined on the inliers it keeps (robust Sampson error); pairs with fewer than
   ``global_min_pair_inliers`` inliers of the refined pose in front left out.
2. Rotation averaging: the maximum spanning tree (weights: inliers) gives a first estimate, then
   iteratively reweighted least squares on the tangent-space residuals of all pairs (an L1 start,
   then Geman–McClure weights, as Chatterjee and Govindu). Pairs whose rotation then disagrees by
   more than ``global_max_rotation_error_deg`` are dropped, and the largest connected part is kept.
3. Global positioning (the formulation GLOMAP published, Pan et al. 2024): camera centres c_i,
   track points X_k and one scale d per observation minimise Σ ρ(‖d (X_k − c_i) − v_ik‖) over the
   world-frame unit bearings v_ik, from all scales d = 1, over tracks of only the matches that fit
   their pair's refined pose in the pairs step 2 kept. Solved by alternation: for fixed scales the
   problem separates by axis and is linear (the points eliminated, a camera Laplacian solved), for
   fixed positions each scale is a clamped projection; Cauchy weights are refreshed each round.
4. The model: two passes of triangulation and global BA at 8× and 2× the reprojection thresholds
   (global poses start a few tenths of a degree off, too far for 4 px), then every track
   triangulated robustly, global BA and retriangulation (``IncrementalMapper.refine_merged``).
   Where that moved a focal length by more than 2 %, steps 1–4 run again from the refined
   intrinsics, up to three rounds, before the final BA (priors from the image size alone
   can be 2× off, and the relative rotations are only as good as the focal they are seen through).

Poses are ``cam_from_world``; angles in degrees; bearings unit vectors.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import replace

import cv2
import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import (
    breadth_first_order,
    connected_components,
    minimum_spanning_tree,
)
from scipy.spatial.transform import Rotation

from recon.camera.projection import unproject
from recon.config import SfmOptions
from recon.geometry import skew
from recon.geometry.two_view import depths, refine_relative_poses, sampson_errors
from recon.sfm.mapper import IncrementalMapper, Model, SfmInput, SfmResult
from recon.sfm.tracks import build_tracks

COARSE_FACTORS = (8.0, 2.0)  # step 4's first passes: thresholds × these
MAX_ROUNDS = 3  # steps 1–4 again while the focal moves by more than 2 %
REFINE_POINTS = 200  # step 1: inliers a relative pose is refined on (evenly spaced; repeated where fewer)
REFINE_CHUNK = 256  # ... pairs refined at once
SEED_IMAGES = 20  # images of the incremental seed that calibrates the intrinsics


def normalised_keypoints(data: SfmInput, unified: np.ndarray) -> Callable[[int], np.ndarray]:
    """image → its keypoints' normalised coordinates through ``unified``, each image unprojected once."""
    cache: dict[int, np.ndarray] = {}

    def of(i: int) -> np.ndarray:
        if i not in cache:
            cache[i] = unproject(data.keypoints[i], unified[data.image_camera[i]])
        return cache[i]

    return of


def relative_rotations(data: SfmInput, unified: np.ndarray, min_inliers: int, max_error_px: float,
                       normalised: Callable[[int], np.ndarray] | None = None) -> dict:
    """(i, j) → (R_ij = cam_j_from_cam_i rotation, inliers in front, rows of the pair's matches that are
    inliers) for the pairs whose relative pose holds.

    A first essential matrix is the pair's verified fundamental matrix (or its essential matrix, through
    the prior intrinsics it was verified with) seen through the current intrinsics, E = K_jᵀ F K_i
    (exact where there is no distortion), else estimated from the inliers (MAGSAC). Its correspondences
    within ``max_error_px`` (Sampson) are the pair's inliers; the decomposition most of them lie in front
    of starts a robust refinement of the 5-dof pose on up to ``REFINE_POINTS`` of them, all pairs at once
    (``refine_relative_poses``, Cauchy at 1 px): a minimal-sample or linear E is not the best fit of its
    inliers. The pair's inliers are then those of the refined pose, and the pair is kept where at least
    ``min_inliers`` of them lie in front. ``normalised``: ``normalised_keypoints(data, unified)``, to
    share its unprojections."""
    normalised = normalised or normalised_keypoints(data, unified)

    def K(params, i):
        fx, fy, cx, cy = params[data.image_camera[i], :4]
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])

    found = []  # (pair, all matches' points 1, 2, inlier rows, start R, start t, focal)
    for (i, j), g in sorted(data.geometries.items()):
        if len(g.inliers) < min_inliers:
            continue
        n1, n2 = normalised(i)[g.inliers[:, 0].astype(int)], normalised(j)[g.inliers[:, 1].astype(int)]
        focal = unified[data.image_camera[[i, j]], :2].mean()
        F = g.F
        if F is None and g.E is not None:
            prior = data.camera_unified
            F = np.linalg.inv(K(prior, j)).T @ g.E @ np.linalg.inv(K(prior, i))
        if F is not None:
            E = K(unified, j).T @ F @ K(unified, i)
        else:
            cv2.setRNGSeed(i * 100003 + j)
            E, _ = cv2.findEssentialMat(n1, n2, np.eye(3), cv2.USAC_MAGSAC, 0.9999, max_error_px / focal)
            if E is None or E.shape != (3, 3):
                continue
        inliers = np.flatnonzero(np.abs(sampson_errors(E, n1, n2)) < max_error_px / focal)
        if len(inliers) < min_inliers:
            continue
        R, t, count = _pose_in_front(E, n1[inliers], n2[inliers])
        if count >= min_inliers:
            found.append(((i, j), n1, n2, inliers, R, t, focal))
    # The pair's inliers (the matches the positioning uses) and its count (its weight in the averaging)
    # are those of the refined pose, which is the rotation the pair is averaged with.
    Rs, ts = _refined([(n1[inliers], n2[inliers], R, t, focal) for _, n1, n2, inliers, R, t, focal in found])
    out = {}
    for (pair, n1, n2, _, _, _, focal), R, t in zip(found, Rs, ts):
        inliers = np.flatnonzero(np.abs(sampson_errors(skew(t) @ R, n1, n2)) < max_error_px / focal)
        count = _count_in_front(R, t, n1[inliers], n2[inliers]) if len(inliers) >= min_inliers else 0
        if count >= min_inliers:
            out[pair] = (R, count, inliers)
    return out


def _refined(problems: list) -> tuple[np.ndarray, np.ndarray]:
    """Rotations and unit translations of relative poses (n1, n2, start R, start t, focal) refined on up
    to ``REFINE_POINTS`` of their correspondences (evenly spaced), ``REFINE_CHUNK`` problems at once."""
    Rs, ts = [np.zeros((0, 3, 3))], [np.zeros((0, 3))]
    for chunk in range(0, len(problems), REFINE_CHUNK):
        part = problems[chunk: chunk + REFINE_CHUNK]
        pick = [np.linspace(0, len(f[0]) - 1, REFINE_POINTS).round().astype(int) for f in part]
        R, t = refine_relative_poses(np.stack([f[0][k] for f, k in zip(part, pick)]),
                                     np.stack([f[1][k] for f, k in zip(part, pick)]),
                                     np.stack([f[2] for f in part]), np.stack([f[3] for f in part]),
                                     np.array([1.0 / f[4] for f in part]))
        Rs.append(R)
        ts.append(t)
    return np.concatenate(Rs), np.concatenate(ts)


def _pose_in_front(E: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """The pose (R, unit t) of the decomposition of E that puts most correspondences (normalised) in
    front of both cameras, and that count (``_count_in_front``)."""
    R1, R2, t = cv2.decomposeEssentialMat(E)
    counts = [(_count_in_front(R, tt.ravel(), x1, x2), k, R, tt.ravel())
              for k, (R, tt) in enumerate(((R1, t), (R1, -t), (R2, t), (R2, -t)))]
    count, _, R, t = max(counts, key=lambda c: (c[0], -c[1]))  # the first of equal counts
    return R, t, count


def _count_in_front(R: np.ndarray, t: np.ndarray, x1: np.ndarray, x2: np.ndarray, sample: int = 200) -> int:
    """How many correspondences (normalised) the pose (R, t) puts in front of both cameras, counted on
    up to ``sample`` of them (evenly spaced) and scaled to all."""
    step = max(1, len(x1) // sample)
    z1, z2 = depths(R, t, x1[::step], x2[::step])
    return int(round(((z1 > 0) & (z2 > 0)).sum() * len(x1) / max(len(z1), 1)))


def average_rotations(n: int, pairs: dict, iterations: int = 100, sigma_deg: float = 5.0):
    """Rotations (n, 3, 3) cam_from_world (frame of the best-connected image) from relative ones
    (pairs: (i, j) → (R_ij, weight)); returns them, the images they cover (the best-connected image's
    connected part) and the covered pairs with their final disagreement: (I, J, degrees)."""
    keys = sorted(pairs)
    I = np.array([k[0] for k in keys])
    J = np.array([k[1] for k in keys])
    weight = np.array([pairs[k][1] for k in keys], float)
    Rij = np.stack([pairs[k][0] for k in keys])
    graph = coo_matrix((weight.max() + 1 - weight, (I, J)), shape=(n, n)).tocsr()
    tree = minimum_spanning_tree(graph)  # the most inliers: weights reversed, all positive
    tree = tree + tree.T
    degree = np.bincount(np.r_[I, J], minlength=n)
    root = int(np.argmax(degree))
    order, parent = breadth_first_order(tree, root, directed=False)
    R = np.tile(np.eye(3), (n, 1, 1))
    index = {k: m for m, k in enumerate(keys)}
    for node in order[1:]:
        p = parent[node]
        if (p, node) in index:  # R_node = R_pn R_p
            R[node] = Rij[index[(p, node)]] @ R[p]
        else:  # R_node = R_np^T R_p
            R[node] = Rij[index[(node, p)]].T @ R[p]
    covered = np.zeros(n, bool)
    covered[order] = True
    edges = covered[I] & covered[J]
    I, J, weight, Rij = I[edges], J[edges], weight[edges], Rij[edges]
    m = len(I)
    # x_j − x_i = log(R_j^T R_ij R_i) per pair, for the right perturbations R_i ← R_i exp(x_i)
    free = np.nonzero(covered & (np.arange(n) != root))[0]
    col = -np.ones(n, int)
    col[free] = np.arange(len(free))
    sigma = np.radians(sigma_deg)
    for it in range(iterations):
        E = np.einsum("mji,mjk,mkl->mil", R[J], Rij, R[I])
        e = Rotation.from_matrix(E).as_rotvec()
        norm = np.linalg.norm(e, axis=1)
        robust = 1.0 / np.maximum(norm, 1e-4) if it < 5 else sigma**2 / (sigma**2 + norm**2) ** 2
        w = weight * robust
        rows = np.r_[np.arange(m), np.arange(m)]
        cols = np.r_[col[J], col[I]]
        vals = np.r_[np.ones(m), -np.ones(m)]
        keep = cols >= 0
        A = csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(m, len(free)))
        L = (A.T @ (A.multiply(w[:, None]))).toarray()
        x = np.linalg.solve(L + 1e-9 * np.eye(len(free)), A.T @ (w[:, None] * e))
        step = np.zeros((n, 3))
        step[free] = x
        R = np.einsum("nij,njk->nik", R, Rotation.from_rotvec(step).as_matrix())
        if np.abs(x).max(initial=0) < 1e-7:
            break
    E = np.einsum("mji,mjk,mkl->mil", R[J], Rij, R[I])
    errors = np.degrees(np.linalg.norm(Rotation.from_matrix(E).as_rotvec(), axis=1))
    return R, covered, (I, J, errors)


def global_positions(bearings: np.ndarray, obs_image: np.ndarray, obs_point: np.ndarray, n_images: int,
                     n_points: int, iterations: int = 100, scale: float = 0.1, scales: np.ndarray | None = None):
    """Camera centres (n_images, 3) and points (n_points, 3) from world-frame unit bearings of
    observations (image, point), minimising Σ ρ(‖d (X − c) − v‖) (module docstring, step 3); the
    first image of the observations sits at the origin. ``scales``: the d to start from (default 1:
    every point at unit distance from its cameras, which the first solve turns into positions).
    Returns (centres, points, angular residual per observation in degrees)."""
    d = np.ones(len(obs_image)) if scales is None else np.asarray(scales, float)
    w = np.ones(len(obs_image))
    anchor = int(obs_image[0])
    free = np.bincount(obs_image, minlength=n_images) > 0
    free[anchor] = False
    previous = np.inf
    for it in range(iterations):
        a = w * d * d
        b = bearings / d[:, None]  # X − c ≈ b
        A = coo_matrix((a, (obs_image, obs_point)), shape=(n_images, n_points)).tocsr()
        A_point = np.bincount(obs_point, a, n_points)
        inv = 1.0 / np.maximum(A_point, 1e-12)
        B = np.stack([np.bincount(obs_point, a * b[:, k], n_points) for k in range(3)], 1)  # Σ a b per point
        ab_cam = np.stack([np.bincount(obs_image, a * b[:, k], n_images) for k in range(3)], 1)
        S = -(A.multiply(inv[None, :]) @ A.T).toarray()
        S[np.diag_indices(n_images)] += np.bincount(obs_image, a, n_images)
        g = -ab_cam + A @ (B * inv[:, None])
        c = np.zeros((n_images, 3))
        c[free] = np.linalg.solve(S[np.ix_(free, free)] + 1e-12 * np.eye(free.sum()), g[free])
        X = (A.T @ c + B) * inv[:, None]
        diff = X[obs_point] - c[obs_image]
        d = np.maximum((diff * bearings).sum(1) / np.maximum((diff**2).sum(1), 1e-18), 1e-6)
        # the scale is a gauge: keep the median scale at 1
        s = np.median(d)
        d, c, X, diff = d / s, c * s, X * s, diff * s
        r = np.linalg.norm(d[:, None] * diff - bearings, axis=1)
        w = 1.0 / (1.0 + (r / scale) ** 2)
        cost = float(np.sum(scale**2 * np.log1p((r / scale) ** 2)))
        if it > 10 and previous - cost < 1e-5 * max(previous, 1e-12):
            break
        previous = cost
    diff = X[obs_point] - c[obs_image]
    cos = (diff * bearings).sum(1) / np.maximum(np.linalg.norm(diff, axis=1), 1e-18)
    return c, X, np.degrees(np.arccos(np.clip(cos, -1, 1)))


class GlobalMapper:
    """``sfm.mapper = global``; the incremental mapper's helpers (tracks, triangulation, BA, filtering)
    build and refine the one model. Same input and result as ``IncrementalMapper``."""

    def __init__(self, data: SfmInput, options: SfmOptions, log: logging.Logger | None = None, progress=None):
        self.data = data
        self.opt = options
        self.log = log or logging.getLogger("recon.sfm")
        self.progress = progress
        self.refiner = IncrementalMapper(data, options, log)
        self.n_images = len(data.keypoints)

    def run(self) -> SfmResult:
        unified = self._seed_intrinsics()
        model = None
        for attempt in range(MAX_ROUNDS):
            model, reasons = self._poses(unified, model)
            if model is None:
                break
            part = set(model.R)  # the view graph's part being reconstructed
            self.refiner.coarse_refine(model, COARSE_FACTORS)
            self.refiner.refine_merged(model, final=False)
            moved = np.abs(model.unified[:, :2] - unified[:, :2]).max() / unified[:, :2].max()
            if moved <= 0.02 or attempt == MAX_ROUNDS - 1:
                self.refiner.final_bundle_adjustment(model)
                break
            self.log.info(f"[sfm] global: focal moved {100 * moved:.0f} % in bundle adjustment; "
                          "relative rotations again with the refined intrinsics")
            unified = model.unified.copy()
        if model is not None:
            lost = part - set(model.R)
            reasons.update({i: "too few points agree with its global pose" for i in lost})
            if self.progress:
                self.progress(len(model.R))
        models = [model] if model is not None and len(model.R) >= self.opt.min_model_size else []
        registered = set(model.R) if models else set()
        unregistered = {i: reasons.get(i, "not in the reconstructed part of the view graph")
                        for i in range(self.n_images) if i not in registered}
        failure = "" if models else (next(iter(reasons.values()), "") or "the view graph has no connected part")
        return SfmResult(models, self.refiner.tracks, unregistered, failure=failure)

    def _seed_intrinsics(self) -> np.ndarray:
        """Intrinsics to start from: those the incremental mapper refines on a seed of the view graph
        (the best-connected image and the ``SEED_IMAGES`` − 1 images sharing most inliers with the seed
        so far), for the cameras the seed holds; the priors elsewhere, or where the seed fails to
        register half its images. Relative rotations are seen through the intrinsics: a wrong focal
        and an unmodelled radial distortion bias them consistently, which no averaging removes."""
        unified = self.data.camera_unified.copy()
        if self.opt.fix_intrinsics or not self.data.geometries:
            return unified
        weight = np.zeros((self.n_images, self.n_images))
        for (i, j), g in self.data.geometries.items():
            weight[i, j] = weight[j, i] = len(g.inliers)
        seed = [int(np.argmax(weight.sum(1)))]
        linked = weight[seed[0]].copy()
        while len(seed) < min(SEED_IMAGES, self.n_images):
            linked[seed] = -1
            best = int(np.argmax(linked))
            if linked[best] <= 0:
                break
            seed.append(best)
            linked += weight[best]
        if len(seed) < 3:
            return unified
        index = {image: k for k, image in enumerate(seed)}
        subset = SfmInput(
            keypoints=[self.data.keypoints[i] for i in seed], image_camera=self.data.image_camera[seed],
            camera_models=self.data.camera_models, camera_unified=unified.copy(),
            geometries={(index[i], index[j]): g for (i, j), g in self.data.geometries.items()
                        if i in index and j in index})
        # the seed's PnP poses unchecked against its pairs (max_pair_contradiction): it only supplies
        # intrinsics, which the check's 2D-2D registrations made worse (README, *Repeated structure*)
        result = IncrementalMapper(subset, replace(self.opt, max_models=1, max_pair_contradiction=0), self.log).run()
        if not result.models or len(result.models[0].R) < len(seed) / 2:
            return unified
        model = result.models[0]
        cameras = np.unique(subset.image_camera[list(model.R)])
        unified[cameras] = model.unified[cameras]
        self.log.info(f"[sfm] global: intrinsics from a seed of {len(model.R)} images: focal "
                      + ", ".join(f"{unified[c, 0]:.1f}" for c in cameras) + " px")
        return unified

    def _poses(self, unified: np.ndarray, previous: Model | None) -> tuple[Model | None, dict]:
        """Steps 1–3: a model of poses only (no points), and why images are left out; ``previous``:
        the last round's model, whose distances start the positioning."""
        n = self.n_images
        normalised = normalised_keypoints(self.data, unified)
        pairs = relative_rotations(self.data, unified, self.opt.global_min_pair_inliers, self.opt.max_reproj_error,
                                   normalised)
        if not pairs:
            return None, {i: "no verified pair with a relative pose" for i in range(n)}
        R, covered, (I, J, errors) = average_rotations(n, pairs)
        good = errors <= self.opt.global_max_rotation_error_deg
        self.log.info(f"[sfm] global: rotations of {covered.sum()} images averaged over {len(I)} pairs "
                      f"(median error {np.median(errors):.2f}°, {int((~good).sum())} pairs dropped)")
        graph = coo_matrix((np.ones(good.sum()), (I[good], J[good])), shape=(n, n))
        _, labels = connected_components(graph, directed=False)
        sizes = np.bincount(labels[covered], minlength=labels.max() + 1)
        in_part = covered & (labels == np.argmax(sizes))
        part = np.nonzero(in_part)[0]
        reasons = {int(i): "its relative rotations disagree with the averaged ones"
                   for i in np.nonzero(covered & ~in_part)[0]}
        reasons.update({int(i): "no pair of it has a relative pose" for i in np.nonzero(~covered)[0]})
        if len(part) < 2:
            return None, reasons
        kept = {(int(i), int(j)) for i, j in zip(I[good], J[good]) if in_part[i] and in_part[j]}
        matches = {k: self.data.geometries[k].inliers[pairs[k][2]] for k in sorted(kept)}
        centres = self._positions(R, part, matches, normalised, previous)
        model = Model(unified.copy())
        for i in part:
            model.R[int(i)] = R[i]
            model.t[int(i)] = -R[i] @ centres[i]
        return model, reasons

    def _positions(self, R: np.ndarray, part: np.ndarray, matches: dict, normalised: Callable[[int], np.ndarray],
                   previous: Model | None) -> np.ndarray:
        """Camera centres (n_images, 3) of the images in ``part``, by global positioning over the
        tracks of ``matches`` ((i, j) → the pair's matches that fit its relative pose, for the pairs
        that agree with the averaged rotations) seen by at least two of them (``normalised``: image →
        normalised keypoints), started from ``previous``'s distances where it has them (its point of
        the refiner's track of each observation's keypoint). Tracks of the verified matches would
        join points through each wrong match, and a wrong bearing pulls a camera the whole way; the
        refiner's robust triangulation then works on all of them."""
        tracks = build_tracks([len(k) for k in self.data.keypoints], matches)
        in_part = np.zeros(self.n_images, bool)
        in_part[part] = True
        rows = np.nonzero(in_part[tracks.flat[:, 0]])[0]
        owner = tracks.track_of_row[rows]
        seen = np.bincount(owner, minlength=len(tracks.elements))
        keep = seen[owner] >= 2
        rows, owner = rows[keep], owner[keep]
        point_ids, point = np.unique(owner, return_inverse=True)
        images, kp = tracks.flat[rows, 0], tracks.flat[rows, 1]
        bearings = np.empty((len(rows), 3))
        for i in np.unique(images):
            mine = images == i
            uv = normalised(int(i))[kp[mine]]
            rays = np.c_[uv, np.ones(len(uv))] @ R[i]  # world-frame directions: R_i^T x
            bearings[mine] = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        scales = None
        if previous is not None:
            known = np.array([int(i) in previous.R for i in range(self.n_images)])
            refiner_track = np.concatenate(self.refiner.tracks.of_keypoint)[
                np.cumsum([0] + [len(k) for k in self.data.keypoints])[images] + kp]
            ids, which = np.unique(refiner_track, return_inverse=True)  # -1 (no track): no point, NaN
            X = np.array([previous.points.get(int(p), np.full(3, np.nan)) for p in ids])[which]
            C = np.array([-previous.R[i].T @ previous.t[i] if known[i] else np.full(3, np.nan)
                          for i in range(self.n_images)])[images]
            inverse = 1.0 / np.linalg.norm(X - C, axis=1)
            scales = np.where(np.isfinite(inverse), inverse / np.nanmedian(inverse), 1.0)
        centres, _, angles = global_positions(bearings, images, point, self.n_images, len(point_ids), scales=scales)
        self.log.info(f"[sfm] global: positions of {len(part)} images and {len(point_ids)} points from "
                      f"{len(rows)} bearings (median angular residual {np.median(angles):.2f}°)")
        return centres
