"""End-to-end SfM: recon against pycolmap's CPU pipeline, same images, same machine, one run.

    python bench/sfm_vs_colmap.py DATASET_DIR [...] [--workers N] [--set KEY=VALUE ...]

A dataset folder holds its images (in ``images/`` or at the top) and optionally ground truth
(Middlebury ``*_par.txt`` or Strecha ``gt_dense_cameras/``). Prints per dataset and side: images
registered (largest model), AUC@5 and median rotation error against the ground truth, mean
reprojection error, wall time, and our time over COLMAP's.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def images_of(dataset: Path) -> Path:
    return dataset / "images" if (dataset / "images").is_dir() else dataset


def ground_truth(dataset: Path) -> Path | None:
    par = sorted(dataset.glob("*_par.txt"))
    if par:
        return par[0]
    if (dataset / "gt_dense_cameras").is_dir():
        return dataset / "gt_dense_cameras"
    return None


def run_recon(images: Path, work: Path, workers: int, overrides: list[str]) -> tuple[float, Path | None]:
    from recon.config import load_options
    from recon.pipeline import Context, run_pipeline
    from recon.workspace import Workspace

    options = load_options("default", overrides)
    options.workers = workers
    ws = Workspace(work / "recon")
    ws.create(images)
    t0 = time.perf_counter()
    run_pipeline(Context(ws, options, logging.getLogger("bench"), quiet=True), until="sfm")
    model = ws.root / "sparse" / "0"
    return time.perf_counter() - t0, model if model.is_dir() else None


def run_colmap(images: Path, work: Path, workers: int) -> tuple[float, Path | None]:
    import pycolmap
    from recon.check import extract_and_match

    db = work / "colmap.db"
    t0 = time.perf_counter()
    extract_and_match(db, images, workers)
    models = pycolmap.incremental_mapping(str(db), str(images), str(work / "colmap"))
    seconds = time.perf_counter() - t0
    if not models:
        return seconds, None
    best = max(models, key=lambda k: models[k].num_reg_images())
    out = work / "colmap_best"
    out.mkdir()
    models[best].write_binary(str(out))
    return seconds, out


def describe(model: Path | None, gt: Path | None) -> dict:
    import pycolmap

    from recon.eval.poses import evaluate_poses, read_colmap_poses, read_gt_poses

    if model is None:
        return {"registered": 0, "auc5": None, "rot": None, "reproj": None}
    rec = pycolmap.Reconstruction(str(model))
    row = {"registered": rec.num_reg_images(), "reproj": rec.compute_mean_reprojection_error(), "auc5": None,
           "rot": None}
    if gt is not None:
        m = evaluate_poses(read_colmap_poses(model), read_gt_poses(gt))
        row.update(auc5=m["auc5"], rot=m["rot_err_deg_median"])
    return row


def fmt(value, spec):
    return format(value, spec) if value is not None else "-"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("datasets", nargs="+", type=Path)
    parser.add_argument("--workers", type=int, default=0)
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="recon option override")
    args = parser.parse_args()
    workers = args.workers or os.cpu_count()
    print(f"{'dataset':<20} {'side':<7} {'images':>7} {'AUC@5':>6} {'rot° med':>9} {'reproj px':>9} "
          f"{'wall s':>7} {'ratio':>6}")
    for dataset in args.datasets:
        images, gt = images_of(dataset), ground_truth(dataset)
        n = len([p for p in images.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png", ".tif", ".tiff")])
        with tempfile.TemporaryDirectory() as tmp:
            t_ours, m_ours = run_recon(images, Path(tmp), workers, args.overrides)
            ours = describe(m_ours, gt)
            t_col, m_col = run_colmap(images, Path(tmp), workers)
            col = describe(m_col, gt)
        for side, row, t in (("recon", ours, t_ours), ("colmap", col, t_col)):
            ratio = f"{t_ours / t_col:.2f}" if side == "recon" else ""
            print(f"{dataset.name:<20} {side:<7} {row['registered']:>3}/{n:<3} {fmt(row['auc5'], '6.1f')} "
                  f"{fmt(row['rot'], '9.3f')} {fmt(row['reproj'], '9.3f')} {t:>7.1f} {ratio:>6}", flush=True)


if __name__ == "__main__":
    main()
