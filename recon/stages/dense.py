"""The dense stage: ``sparse/N`` → undistorted views → depth maps (``recon.stages.fusion`` then fuses them
into ``dense/fused.ply``).

Every SfM model is densified in its own frame; each view belongs to a part (its model, or its cluster
of a cluster-split model, from ``sparse/clusters.json``), parts are fused separately on the executor
and merged by ICP (``recon.registration``).

Workspace layout (COLMAP's dense layout where it has one):
    dense/images/NAME.png                          undistorted PINHOLE images at the dense size
    dense/stereo/depth_maps/IMAGE.photometric.bin  depth (COLMAP's name and array format, 0 = none)
    dense/stereo/normal_maps/IMAGE.photometric.bin unit normals in the camera frame (patchmatch; 0 = none)
    dense/stereo/confidence/IMAGE.ncc.bin          confidence: NCC of the chosen depth (planesweep, patchmatch),
                                                   or the fraction of pairs agreeing with the median (sgbm)
    dense/stereo/*/IMAGE.geometric.bin, confidence/IMAGE.geometric.ncc.bin
                                                   the same after PatchMatch's geometric-consistency pass
                                                   (``dense.geometric_iterations``); later stages take these
    dense/views.json                               cameras, sources and depth ranges per view
    dense/fused.ply                                fused cloud (colours, normals, supporting views), in the
                                                   frame of sparse/0, with every SfM model that overlaps it
    dense/fused_modelN.ply                         a model that does not overlap model 0, in its own frame
    dense/parts.json                               the transforms of the parts (models, clusters) merged
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from recon import ReconError
from recon.io.atomic import read_json, write_json
from recon.io.maps import read_colmap_array, write_colmap_array


def clear(ws) -> None:
    ws.remove(ws.dense_dir)


def _depth_unit(job: dict) -> dict:
    """One reference view's depth map, in a worker: reads its images, runs PatchMatch (photometric, or
    the geometric pass from the photometric maps of the view and its sources), SGBM or the plane sweep
    (also for an sgbm view that has no source close enough), writes the normals (PatchMatch), the
    confidence and then the depth map (which marks the view done); returns the method and the share of
    pixels with a depth."""
    from recon.mvs.patchmatch import PatchMatchOptions, patchmatch, patchmatch_geometric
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
    result, method = None, job["method"]
    if method == "patchmatch" and "source_depth_paths" in job:
        source_depths = [read_colmap_array(Path(p)) if Path(p).exists() else np.zeros(img.shape, np.float32)
                         for p, (img, *_) in zip(job["source_depth_paths"], sources)]
        depth, confidence, normals = patchmatch_geometric(
            ref, K, sources, depth_range, PatchMatchOptions(**job["patchmatch"]),
            read_colmap_array(Path(job["initial_depth_path"])), read_colmap_array(Path(job["initial_normal_path"])),
            source_depths)
        write_colmap_array(Path(job["normal_path"]), normals)
        result, method = (depth, confidence), "patchmatch-geometric"
    elif method == "patchmatch":
        depth, confidence, normals = patchmatch(ref, K, sources, depth_range, PatchMatchOptions(**job["patchmatch"]),
                                                np.array(job["seeds"]).reshape(-1, 3))
        write_colmap_array(Path(job["normal_path"]), normals)
        result = depth, confidence
    elif method == "sgbm":
        result = sgbm_depth(ref, K, sources, depth_range, SgbmOptions(**job["sgbm"]))
    if result is None:
        slanted = [(np.array(p["normal"]), tuple(p["range"])) for p in job["slanted"]]
        result = plane_sweep(ref, K, sources, depth_range, PlaneSweepOptions(**job["planesweep"]), slanted)
        method = "planesweep"
    depth, confidence = result
    write_colmap_array(Path(job["confidence_path"]), confidence)
    write_colmap_array(Path(job["depth_path"]), np.where(np.isfinite(depth), depth, 0))  # last: marks done
    return {"method": method, "valid": float(np.isfinite(depth).mean())}


def _seeds(view, points: dict) -> list[float]:
    """The view's sparse points as PatchMatch seeds: x, y (COLMAP pixels), depth, flattened."""
    if len(view.point_ids) == 0:
        return []
    X = np.stack([points[i] for i in view.point_ids]) @ view.R.T + view.t
    X = X[X[:, 2] > 0]
    uv = X @ view.K.T
    return np.column_stack([uv[:, :2] / uv[:, 2:], X[:, 2]]).ravel().tolist()


