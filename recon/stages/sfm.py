"""The sfm stage: database → incremental mapper → ``sparse/N`` COLMAP binary models (0 the largest).

A cluster-split run (recon.sfm.clusters) also writes ``sparse/clusters.json``: model 0's images per
view-graph part, which the fusion stage fuses and aligns part by part.
"""

from __future__ import annotations

import shutil

import numpy as np
import pycolmap

from recon import ReconError
from recon.camera.projection import from_unified, to_unified
from recon.io.atomic import fsync_folder, write_json
from recon.io.colmap_model import write_reconstruction
from recon.sfm.clusters import clustered_sfm
from recon.sfm.mapper import (
    IncrementalMapper,
    Model,
    SfmInput,
    SfmResult,
    load_compiled_loops,
)
from recon.workspace import Workspace


def start_up() -> None:
    """The mapper's compiled loops, loaded before the stage's timer starts (``load_compiled_loops``)."""
    load_compiled_loops()


def clear(ws: Workspace) -> None:
    ws.remove(ws.sparse_dir)


def load_input(db) -> tuple[SfmInput, list, list]:
    images = db.images()
    cameras = db.cameras()
    cam_ids = sorted(cameras)
    cam_index = {cid: k for k, cid in enumerate(cam_ids)}
    img_index = {im.image_id: k for k, im in enumerate(images)}
    geoms = {}
    for (a, b), g in db.two_view_geometries().items():
        if len(g.inliers):
            i, j = img_index[a], img_index[b]
            geoms[(i, j)] = g  # a < b by database order; inliers index (a, b)
    data = SfmInput(
        keypoints=[db.read_keypoints(im.image_id)[:, :2].astype(np.float64) for im in images],
        image_camera=np.array([cam_index[im.camera_id] for im in images]),
        camera_models=[cameras[c].model_id for c in cam_ids],
        camera_unified=np.stack([to_unified(cameras[c].model_id, cameras[c].params) for c in cam_ids]),
        geometries=geoms,
    )
    return data, images, [cameras[c] for c in cam_ids]


def point_errors(model: Model, result: SfmResult, data: SfmInput) -> dict[int, float]:
    """Mean reprojection error (pixels) of each point over its active observations."""
    from recon.camera.projection import project

    ids = list(model.points)
    if not ids:
        return {}
    rows, owner = result.tracks.active_rows(ids, model.active)
    el = result.tracks.flat[rows]
    images = sorted(model.R)
    R, t = np.zeros((len(data.keypoints), 3, 3)), np.zeros((len(data.keypoints), 3))
    R[images] = np.stack([model.R[i] for i in images])
    t[images] = np.stack([model.t[i] for i in images])
    X = np.stack([model.points[p] for p in ids])[owner]
    pix = project(np.einsum("nij,nj->ni", R[el[:, 0]], X) + t[el[:, 0]], model.unified[data.image_camera[el[:, 0]]])
    errors = (np.bincount(owner, np.linalg.norm(pix - data.pixels(el), axis=1), len(ids))
              / np.bincount(owner, minlength=len(ids)))
    return dict(zip(ids, errors.tolist()))


def to_pycolmap(model: Model, result: SfmResult, data: SfmInput, images, cameras):
    """A pycolmap.Reconstruction of one model (trivial rigs and frames, as COLMAP 4 writes them)."""
    from recon.camera import MODEL_NAMES

    rec = pycolmap.Reconstruction()
    used_cams = sorted({int(data.image_camera[i]) for i in model.R})
    for c in used_cams:
        cam = cameras[c]
        rec.add_camera_with_trivial_rig(pycolmap.Camera(
            model=MODEL_NAMES[cam.model_id], width=cam.width, height=cam.height,
            params=from_unified(cam.model_id, model.unified[c]), camera_id=cam.camera_id))
    for i in sorted(model.R):
        im = images[i]
        image = pycolmap.Image(name=im.name, keypoints=data.keypoints[i], camera_id=im.camera_id, image_id=im.image_id)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(model.R[i]), model.t[i])
        rec.add_image_with_trivial_frame(image, pose)
    errors = point_errors(model, result, data)
    for p, X in model.points.items():
        el = result.tracks.elements[p][model.active[p]]
        track = pycolmap.Track([pycolmap.TrackElement(images[i].image_id, int(k)) for i, k in el])
        pid = rec.add_point3D(X, track)
        rec.point3D(pid).error = errors[p]
    return rec, errors


def run(ctx) -> dict:
    ws, opts = ctx.workspace, ctx.options.sfm
    with ws.database() as db:
        data, images, cameras = load_input(db)
    if opts.mapper == "incremental" and opts.max_cluster_size and len(images) > opts.max_cluster_size:
        result = clustered_sfm(data, opts, ctx.executor, ctx.log)
    else:
        bar = ctx.progress(len(images), "sfm")
        if opts.mapper == "global":  # one step: every image of the model at once; imported only here
            from recon.sfm.global_mapper import GlobalMapper

            result = GlobalMapper(data, opts, ctx.log, progress=bar.update).run()
        else:  # one image at a time
            result = IncrementalMapper(data, opts, ctx.log, progress=lambda n: bar.update(1)).run()
        bar.close()
    sparse = ws.sparse_dir
    tmp = ws.root / ".sparse.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    stats = []
    for n, model in enumerate(result.models):
        rec, errors = to_pycolmap(model, result, data, images, cameras)
        try:
            rec.extract_colors_for_all_images(str(ws.images_dir))
        except Exception as exc:  # colours are cosmetic; a failure must not lose the model
            ctx.log.warning(f"[sfm] colours not extracted: {exc}")
        write_reconstruction(rec, tmp / str(n))
        track_lengths = [int(model.active[p].sum()) for p in model.points]
        stats.append({
            "model": n,
            "registered_images": len(model.R),
            "points": len(model.points),
            "mean_track_length": float(np.mean(track_lengths)) if track_lengths else 0.0,
            "mean_reprojection_error": float(np.mean(list(errors.values()))) if errors else 0.0,
            "ba_seconds": round(model.ba_seconds, 2),
            "ba_runs": model.ba_runs,
            "cameras": {cameras[c].camera_id: from_unified(cameras[c].model_id, model.unified[c]).tolist()
                        for c in sorted({int(data.image_camera[i]) for i in model.R})},
        })
    if result.parts and tmp.exists():  # for the dense stage's per-cluster fusion (recon.stages.fusion)
        write_json(tmp / "clusters.json", {"model": 0, "clusters": [[images[i].name for i in p] for p in result.parts]})
    unregistered = {images[i].name: reason for i, reason in result.unregistered.items()}
    for name, reason in unregistered.items():
        ctx.log.warning(f"[sfm] {name} not registered: {reason}")
    if not result.models:
        raise ReconError(f"sfm built no model: {result.failure or 'no image could be registered'}")
    shutil.rmtree(sparse, ignore_errors=True)
    tmp.rename(sparse)
    fsync_folder(ws.root)
    return {
        "models": len(result.models),
        "registered": stats[0]["registered_images"] if stats else 0,
        "images": len(images),
        "points": stats[0]["points"] if stats else 0,
        "mean_reprojection_error": round(stats[0]["mean_reprojection_error"], 4) if stats else None,
        "model_statistics": stats,
        "unregistered": unregistered,
    }
