"""The dense and fusion stages: ``sparse/0`` → undistorted views → depth maps → ``dense/fused.ply``.

Workspace layout (COLMAP's dense layout where it has one):
    dense/images/NAME.png                          undistorted PINHOLE images at the dense size
    dense/stereo/depth_maps/IMAGE.photometric.bin  depth (COLMAP's name and array format, 0 = none)
    dense/stereo/confidence/IMAGE.ncc.bin          confidence: NCC of the chosen depth (planesweep), or the
                                                   fraction of pairs agreeing with the median (sgbm)
    dense/views.json                               cameras, sources and depth ranges per view
    dense/fused.ply                                fused cloud (colours, normals, supporting views)
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from recon import ReconError
from recon.io.atomic import read_json, write_json
from recon.io.maps import read_colmap_array, write_colmap_array
from recon.io.ply import write_ply


def dense_dir(ws) -> Path:
    return ws.root / "dense"


def clear(ws) -> None:
    ws.remove(dense_dir(ws))


def clear_fusion(ws) -> None:
    ws.remove(dense_dir(ws) / "fused.ply")


def _depth_path(ws, name: str) -> Path:
    return dense_dir(ws) / "stereo" / "depth_maps" / f"{name}.photometric.bin"


def _confidence_path(ws, name: str) -> Path:
    return dense_dir(ws) / "stereo" / "confidence" / f"{name}.ncc.bin"


METHODS = ("planesweep", "sgbm")


def _depth_unit(job: dict) -> tuple[np.ndarray, np.ndarray, str]:
    """One reference view's depth map, in a worker: reads its images, runs SGBM or the plane sweep
    (also for an sgbm view that has no source close enough); returns (depth, confidence, method)."""
    from recon.mvs.planesweep import PlaneSweepOptions, plane_sweep
    from recon.mvs.sgbm import SgbmOptions, sgbm_depth

    def gray(path):
        img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ReconError(f"{path}: cannot be read")
        return img.astype(np.float32)

    sources = [(gray(s["image"]), np.array(s["K"]), np.array(s["R_rel"]), np.array(s["t_rel"]))
               for s in job["sources"]]
    ref, K, depth_range = gray(job["image"]), np.array(job["K"]), tuple(job["depth_range"])
    if job["method"] == "sgbm":
        result = sgbm_depth(ref, K, sources, depth_range, SgbmOptions(**job["sgbm"]))
        if result is not None:
            return (*result, "sgbm")
    return (*plane_sweep(ref, K, sources, depth_range, PlaneSweepOptions(**job["planesweep"])), "planesweep")


def run(ctx) -> dict:
    import pycolmap

    from recon.mvs.views import load_views, select_sources

    ws, opts = ctx.workspace, ctx.options.dense
    if opts.method not in METHODS:
        raise ReconError(f"dense.method {opts.method!r}: one of {', '.join(METHODS)}")
    model = ws.root / "sparse" / "0"
    if not model.is_dir():
        raise ReconError(f"{model}: no sparse model to densify")
    rec = pycolmap.Reconstruction(str(model))
    image_dir = dense_dir(ws) / "images"
    views, points = load_views(rec, ws.images_dir, image_dir, opts.max_image_size)
    select_sources(views, points, opts.num_sources)
    write_json(dense_dir(ws) / "views.json", [{
        "name": v.name, "K": v.K.tolist(), "R": v.R.tolist(), "t": v.t.tolist(), "width": v.width,
        "height": v.height, "sources": [views[s].name for s in v.sources], "depth_range": list(v.depth_range)}
        for v in views])
    sweep = {"window": opts.window, "pixels_per_depth": opts.pixels_per_depth, "max_depths": opts.max_depths,
             "min_ncc": opts.min_ncc}
    jobs = []
    for v in views:
        if not v.sources or v.depth_range[0] <= 0:
            ctx.log.warning(f"[dense] {v.name}: no source views or sparse points; no depth map")
            continue
        if _depth_path(ws, v.name).exists():
            continue  # resumed
        srcs = []
        for s in v.sources:
            src = views[s]
            R_rel = src.R @ v.R.T
            srcs.append({"image": str(image_dir / f"{Path(src.name).stem}.png"), "K": src.K.tolist(),
                         "R_rel": R_rel.tolist(), "t_rel": (src.t - R_rel @ v.t).tolist()})
        jobs.append({"name": v.name, "image": str(image_dir / f"{Path(v.name).stem}.png"), "K": v.K.tolist(),
                     "sources": srcs, "depth_range": list(v.depth_range), "method": opts.method,
                     "planesweep": sweep, "sgbm": {"block_size": opts.block_size}})
    bar = ctx.progress(len(jobs), "depth maps")
    computed_by = {}  # depth maps of this run per method (sgbm views without a close source: plane sweep)
    for job, (depth, ncc, method) in ctx.executor.map_unordered(_depth_unit, jobs):
        computed_by[method] = computed_by.get(method, 0) + 1
        write_colmap_array(_confidence_path(ws, job["name"]), ncc)
        write_colmap_array(_depth_path(ws, job["name"]), np.where(np.isfinite(depth), depth, 0))  # last: marks done
        bar.update(1)
    bar.close()
    valid = [float((read_colmap_array(_depth_path(ws, v.name)) > 0).mean()) for v in views
             if _depth_path(ws, v.name).exists()]
    return {"views": len(views), "depth_maps": len(valid),
            "mean_valid_fraction": round(float(np.mean(valid)), 3) if valid else 0.0,
            "computed_by": computed_by,
            "image_size": [views[0].width, views[0].height] if views else None}


def load_depth_views(ws):
    """The views with depth maps: (names, DepthView list, neighbour index lists)."""
    from recon.mvs.fusion import DepthView

    record = read_json(dense_dir(ws) / "views.json")
    if record is None:
        raise ReconError(f"{dense_dir(ws) / 'views.json'}: missing; run the dense stage first")
    names, views = [], []
    for v in record:
        path = _depth_path(ws, v["name"])
        if not path.exists():
            continue
        depth = read_colmap_array(path)
        depth = np.where(depth > 0, depth, np.inf).astype(np.float32)
        bgr = cv2.imread(str(dense_dir(ws) / "images" / f"{Path(v['name']).stem}.png"), cv2.IMREAD_COLOR)
        views.append(DepthView(np.array(v["K"]), np.array(v["R"]), np.array(v["t"]), depth, bgr[..., ::-1].copy()))
        names.append(v["name"])
    index = {n: i for i, n in enumerate(names)}
    neighbours = [[index[s] for s in v["sources"] if s in index] for v in record if v["name"] in index]
    return names, views, neighbours


def run_fusion(ctx) -> dict:
    from recon.mvs.fusion import FusionOptions, fuse

    ws = ctx.workspace
    names, views, neighbours = load_depth_views(ws)
    if not views:
        raise ReconError("no depth maps to fuse")
    bar = ctx.progress(len(views), "fusion")
    cloud = fuse(views, neighbours, FusionOptions(**dataclasses.asdict(ctx.options.fusion)),
                 progress=lambda n: bar.update(n))
    bar.close()
    if len(cloud) == 0:
        raise ReconError("fusion kept no point: the depth maps do not agree (check the sparse model)")
    write_ply(dense_dir(ws) / "fused.ply", cloud)
    return {"points": len(cloud), "views": len(views),
            "mean_supporting_views": round(float(cloud.scalars["views"].mean()), 2)}