def _model_views(ws, opts, log) -> list[tuple[int, list, dict]]:
    """(model number, views, sparse points) per SfM model to densify: ``sparse/0`` and, with
    ``dense.all_models``, every other model of at least 3 images."""
    import pycolmap

    from recon.mvs.views import load_views

    if not ws.model_dir(0).is_dir():
        raise ReconError(f"{ws.model_dir(0)}: no sparse model to densify")
    numbers = sorted(int(p.name) for p in ws.sparse_dir.iterdir() if p.is_dir() and p.name.isdigit())
    out = []
    for m in numbers if opts.all_models else [0]:
        rec = pycolmap.Reconstruction(str(ws.model_dir(m)))
        if m > 0 and rec.num_reg_images() < 3:
            log.info(f"[dense] model {m}: {rec.num_reg_images()} images, not densified")
            continue
        views, points = load_views(rec, ws.images_dir, ws.dense_images_dir, opts.max_image_size)
        out.append((m, views, points))
    return out


def _part_of(ws) -> dict[str, int]:
    """Image name → cluster of a cluster-split SfM run (``sparse/clusters.json``), else empty."""
    record = read_json(ws.clusters_path)
    return {name: k for k, names in enumerate(record["clusters"]) for name in names} if record else {}


def run(ctx) -> dict:
    from recon.geometry.planes import scene_planes
    from recon.mvs.views import select_sources, slanted_planes

    ws, opts = ctx.workspace, ctx.options.dense
    image_dir = ws.dense_images_dir
    models = _model_views(ws, opts, ctx.log)
    cluster = _part_of(ws)
    sweep = {"window": opts.window, "pixels_per_depth": opts.pixels_per_depth, "max_depths": opts.max_depths,
             "min_ncc": opts.min_ncc}
    patch = {"window": opts.patch_window, "iterations": opts.patch_iterations, "levels": opts.patch_levels,
             "geometric_iterations": opts.geometric_iterations, "min_ncc": opts.min_ncc}
    geometric = opts.method == "patchmatch" and opts.geometric_iterations > 0
    records, jobs, views_jobs = [], [], []
    for m, views, points in models:
        select_sources(views, points, opts.num_sources)
        use_planes = opts.slanted_planes and opts.method == "planesweep"
        planes = scene_planes(np.stack(list(points.values()))) if use_planes and points else []
        for v in views:
            part = f"{m}.{cluster[v.name]}" if m == 0 and v.name in cluster else f"{m}"
            records.append({
                "name": v.name, "model": m, "part": part, "K": v.K.tolist(), "R": v.R.tolist(), "t": v.t.tolist(),
                "width": v.width, "height": v.height, "sources": [views[s].name for s in v.sources],
                "depth_range": list(v.depth_range)})
            if not v.sources or v.depth_range[0] <= 0:
                ctx.log.warning(f"[dense] {v.name}: no source views or sparse points; no depth map")
                continue
            srcs = []
            for s in v.sources:
                src = views[s]
                R_rel = src.R @ v.R.T
                srcs.append({"image": str(image_dir / f"{Path(src.name).stem}.png"), "K": src.K.tolist(),
                             "R_rel": R_rel.tolist(), "t_rel": (src.t - R_rel @ v.t).tolist()})
            resumed = ws.depth_map_path(v.name, "photometric").exists()
            # the slanted planes and seeds serve only the photometric pass: not computed for a resumed view
            slanted = [] if resumed else [{"normal": n.tolist(), "range": list(r)}
                                          for n, r in slanted_planes(v, planes, points)]
            seeds = _seeds(v, points) if opts.method == "patchmatch" and not resumed else []
            job = {"name": v.name, "image": str(image_dir / f"{Path(v.name).stem}.png"), "K": v.K.tolist(),
                   "sources": srcs, "depth_range": list(v.depth_range), "method": opts.method,
                   "planesweep": sweep, "slanted": slanted, "sgbm": {"block_size": opts.block_size},
                   "patchmatch": patch, "seeds": seeds,
                   "normal_path": str(ws.normal_map_path(v.name, "photometric")),
                   "depth_path": str(ws.depth_map_path(v.name, "photometric")),
                   "confidence_path": str(ws.confidence_path(v.name, "photometric"))}
            views_jobs.append((job, [views[s].name for s in v.sources]))
            if not resumed:
                jobs.append(job)
    write_json(ws.views_path, records)
    computed_by = {}  # depth maps of this run per method (sgbm views without a close source: plane sweep)
    valid = {}  # share of each view's pixels with a depth
    _run_depth_units(ctx, jobs, "depth maps", computed_by, valid)
    if geometric:  # every photometric map is written: the second pass reads them
        second = []
        for job, sources in views_jobs:
            name = job["name"]
            if ws.depth_map_path(name, "geometric").exists() or not ws.depth_map_path(name, "photometric").exists():
                continue
            second.append({**job, "initial_depth_path": job["depth_path"], "initial_normal_path": job["normal_path"],
                           "source_depth_paths": [str(ws.depth_map_path(s, "photometric")) for s in sources],
                           "depth_path": str(ws.depth_map_path(name, "geometric")),
                           "normal_path": str(ws.normal_map_path(name, "geometric")),
                           "confidence_path": str(ws.confidence_path(name, "geometric"))})
        _run_depth_units(ctx, second, "geometric depth maps", computed_by, valid)
    for r in records:  # resumed views: read one at a time
        if r["name"] not in valid and ws.depth_map_path(r["name"]).exists():
            valid[r["name"]] = float((read_colmap_array(ws.depth_map_path(r["name"])) > 0).mean())
    valid = list(valid.values())
    return {"views": len(records), "models": len(models), "parts": len({r["part"] for r in records}),
            "depth_maps": len(valid),
            "mean_valid_fraction": round(float(np.mean(valid)), 3) if valid else 0.0,
            "computed_by": computed_by,
            "image_size": [records[0]["width"], records[0]["height"]] if records else None}


