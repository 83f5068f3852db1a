"""End-to-end SfM: recon against pycolmap's CPU pipeline, same images, same machine, one run.

    python bench/sfm_vs_colmap.py DATASET_DIR [...] [--workers N] [--set KEY=VALUE ...]

A dataset folder holds its images (in ``images/`` or at the top) and optionally ground truth
(Middlebury ``*_par.txt`` or Strecha ``gt_dense_cameras/``). Prints per dataset and side: images
registered (largest model), AUC@5 and median rotation error against the ground truth, mean
reprojection error, the median rotation difference from our model, wall time, mapping time (our sfm
stage, COLMAP's mappers), peak memory, and the ratios: on recon's row our features → sparse over
COLMAP's pipeline, on the rows of the mappers on our matches our sfm stage over theirs. The COLMAP
sides are those of ``recon check-colmap``: its incremental and global (GLOMAP) mappers on our
database, and its own pipeline (SIFT at our processing size, exhaustive matching, mapping).
``--set sfm.mapper=global`` runs our global mapper.
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
from pathlib import Path

from installed import compile_recon  # bench/ is on sys.path: `python bench/THIS.py`


def images_of(dataset: Path) -> Path:
    return dataset / "images" if (dataset / "images").is_dir() else dataset


def ground_truth(dataset: Path) -> Path | None:
    par = sorted(dataset.glob("*_par.txt"))
    if par:
        return par[0]
    if (dataset / "gt_dense_cameras").is_dir():
        return dataset / "gt_dense_cameras"
    return None


def run_recon(images: Path, work: Path, workers: int, overrides: list[str]):
    from recon.config import load_options
    from recon.pipeline import Context, run_pipeline
    from recon.workspace import Workspace

    options = load_options("default", overrides)
    options.workers = workers
    ws = Workspace(work / "recon")
    ws.create(images)
    run_pipeline(Context(ws, options, logging.getLogger("bench"), quiet=True), until="sfm")
    return ws, options


def fmt(value, spec):
    return format(value, spec) if value is not None else "-"


def main() -> None:
    from recon.stages.check import check_colmap

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("datasets", nargs="+", type=Path)
    parser.add_argument("--workers", type=int, default=0)
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="recon option override")
    args = parser.parse_args()
    workers = args.workers or os.cpu_count()
    compile_recon()
    print(f"{'dataset':<20} {'side':<22} {'images':>7} {'AUC@5':>6} {'rot° med':>9} {'reproj px':>9} "
          f"{'vs recon rot° med':>17} {'wall s':>7} {'map s':>6} {'MiB':>6} {'ratio':>6}")
    names = {"recon": "recon", "same_matches": "COLMAP (our matches)", "global_same_matches": "GLOMAP (our matches)",
             "full": "COLMAP (own pipeline)"}
    for dataset in args.datasets:
        images, gt = images_of(dataset), ground_truth(dataset)
        n = len([p for p in images.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png", ".tif", ".tiff")])
        with tempfile.TemporaryDirectory() as tmp:
            ws, options = run_recon(images, Path(tmp), workers, args.overrides)
            record = check_colmap(ws, options, gt)
        for side in ("recon", "same_matches", "global_same_matches", "full"):
            e = record[side]
            g = e.get("vs_gt", {})
            c = e.get("comparison", {})
            # recon's row: features → sparse over COLMAP's pipeline; a mapper on our matches: our sfm
            # stage over that mapper on the same database
            ratio = record["full" if side == "recon" else side].get("time_ratio") if side != "full" else None
            print(f"{dataset.name:<20} {names[side]:<22} {e.get('registered', 0):>3}/{n:<3} {fmt(g.get('auc5'), '6.1f')} "
                  f"{fmt(g.get('rot_err_deg_median'), '9.3f')} {fmt(e.get('mean_reprojection_error'), '9.3f')} "
                  f"{fmt(c.get('rotation_deg_median'), '17.3f')} {e['wall_s']:>7.1f} {fmt(e.get('mapping_s'), '6.1f')} "
                  f"{e['peak_rss_mb']:>6.0f} {fmt(ratio, '6.2f')}", flush=True)


if __name__ == "__main__":
    main()
