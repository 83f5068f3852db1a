"""The reference check: COLMAP (pycolmap, CPU) beside our SfM on the same images, side by side.

Two COLMAP runs, each in its own process (for its wall time and peak memory):
- ``same_matches``: COLMAP's incremental mapper on a copy of our database (our features and verified
  matches), which isolates the mapper and bundle adjuster;
- ``full``: COLMAP's own pipeline (SIFT at our processing size and feature count, exhaustive
  matching, incremental mapping) on the same images.
Each is compared with our ``sparse/0`` (``recon.eval.compare``); with ground truth, all three are
scored against it. Results go to ``WORKSPACE/check/colmap.json``; the COLMAP models to
``check/colmap_same_matches`` and ``check/colmap_full``. The check reruns only when our SfM changed.
"""

from __future__ import annotations

import multiprocessing as mp
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from recon import ReconError
from recon.io.atomic import read_json, write_json
from recon.io.colmap_model import write_reconstruction

# COLMAP's incremental mapper on our database, GLOMAP (pycolmap's global mapper) on it, COLMAP's own pipeline
SIDES = ("same_matches", "global_same_matches", "full")


def extract_and_match(database: Path, images: Path, workers: int, max_image_size: int | None = None,
                      max_num_features: int | None = None) -> None:
    """pycolmap's CPU SIFT extraction and exhaustive matching into a new database."""
    import pycolmap

    pycolmap.logging.minloglevel = 2
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = workers
    if max_image_size:
        extraction.max_image_size = max_image_size
    if max_num_features:
        extraction.sift.max_num_features = max_num_features
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = workers
    pycolmap.extract_features(str(database), str(images), extraction_options=extraction, device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(str(database), matching_options=matching, device=pycolmap.Device.cpu)


def _map(database: Path, images: Path, out: Path, mapper: str = "incremental") -> bool:
    """COLMAP's incremental mapper (or ``global``: GLOMAP); writes the model with most images to
    ``out``; False if none."""
    import pycolmap

    pycolmap.logging.minloglevel = 2
    tmp = out.parent / f".{out.name}.models"
    shutil.rmtree(tmp, ignore_errors=True)
    mapping = pycolmap.global_mapping if mapper == "global" else pycolmap.incremental_mapping
    models = mapping(str(database), str(images), str(tmp))
    shutil.rmtree(out, ignore_errors=True)
    if models:
        best = max(models, key=lambda k: models[k].num_reg_images())
        write_reconstruction(models[best], out)
    shutil.rmtree(tmp, ignore_errors=True)
    return bool(models)


def _run_side(job: dict) -> dict:
    """One COLMAP side, in a fresh process: wall time and this process's peak memory. Importing pycolmap
    is start-up, left out of both times, as importing a stage's module is left out of ours."""
    import pycolmap  # noqa: F401

    from recon.executor import peak_rss_mb

    start = time.perf_counter()
    images, out = Path(job["images"]), Path(job["out"])
    database = out.parent / f"{out.name}.db"
    database.unlink(missing_ok=True)
    if job["side"] in ("same_matches", "global_same_matches"):
        shutil.copyfile(job["database"], database)
    else:
        extract_and_match(database, images, job["workers"], job["max_image_size"], job["max_num_features"])
    mapping = time.perf_counter()
    found = _map(database, images, out, "global" if job["side"] == "global_same_matches" else "incremental")
    end = time.perf_counter()
    return {"wall_s": end - start, "mapping_s": end - mapping, "peak_rss_mb": peak_rss_mb(), "model": found}


def _ours(ws) -> dict:
    summary = ws.read_summary().get("stages", {})
    stages = ("features", "pairs", "matches", "geometry", "sfm")
    return {
        "wall_s": sum(summary.get(s, {}).get("wall_s") or 0.0 for s in stages),
        "mapping_s": summary.get("sfm", {}).get("wall_s"),
        "peak_rss_mb": max(max(summary.get(s, {}).get("peak_rss_mb") or 0.0,
                               summary.get(s, {}).get("workers_peak_rss_mb") or 0.0) for s in stages),
    }


def check_colmap(ws, options, gt: Path | None = None, sides=SIDES, log=None) -> dict:
    """Run (or reuse) the check for workspace ``ws``; returns the colmap.json record."""
    import pycolmap

    from recon.eval.compare import compare_poses, model_statistics
    from recon.eval.poses import poses_of, read_gt_poses

    ours_model = ws.model_dir(0)
    sfm_state = ws.read_state().get("sfm", {})
    if sfm_state.get("status") != "done" or not ours_model.is_dir():
        raise ReconError(f"{ws.root}: no finished sparse model; run `recon sfm` first")
    check_dir = ws.check_dir
    key = {"sfm": sfm_state["fingerprint"], "sides": list(sides), "gt": str(gt) if gt else None,
           "features": [options.features.max_image_size, options.features.max_num_features]}
    previous = read_json(check_dir / "colmap.json")
    if previous and previous.get("key") == key:
        if log:
            log.info("[check] up to date (cached)")
        return previous
    check_dir.mkdir(exist_ok=True)
    ours = pycolmap.Reconstruction(str(ours_model))
    ours_poses = poses_of(ours)
    gt_poses = read_gt_poses(gt) if gt else None
    record = {"key": key, "images": len(ws.read_ingest().get("images", [])) or None,
              "recon": {**model_statistics(ours), **_ours(ws), "registered_names": sorted(ours_poses)}}
    if gt_poses:
        record["recon"]["vs_gt"] = _score(ours_poses, gt_poses)
    context = mp.get_context("spawn")
    for side in sides:
        if log:
            log.info(f"[check] COLMAP {side.replace('_', ' ')}")
        job = {"side": side, "images": str(ws.images_dir), "out": str(check_dir / f"colmap_{side}"),
               "database": str(ws.database_path), "workers": options.workers or mp.cpu_count(),
               "max_image_size": options.features.max_image_size,
               "max_num_features": options.features.max_num_features}
        with ProcessPoolExecutor(1, mp_context=context) as pool:
            run = pool.submit(_run_side, job).result()
        entry = {"wall_s": run["wall_s"], "mapping_s": run["mapping_s"], "peak_rss_mb": run["peak_rss_mb"]}
        if run["model"]:
            rec = pycolmap.Reconstruction(job["out"])
            poses = poses_of(rec)
            entry.update(model_statistics(rec), registered_names=sorted(poses),
                         comparison=compare_poses(ours_poses, poses))
            if gt_poses:
                entry["vs_gt"] = _score(poses, gt_poses)
        else:
            entry.update(registered=0, comparison={"flagged": True, "reasons": ["COLMAP built no model"]})
        # full: features → sparse model on both sides; on our matches: our sfm stage against the mapper
        ours_s = record["recon"]["wall_s"] if side == "full" else record["recon"]["mapping_s"]
        theirs_s = entry["wall_s"] if side == "full" else entry["mapping_s"]
        entry["time_ratio"] = ours_s / theirs_s if ours_s and theirs_s else None
        record[side] = entry
    record["flagged"] = any(record[s]["comparison"]["flagged"] for s in sides)
    write_json(check_dir / "colmap.json", record)
    return record


def _score(poses, gt) -> dict:
    """The AUC and error summary of ``poses`` against ``gt``, or the reason it cannot be computed."""
    from recon.eval.poses import evaluate_poses

    try:
        m = evaluate_poses(poses, gt)
    except ReconError as exc:
        return {"error": str(exc)}
    return {k: m[k] for k in ("n_registered", "n_gt", "auc1", "auc5", "auc10", "rot_err_deg_median",
                              "pos_err_rel_median")}


def format_table(record: dict, sides=SIDES) -> str:
    """The terminal (and report) table of a check record."""
    def f(v, spec):
        return format(v, spec) if isinstance(v, (int, float)) else "-"

    rows = [f"{'side':<22} {'images':>7} {'points':>7} {'track':>6} {'reproj':>7} {'rot° med':>8} "
            f"{'rot° max':>8} {'AUC@5':>6} {'GT AUC@5':>8} {'wall s':>7} {'map s':>6} {'ratio':>6} {'MiB':>6}"]
    names = {"recon": "recon", "same_matches": "COLMAP (our matches)", "global_same_matches": "GLOMAP (our matches)",
             "full": "COLMAP (own pipeline)"}
    for side in ("recon", *sides):
        e = record.get(side)
        if e is None:
            continue
        c = e.get("comparison", {})
        gt = e.get("vs_gt", {})
        rows.append(f"{names[side]:<22} {f(e.get('registered'), 'd'):>7} {f(e.get('points'), 'd'):>7} "
                    f"{f(e.get('mean_track_length'), '.2f'):>6} {f(e.get('mean_reprojection_error'), '.3f'):>7} "
                    f"{f(c.get('rotation_deg_median'), '.3f'):>8} {f(c.get('rotation_deg_max'), '.3f'):>8} "
                    f"{f(c.get('auc5'), '.1f'):>6} {f(gt.get('auc5'), '.1f'):>8} {f(e.get('wall_s'), '.1f'):>7} "
                    f"{f(e.get('mapping_s'), '.1f'):>6} {f(e.get('time_ratio'), '.2f'):>6} "
                    f"{f(e.get('peak_rss_mb'), '.0f'):>6}")
    rows.append("wall s: features → sparse model; map s: the mapping alone (our sfm stage, the mapper); "
                "ratio: ours / theirs of the same column (own pipeline: wall s, our matches: map s)")
    for side in sides:
        for reason in record.get(side, {}).get("comparison", {}).get("reasons", []):
            rows.append(f"FLAG vs {names[side]}: {reason}")
    return "\n".join(rows)


def enabled(options) -> bool:
    return options.check_colmap


def check_inputs(ctx) -> list:
    """What the check depends on beyond sparse/0: COLMAP's side extracts at our processing size."""
    return [ctx.options.features.max_image_size, ctx.options.features.max_num_features]


def clear(ws) -> None:
    ws.remove(ws.check_dir)


def run(ctx) -> dict:
    record = check_colmap(ctx.workspace, ctx.options, log=ctx.log)
    if not ctx.quiet:
        ctx.log.info("[check]\n" + format_table(record))
    counts = {"flagged": record["flagged"], "recon_registered": record["recon"].get("registered")}
    for side in SIDES:
        if side in record:
            counts[f"{side}_registered"] = record[side].get("registered")
    return counts