def _run_depth_units(ctx, jobs: list[dict], label: str, computed_by: dict, valid: dict) -> None:
    """Run depth units on the executor with a progress bar; count them per method in ``computed_by`` and
    keep each view's share of pixels with a depth in ``valid`` (the latest pass's)."""
    bar = ctx.progress(len(jobs), label)
    for done, (job, result) in enumerate(ctx.executor.map_unordered(_depth_unit, jobs), 1):
        computed_by[result["method"]] = computed_by.get(result["method"], 0) + 1
        valid[job["name"]] = result["valid"]
        bar.update(1)
        ctx.log.debug(f"[dense] {job['name']}: {result['method']}, {result['valid']:.0%} of its pixels "
                      f"with a depth ({done}/{len(jobs)})")
    bar.close()


class DepthViews(Sequence):
    """The views with depth maps, read from the workspace each time one is indexed (fusion and meshing
    hold a few at a time, not the whole set)."""

    def __init__(self, ws, record: list[dict]):
        self._ws, self._record = ws, record

    def __len__(self) -> int:
        return len(self._record)

    def __getitem__(self, i):
        from recon.mvs.fusion import DepthView

        v, ws = self._record[i], self._ws
        depth = read_colmap_array(ws.depth_map_path(v["name"]))
        depth = np.where(depth > 0, depth, np.inf).astype(np.float32)
        image = ws.dense_images_dir / f"{Path(v['name']).stem}.png"
        bgr = cv2.imread(str(image), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ReconError(f"{image}: cannot be read")
        has_confidence = ws.confidence_path(v["name"]).exists()
        confidence = read_colmap_array(ws.confidence_path(v["name"])) if has_confidence else None
        R = np.array(v["R"])
        normals = None
        if ws.normal_map_path(v["name"]).exists():  # PatchMatch's, camera frame → world (Rᵀ n, row-wise)
            normals = (read_colmap_array(ws.normal_map_path(v["name"])) @ R).astype(np.float32)
        return DepthView(np.array(v["K"]), R, np.array(v["t"]), depth, bgr[..., ::-1].copy(), normals=normals,
                         confidence=confidence)


def load_depth_views(ws, references: list[str] | None = None) -> tuple[list[str], DepthViews, list[list[int]]]:
    """The views with depth maps — all, or ``references`` and their sources: (names, the views, read on
    demand, neighbour index lists)."""
    record = read_json(ws.views_path)
    if record is None:
        raise ReconError(f"{ws.views_path}: missing; run the dense stage first")
    if references is not None:
        wanted = set(references) | {s for v in record if v["name"] in set(references) for s in v["sources"]}
        record = [v for v in record if v["name"] in wanted]
    record = [v for v in record if ws.depth_map_path(v["name"]).exists()]
    names = [v["name"] for v in record]
    index = {n: i for i, n in enumerate(names)}
    neighbours = [[index[s] for s in v["sources"] if s in index] for v in record]
    return names, DepthViews(ws, record), neighbours
