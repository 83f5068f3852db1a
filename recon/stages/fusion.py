"""The fusion stage: each part's depth maps (a model, or a cluster of a cluster-split model) fused on the
executor (``recon.mvs.fusion``), parts of one model aligned by ICP, other models registered onto model 0
(``recon.registration``); writes ``dense/fused.ply``, ``dense/fused_modelN.ply`` and ``dense/parts.json``
(layout in ``recon.stages.dense``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon import ReconError
from recon.io.atomic import read_json, write_json
from recon.io.ply import write_ply
from recon.stages.dense import load_depth_views


def clear(ws) -> None:
    ws.remove(ws.fused_path)


@dataclass
class FusionTask:
    """One part's fusion: its reference views are fused, checked against their sources (any part)."""

    workspace: str
    part: str
    references: list[str]
    options: dict


def fuse_part(task: FusionTask):
    """A part's fused cloud (a work unit; the driver writes it)."""
    from recon.mvs.fusion import FusionOptions, fuse
    from recon.workspace import Workspace

    names, views, neighbours = load_depth_views(Workspace(Path(task.workspace)), task.references)
    wanted = set(task.references)
    references = [i for i, n in enumerate(names) if n in wanted]
    return fuse(views, neighbours, FusionOptions(**task.options), references=references)


def run(ctx) -> dict:
    """Fuse each part (a model, or a cluster of a cluster-split model) on the executor; parts of one
    model are aligned by ICP, other models are registered onto model 0 (FPFH + RANSAC, ICP, with
    scale) and kept apart when they do not overlap it."""
    ws, opts = ctx.workspace, ctx.options.fusion
    record = read_json(ws.views_path)
    if record is None:
        raise ReconError(f"{ws.views_path}: missing; run the dense stage first")
    parts: dict[str, list[str]] = {}
    for v in record:
        if ws.depth_map_path(v["name"]).exists():
            parts.setdefault(v.get("part", "0"), []).append(v["name"])
    if not parts:
        raise ReconError("no depth maps to fuse")
    options = {k: getattr(opts, k) for k in ("min_consistent", "max_depth_error", "max_reproj_error", "voxel_size",
                                             "confident")}
    tasks = [FusionTask(str(ws.root), p, names, options) for p, names in sorted(parts.items())]
    clouds = {}
    with ctx.progress(len(tasks), "fusion") as bar:
        for task, cloud in ctx.executor.map_unordered(fuse_part, tasks):
            clouds[task.part] = cloud
            bar.update()
    clouds = {p: c for p, c in clouds.items() if len(c)}
    if not any(p.split(".")[0] == "0" for p in clouds):
        raise ReconError("fusion kept no point of model 0: its depth maps do not agree (check sparse/0)")
    merged, report = _merge_parts(clouds, opts, ctx.log)
    for m, cloud in merged.items():
        write_ply(ws.dense_dir / ("fused.ply" if m == 0 else f"fused_model{m}.ply"), cloud)
    if len(clouds) > 1:
        write_json(ws.dense_dir / "parts.json", report)
    main = merged[0]
    return {"points": len(main), "views": sum(map(len, parts.values())), "parts": len(clouds),
            "models_merged": sum(1 for r in report["models"].values() if r["merged"]),
            "mean_supporting_views": round(float(main.scalars["views"].mean()), 2)}


def _merge_parts(clouds: dict[str, object], opts, log) -> tuple[dict[int, object], dict]:
    """Clouds per model (0: model 0 and every model that overlaps it, in model 0's frame; others in
    their own frame, to be written apart) and the transforms applied (``X_model0 = T X_part``)."""
    from recon.geometry.cloud import concatenate, transformed
    from recon.registration import overlap, refine_alignment, register_pair, spread

    report = {"convention": "X_model0 = T X_part", "parts": {}, "models": {}}
    by_model: dict[int, list[str]] = {}
    for p in sorted(clouds):
        by_model.setdefault(int(p.split(".")[0]), []).append(p)
    models = {}
    for m, names in by_model.items():
        transforms, edges = refine_alignment([clouds[p].points for p in names])
        models[m] = clouds[names[0]] if len(names) == 1 else concatenate(
            [transformed(clouds[p], T) for p, T in zip(names, transforms)])
        for p, T in zip(names, transforms):
            report["parts"][p] = {"T": np.asarray(T).tolist(), "points": len(clouds[p])}
        if len(names) > 1:
            log.info(f"[fusion] model {m}: {len(names)} parts aligned by ICP over {len(edges)} overlaps")
    if len(models) > 1 and 0 in models:
        voxel = spread(models[0].points)[1] / 50  # as recon merge
        out = {0: models[0]}
        report["models"]["0"] = {"merged": True, "T": np.eye(4).tolist()}
        for m in sorted(models)[1:]:
            T = register_pair(models[m].points, models[0].points, voxel, with_scale=True)
            share = overlap(models[m].points, models[0].points, T, voxel)
            # the way back too: a cloud shrunk onto a patch of model 0 overlaps fully one way only
            back = overlap(models[0].points, models[m].points, np.linalg.inv(T), voxel)
            ok = share >= opts.min_merge_overlap and back >= opts.min_merge_overlap / 4
            report["models"][str(m)] = {"merged": ok, "overlap": round(share, 3), "overlap_back": round(back, 3),
                                        "T": np.asarray(T).tolist()}
            if ok:
                out[0] = concatenate([out[0], transformed(models[m], T)])
                log.info(f"[fusion] model {m} registered onto model 0 (overlap {share:.2f})")
            else:
                out[m] = models[m]
                log.warning(f"[fusion] model {m} does not overlap model 0 (overlap {share:.2f}, back "
                            f"{back:.2f}): written apart as fused_model{m}.ply")
        return out, report
    report["models"] = {str(m): {"merged": m == 0} for m in models}
    return models, report
