"""Two-view geometric verification with OpenCV USAC, classified like COLMAP, and focal self-calibration.

For each matched pair: F and H (pixels), and E (normalised coordinates) when both cameras have a trusted
focal length. Configuration (``TwoViewConfig``, COLMAP's values): CALIBRATED when E explains nearly as many
matches as F, else UNCALIBRATED; PLANAR / PANORAMIC (calibrated) or PLANAR_OR_PANORAMIC (uncalibrated)
when H explains most of them; DEGENERATE when too few inliers. Only the inliers of the chosen model are
stored, with F, E, H and the relative pose ``cam2_from_cam1`` (unit translation) where E was found.
E starts from ``K2ᵀ F K1`` on F's inliers unless H holds most of them (then USAC's five-point solver),
and is refined on the inliers. A pair with few inliers is matched again along its epipolar lines
(``match.guided_matches``).

A camera whose focal length is only the 1.2 × size guess is self-calibrated first: the focal that makes
``E = Kᵀ F K`` closest to an essential matrix (two equal singular values) over the non-planar pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from recon.camera import calibration_matrix, with_focal
from recon.config import GeometryOptions, MatchOptions
from recon.executor import chunk_size
from recon.features.match import epipole_inside, guided_matches, unit_descriptors
from recon.geometry import rotmat_to_quat
from recon.graph import UnionFind
from recon.geometry.two_view import essential_from_pose, refine_relative_pose, refine_relative_poses, sampson_errors
from recon.io.database import (
    Database, TwoViewConfig, TwoViewGeometry, clear_read_cache, pair_id, pair_ids, read_cached,
)
from recon.workspace import Workspace

_TWO_VIEW_POSES = (TwoViewConfig.CALIBRATED, TwoViewConfig.UNCALIBRATED)  # an F (and E) that guides matching



def _usac(method: str) -> int:
    return {"magsac": cv2.USAC_MAGSAC, "lo-ransac": cv2.USAC_DEFAULT, "ransac": cv2.RANSAC}[method]


def max_iterations(n: int, sample_size: int, opts: GeometryOptions) -> int:
    """RANSAC iterations for ``n`` matches: ``opts.max_iters``, or fewer when even the fewest inliers a pair
    is accepted with (``min_num_inliers``, ``min_inlier_ratio``) are a large share of the matches.

    A model with m inliers among n is drawn (all ``sample_size`` from the inliers) with probability
    p = C(m, s) / C(n, s) per iteration; log(1 - confidence) / log(1 - p) iterations find it with the
    set confidence. A pair with a model of fewer inliers is rejected anyway. Without the bound, pairs
    with 15–40 chance matches (79 of temple's 120) run all 10 000 iterations: 75 % of the verification."""
    m = max(opts.min_num_inliers, int(np.ceil(opts.min_inlier_ratio * n)))
    if m >= n:
        return 1
    p = np.prod([(m - k) / (n - k) for k in range(sample_size)])  # < 1: m < n
    if p <= 0:  # fewer acceptable inliers than a sample
        return opts.max_iters
    needed = np.log(1 - opts.confidence) / np.log1p(-p)
    return int(min(opts.max_iters, max(1, np.ceil(needed))))


def estimate_fundamental(p1, p2, opts: GeometryOptions):
    """F (x2ᵀ F x1 = 0, pixels) and the inlier mask; (None, empty) when it fails."""
    if len(p1) < 8:
        return None, np.zeros(len(p1), bool)
    F, mask = cv2.findFundamentalMat(p1, p2, _usac(opts.method), opts.max_error, opts.confidence,
                                     max_iterations(len(p1), 7, opts))
    if F is None or F.shape != (3, 3):
        return None, np.zeros(len(p1), bool)
    return F, mask.ravel().astype(bool)


def estimate_homography(p1, p2, opts: GeometryOptions):
    if len(p1) < 4:
        return None, np.zeros(len(p1), bool)
    H, mask = cv2.findHomography(p1, p2, _usac(opts.method), opts.max_error,
                                 maxIters=max_iterations(len(p1), 4, opts), confidence=opts.confidence)
    if H is None:
        return None, np.zeros(len(p1), bool)
    return H, mask.ravel().astype(bool)


def estimate_essential(n1, n2, focal: float, opts: GeometryOptions, start=None):
    """E, inlier mask, and cam2_from_cam1 (R, unit t) from normalised image coordinates.

    A first E and inliers, from USAC or ``start`` (an essential matrix and the matches to refine it
    on: those of a fundamental matrix, without a dominant plane); the pose is then refined on those
    inliers (robust Sampson error) and the inliers re-selected with the refined E.
    """
    if len(n1) < 5:
        return None, np.zeros(len(n1), bool), None, None
    threshold = opts.max_error / focal
    if start is not None:
        E, mask = start
    else:
        E, mask = cv2.findEssentialMat(n1, n2, np.eye(3), _usac(opts.method), opts.confidence, threshold,
                                       maxIters=max_iterations(len(n1), 5, opts))
        if E is None or E.shape != (3, 3):
            return None, np.zeros(len(n1), bool), None, None
        mask = mask.ravel().astype(bool)
    inliers = np.flatnonzero(mask)
    # the pose from an even sample of the inliers: 100 for the cheirality vote, 500 to refine it on
    vote, fit = (inliers[:: max(1, len(inliers) // k)] for k in (100, 500))
    _, R, t, _ = cv2.recoverPose(E, n1[vote], n2[vote], np.eye(3))
    R, t = refine_relative_pose(n1[fit], n2[fit], R, t.ravel(), scale=1.0 / focal)
    E = essential_from_pose(R, t)
    mask = np.abs(sampson_errors(E, n1, n2)) < threshold
    return E, mask, R, t


def fundamental_and_homography(x1, x2, opts: GeometryOptions):
    """(F, F's inlier mask, H, H's inlier mask) of matched pixel coordinates."""
    return (*estimate_fundamental(x1, x2, opts), *estimate_homography(x1, x2, opts))


def normalise(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    return (points - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])


def verify_matches(p1, p2, matches, K1, K2, opts: GeometryOptions, fh=None) -> TwoViewGeometry:
    """Two-view geometry of matched points ``p1[matches[:, 0]]`` ↔ ``p2[matches[:, 1]]`` (pixels).

    ``K1``/``K2`` are given when the focal lengths are trusted (then E is estimated). ``fh``: F, its
    inlier mask, H and its mask already estimated from these matches (by the self-calibration pass).
    """
    n = len(matches)
    empty = TwoViewGeometry(TwoViewConfig.DEGENERATE, np.zeros((0, 2), np.uint32))
    if n < opts.min_num_inliers:
        return empty
    x1 = p1[matches[:, 0]].astype(np.float64)
    x2 = p2[matches[:, 1]].astype(np.float64)
    F, f_mask, H, h_mask = fh if fh is not None else fundamental_and_homography(x1, x2, opts)
    n_f, n_h = int(f_mask.sum()), int(h_mask.sum())
    E = R = t = None
    n_e, e_mask = 0, np.zeros(n, bool)
    if K1 is not None and K2 is not None:
        n1, n2 = normalise(x1, K1), normalise(x2, K2)
        focal = (K1[0, 0] + K1[1, 1] + K2[0, 0] + K2[1, 1]) / 4
        # F determines E unless a plane holds most matches (then the five-point solver is needed)
        start = None
        if F is not None and n_f >= max(opts.min_num_inliers, 8) and n_h < opts.max_h_inlier_ratio * n_f:
            start = K2.T @ F @ K1, f_mask
        E, e_mask, R, t = estimate_essential(n1, n2, focal, opts, start)
        n_e = int(e_mask.sum())
    min_inliers = max(opts.min_num_inliers, opts.min_inlier_ratio * n)
    if E is not None and n_e >= min_inliers and n_e >= opts.min_e_f_inlier_ratio * n_f:
        config, mask, n_best = TwoViewConfig.CALIBRATED, e_mask, n_e
    elif F is not None and n_f >= min_inliers:
        config, mask, n_best = TwoViewConfig.UNCALIBRATED, f_mask, n_f
        R = t = None
    else:
        return empty
    if H is not None and n_h > opts.max_h_inlier_ratio * n_best:
        if config == TwoViewConfig.CALIBRATED:
            # K2⁻¹ H K1 = R + t nᵀ / d: a rotation (equal singular values) when the baseline is nil
            s = np.linalg.svd(np.linalg.inv(K2) @ H @ K1, compute_uv=False)
            pure_rotation = s[0] / s[2] - 1 < 2 * np.radians(opts.panoramic_max_angle_deg)
            config = TwoViewConfig.PANORAMIC if pure_rotation else TwoViewConfig.PLANAR
        else:
            config = TwoViewConfig.PLANAR_OR_PANORAMIC
        if config != TwoViewConfig.CALIBRATED and n_h >= n_best:
            mask = h_mask
    geom = TwoViewGeometry(config, matches[mask].astype(np.uint32), F, E, H)
    if R is not None:
        geom.qvec, geom.tvec = rotmat_to_quat(R), np.asarray(t, float)
    return geom


def self_calibrate_focal(fundamentals: list[np.ndarray], width: int, height: int,
                         weights: list[float]) -> dict | None:
    """Focal length (pixels) shared by both views of every F, principal point at the image centre.

    Minimises the weighted median over pairs of (s1 - s2) / (s1 + s2), the singular values of
    ``Kᵀ F K``. Returns ``{"focal", "cost", "sharpness"}`` — sharpness is the cost at focal / 1.5 and
    × 1.5 over the cost at the minimum, near 1 when the views cannot tell the focal (e.g. all optical
    axes through one point, as on a ring around an object) — or None with fewer than three pairs.
    """
    if len(fundamentals) < 3:
        return None
    size = max(width, height)
    cx, cy = width / 2.0, height / 2.0
    w = np.asarray(weights, float)

    stack = np.asarray(fundamentals, float)

    def cost(f: float) -> float:
        K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        s = np.linalg.svd(K.T @ stack @ K, compute_uv=False)
        c = (s[:, 0] - s[:, 1]) / np.maximum(s[:, 0] + s[:, 1], 1e-300)
        order = np.argsort(c)
        cum = np.cumsum(w[order])
        return float(c[order][np.searchsorted(cum, cum[-1] / 2)])

    grid = np.geomspace(0.3, 8.0, 160) * size
    costs = np.array([cost(f) for f in grid])
    i = int(np.argmin(costs))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    fine = np.linspace(lo, hi, 41)
    fine_costs = np.array([cost(f) for f in fine])
    j = int(np.argmin(fine_costs))
    focal, best = float(fine[j]), float(fine_costs[j])
    sharpness = min(cost(focal / 1.5), cost(focal * 1.5)) / max(best, 1e-12)
    return {"focal": focal, "cost": best, "sharpness": float(sharpness)}


@dataclass
class FocalCurveTask:
    """One pair's inlier sample (pixels) and the trial focal lengths of ``focal_cost_curve``."""
    x1: np.ndarray
    x2: np.ndarray
    focals: np.ndarray
    cx: float
    cy: float
    max_error: float


def focal_cost_curve(task: FocalCurveTask) -> np.ndarray:
    """A pair's Cauchy-robust Sampson cost (1 px scale) at each trial focal, its relative pose refined at
    each (all at once, from the pose RANSAC finds at the middle focal). Zeros when no essential matrix
    is found."""
    focals = np.asarray(task.focals, float)
    centre = np.array([task.cx, task.cy])
    n1 = (task.x1 - centre) / focals[:, None, None]  # (k, n, 2)
    n2 = (task.x2 - centre) / focals[:, None, None]
    middle = len(focals) // 2
    f = focals[middle]
    E, _ = cv2.findEssentialMat(n1[middle], n2[middle], np.eye(3), cv2.RANSAC, 0.999, task.max_error / f)
    if E is None or E.shape != (3, 3):
        return np.zeros(len(focals))
    _, R, t, _ = cv2.recoverPose(E, n1[middle], n2[middle], np.eye(3))
    Rs, ts = refine_relative_poses(n1, n2, R, t.ravel(), 1.0 / focals)
    r = np.array([sampson_errors(essential_from_pose(Rk, tk), a, b) for Rk, tk, a, b in zip(Rs, ts, n1, n2)])
    return np.log1p((r * focals[:, None]) ** 2).sum(axis=1)


def _parabola_vertex(values: np.ndarray, j: int) -> float:
    """Offset (in grid steps, within ±1) of the vertex of the parabola through ``values[j - 1 : j + 2]``."""
    c0, c1, c2 = values[j - 1 : j + 2]
    curvature = c0 - 2 * c1 + c2
    return float(np.clip(0.5 * (c0 - c2) / curvature, -1, 1)) if curvature > 0 else 0.0


def refine_focal(executor, points: list[tuple[np.ndarray, np.ndarray]], weights: list[float], focal: float,
                 cx: float, cy: float, opts: GeometryOptions) -> float:
    """Refine a self-calibrated focal by minimising the robust Sampson error (pixels) of the best 15 pairs,
    each with its own refined relative pose, over focal lengths within -20 %/+25 %: the summed cost on
    a grid of 7 focals (7.7 % apart) and the vertex of the parabola (in log-focal) through the best of
    them and its neighbours, then again on three focals 1.5 % apart about that vertex. The pairs run in
    parallel on ``executor``."""
    best = np.argsort(weights)[::-1][:15]

    def total(focals: np.ndarray) -> np.ndarray:
        tasks = [FocalCurveTask(points[i][0], points[i][1], focals, cx, cy, opts.max_error) for i in best]
        return sum(curve for _, curve in executor.map_unordered(focal_cost_curve, tasks))

    coarse = focal * np.geomspace(0.8, 1.25, 7)
    costs = total(coarse)
    j = int(np.clip(np.argmin(costs), 1, len(coarse) - 2))
    centre = coarse[j] * (coarse[1] / coarse[0]) ** _parabola_vertex(costs, j)
    fine = centre * 1.015 ** np.array([-1.0, 0.0, 1.0])
    return float(centre * 1.015 ** _parabola_vertex(total(fine), 1))


@dataclass
class VerifyTask:
    database: str
    image_id1: int
    image_id2: int
    K1: np.ndarray | None
    K2: np.ndarray | None
    options: GeometryOptions
    fundamental_only: bool = False
    match_options: MatchOptions | None = None
    sizes: tuple[tuple[int, int], tuple[int, int]] | None = None  # (width, height) of both images
    fh: tuple | None = None  # F, mask, H, mask from the self-calibration pass (the same matches)


def _positions(keypoints: np.ndarray) -> np.ndarray:
    return keypoints[:, :2].astype(np.float64)


def _points(database: str, image_id: int) -> np.ndarray:
    return read_cached(database, "keypoints", image_id, _positions)


def verify_pair(task: VerifyTask):
    with Database(task.database, readonly=True) as db:
        matches = db.read_matches(task.image_id1, task.image_id2)
    p1, p2 = _points(task.database, task.image_id1), _points(task.database, task.image_id2)
    if task.fundamental_only:
        if len(matches) < task.options.min_num_inliers:
            return None
        x1, x2 = p1[matches[:, 0]], p2[matches[:, 1]]
        fh = fundamental_and_homography(x1, x2, task.options)
        F, f_mask, _, h_mask = fh
        keep = np.nonzero(f_mask)[0][:: max(1, int(f_mask.sum()) // 300)]  # a sample for focal refinement
        return F, int(f_mask.sum()), int(h_mask.sum()), x1[keep], x2[keep], fh
    geom = verify_matches(p1, p2, matches, task.K1, task.K2, task.options, task.fh)
    if (task.options.guided_matching and task.match_options is not None and geom.F is not None
            and geom.config in _TWO_VIEW_POSES and len(geom.inliers) < task.options.guided_below
            and not (task.sizes and epipole_inside(geom.F, *task.sizes, task.options.guided_epipole_margin))):
        # without the first pass's reference: with it the temple's weak pairs keep fewer matches (7 778
        # verified inliers, not 9 632) and our SfM's AUC@5 there (unknown focal) falls from 96 to 58
        d1 = read_cached(task.database, "descriptors", task.image_id1, unit_descriptors)
        d2 = read_cached(task.database, "descriptors", task.image_id2, unit_descriptors)
        guided = guided_matches(p1, p2, d1, d2, geom.F, task.options.max_error, task.match_options)
        if len(guided) > len(geom.inliers):
            regeom = verify_matches(p1, p2, guided, task.K1, task.K2, task.options)
            if regeom.config in _TWO_VIEW_POSES and len(regeom.inliers) > len(geom.inliers):
                geom = regeom
    return geom


def clear(ws: Workspace) -> None:
    """Remove the verified geometries and restore the cameras that self-calibration changed."""
    if not ws.database_path.exists():
        return
    with ws.database() as db:
        db.clear_two_view_geometries()
        _restore_cameras(ws, db)


def _restore_cameras(ws: Workspace, db: Database) -> None:
    """The cameras as ingest wrote them (self-calibration changes untrusted focals)."""
    if ws.ingest_path.exists():
        for cam in ws.read_ingest()["cameras"]:
            db.update_camera(cam["camera_id"], np.array(cam["params"]), cam["prior_focal_length"])


def _self_calibrate(ctx, db, images, pairs) -> tuple[list[dict], dict]:
    """Self-calibrate each untrusted camera from the pairs inside it; updates the database. Returns the
    report and, per pair id, the F and H estimated on the way (the verification reuses them)."""
    opts = ctx.options.geometry
    cameras = db.cameras()
    untrusted = {cid for cid, cam in cameras.items() if not cam.prior_focal_length}
    camera_of = {im.image_id: im.camera_id for im in images}
    report, estimated = [], {}
    if not opts.self_calibrate or not untrusted:
        return report, estimated
    tasks = [
        VerifyTask(str(ctx.workspace.database_path), a, b, None, None, opts, fundamental_only=True)
        for a, b in pairs
        if camera_of[a] == camera_of[b] and camera_of[a] in untrusted
    ]
    per_camera: dict[int, tuple[list, list, list]] = {cid: ([], [], []) for cid in untrusted}
    with ctx.progress(len(tasks), "self-calibration") as bar:
        chunk = chunk_size(len(tasks), ctx.executor.workers)
        for task, result in ctx.executor.map_unordered(verify_pair, tasks, chunk):
            bar.update()
            if result is None:
                continue
            estimated[pair_id(task.image_id1, task.image_id2)] = result[5]
            if result[0] is None:
                continue
            F, n_f, n_h, x1, x2, _ = result
            if n_f >= max(opts.min_num_inliers, 30) and n_h < opts.max_h_inlier_ratio * n_f:
                per_camera[camera_of[task.image_id1]][0].append(F)
                per_camera[camera_of[task.image_id1]][1].append(n_f)
                per_camera[camera_of[task.image_id1]][2].append((x1, x2))
    for cid, (Fs, weights, points) in per_camera.items():
        cam = cameras[cid]
        K = calibration_matrix(cam.model_id, cam.params)
        found = self_calibrate_focal(Fs, cam.width, cam.height, weights)
        entry = {"camera_id": cid, "prior_focal": float(K[0, 0]), "pairs": len(Fs), "accepted": False}
        if found is not None:
            entry.update(found)
            size = max(cam.width, cam.height)
            # accept only a clear, sharp minimum inside the searched range
            entry["accepted"] = (found["cost"] < 0.05 and found["sharpness"] >= opts.self_calibration_sharpness
                                 and 0.35 * size < found["focal"] < 7.5 * size)
        if entry["accepted"]:
            found["focal"] = refine_focal(ctx.executor, points, weights, found["focal"], cam.width / 2.0,
                                          cam.height / 2.0, opts)
            entry["refined_focal"] = found["focal"]
            db.update_camera(cid, with_focal(cam.model_id, cam.params, found["focal"]), True)
            ctx.log.info(f"[geometry] camera {cid}: self-calibrated focal {found['focal']:.1f} px "
                         f"(prior {K[0, 0]:.1f} px, {len(Fs)} pairs, sharpness {found['sharpness']:.1f})")
        else:
            ctx.log.info(f"[geometry] camera {cid}: focal not observable from the two-view geometries "
                         f"({len(Fs)} pairs, sharpness {entry.get('sharpness', 0):.2f}); keeping the prior "
                         f"{K[0, 0]:.1f} px, to be refined by SfM")
        report.append(entry)
    return report, estimated


def run(ctx) -> dict:
    ws, opts = ctx.workspace, ctx.options.geometry
    clear_read_cache()  # in-process runs: features may have changed since the last run (pools are per run)
    with ws.database() as db:
        images = db.images()
        pairs = [pair_ids(pid) for pid in sorted(db.matched_pair_ids())]
        done = db.verified_pair_ids()
        if not done:  # self-calibration starts from ingest's priors, also when resuming a killed run
            _restore_cameras(ws, db)
        calibration, estimated = ([], {}) if done else _self_calibrate(ctx, db, images, pairs)
        cameras = db.cameras()
        camera_of = {im.image_id: im.camera_id for im in images}

        def K(image_id):
            cam = cameras[camera_of[image_id]]
            return calibration_matrix(cam.model_id, cam.params) if cam.prior_focal_length else None

        def size(image_id):
            cam = cameras[camera_of[image_id]]
            return cam.width, cam.height

        todo = [
            VerifyTask(str(ws.database_path), a, b, K(a), K(b), opts, match_options=ctx.options.matches,
                       sizes=(size(a), size(b)), fh=estimated.get(pair_id(a, b)))
            for a, b in pairs
            if pair_id(a, b) not in done
        ]
        with ctx.progress(len(todo), "geometry") as bar:
            chunk = chunk_size(len(todo), ctx.executor.workers)
            for task, geom in ctx.executor.map_unordered(verify_pair, todo, chunk):
                db.write_two_view_geometry(task.image_id1, task.image_id2, geom)
                bar.update()
        stats = match_graph_statistics(db.two_view_geometries(), [im.image_id for im in images], opts)
    stats["self_calibration"] = calibration
    return stats


def match_graph_statistics(geoms: dict, image_ids: list[int], opts: GeometryOptions) -> dict:
    """Pairs tried and verified, inliers per verified pair (median, p10), configurations, components."""
    verified = {k: g for k, g in geoms.items()
                if g.config != TwoViewConfig.DEGENERATE and len(g.inliers) >= opts.min_num_inliers}
    inliers = np.array([len(g.inliers) for g in verified.values()])
    sizes = sorted(connected_component_sizes(image_ids, list(verified)), reverse=True)
    configs: dict[str, int] = {}
    for g in geoms.values():
        name = TwoViewConfig(g.config).name.lower()
        configs[name] = configs.get(name, 0) + 1
    return {
        "pairs_tried": len(geoms),
        "pairs_verified": len(verified),
        "inliers_median": float(np.median(inliers)) if len(inliers) else 0.0,
        "inliers_p10": float(np.percentile(inliers, 10)) if len(inliers) else 0.0,
        "connected_components": len(sizes),
        "component_sizes": sizes,
        "configurations": configs,
    }


def connected_component_sizes(nodes: list, edges: list[tuple]) -> list[int]:
    """Sizes of the connected components of an undirected graph."""
    sets = UnionFind(nodes)
    for a, b in edges:
        sets.union(a, b)
    return [len(g) for g in sets.groups()]
