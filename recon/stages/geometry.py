"""The geometry stage: self-calibration of untrusted focal lengths (``recon.geometry.focal``), then
two-view verification of every matched pair (``recon.geometry.verification``), with guided matching
along the epipolar lines for pairs with few inliers, in parallel over pairs, resumable per pair."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.camera import calibration_matrix, with_focal
from recon.config import GeometryOptions, MatchOptions
from recon.executor import chunk_size
from recon.features.match import epipole_inside, guided_matches, unit_descriptors
from recon.geometry.focal import refine_focal, self_calibrate_focal
from recon.geometry.verification import fundamental_and_homography, verify_matches
from recon.graph import match_graph_statistics
from recon.io.database import (
    Database,
    TwoViewConfig,
    clear_read_cache,
    pair_id,
    pair_ids,
    read_cached,
)
from recon.workspace import Workspace

_TWO_VIEW_POSES = (TwoViewConfig.CALIBRATED, TwoViewConfig.UNCALIBRATED)  # an F (and E) that guides matching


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
