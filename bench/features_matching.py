"""Features + matching + verification: recon against pycolmap (CPU), same images, same process.

    python bench/features_matching.py DATASET_IMAGE_DIR [...] [--workers N] [--repeat N]

Prints per dataset: our wall time (ingest → geometry), pycolmap's (extract_features + match_exhaustive,
CPU, defaults), their ratio, and the verified inliers summed over pairs on each side. Each side runs
``--repeat`` times, the two alternating, and the fastest run of each counts: on a shared machine single
runs of either vary by ±20 %.
"""

from __future__ import annotations

import argparse
import logging
import sqlite3
import tempfile
import time
from pathlib import Path

from installed import compile_recon  # bench/ is on sys.path: `python bench/THIS.py`


def ours(images: Path, work: Path, workers: int) -> tuple[float, int, int]:
    from recon.config import load_options
    from recon.pipeline import Context, run_pipeline
    from recon.workspace import Workspace

    options = load_options("default")
    options.workers = workers
    ws = Workspace(work / "recon")
    ws.create(images)
    t0 = time.perf_counter()
    run_pipeline(Context(ws, options, logging.getLogger("bench"), quiet=True), until="geometry")
    return time.perf_counter() - t0, *inliers(ws.database_path)


def colmap(images: Path, work: Path, workers: int) -> tuple[float, int, int]:
    from recon.stages.check import extract_and_match

    db = work / "colmap.db"
    t0 = time.perf_counter()
    extract_and_match(db, images, workers)
    return time.perf_counter() - t0, *inliers(db)


def inliers(db: Path) -> tuple[int, int]:
    """(verified pairs, inliers summed over them)."""
    conn = sqlite3.connect(db)
    rows = conn.execute("SELECT rows FROM two_view_geometries WHERE rows >= 15").fetchall()
    conn.close()
    return len(rows), sum(r[0] for r in rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("datasets", nargs="+", type=Path, help="image folders")
    parser.add_argument("--workers", type=int, default=0, help="processes/threads on both sides (0 = all cores)")
    parser.add_argument("--repeat", type=int, default=3, help="runs of each side; the fastest counts")
    args = parser.parse_args()
    import os

    workers = args.workers or os.cpu_count()
    compile_recon()
    print(f"{'dataset':<22} {'recon s':>8} {'colmap s':>9} {'ratio':>6} {'recon pairs/inliers':>20} "
          f"{'colmap pairs/inliers':>21}")
    for images in args.datasets:
        t_ours = t_col = float("inf")
        for _ in range(max(1, args.repeat)):
            with tempfile.TemporaryDirectory() as tmp:
                t, p_ours, n_ours = ours(images, Path(tmp), workers)
                t_ours = min(t_ours, t)
                t, p_col, n_col = colmap(images, Path(tmp), workers)
                t_col = min(t_col, t)
        name = images.name if images.name != "images" else images.parent.name
        print(f"{name:<22} {t_ours:>8.1f} {t_col:>9.1f} {t_ours / t_col:>6.2f} {p_ours:>9}/{n_ours:<10} "
              f"{p_col:>9}/{n_col:<10}", flush=True)


if __name__ == "__main__":
    main()
