"""Retrieval at scale: recall of the truly overlapping pairs on a multi-ring capture, and one model.

    python bench/retrieval.py [--views 150] [--scene-dir DIR] [--sfm]

Renders ``recon synth --scene rings`` (three rings at 12°, 30° and 52° elevation; or reuses
``--scene-dir``), extracts our features, and for k = 10, 25, 50 and ``retrieval_cross_k`` 0 and 5
prints: pairs selected per image, recall of the truly overlapping pairs and of those between different
rings, and the parts of the pair graph. Overlap is measured on the scene's 200 000 ground-truth
surface points (visibility by the exact depth maps): a pair overlaps at level q when the two views
share at least q of the points the one that sees fewer sees (q = 0.5 and 0.3; on this scene every
pair shares more than 50 points, since every view sees the ground). ``--sfm`` then runs the default pipeline
to the sparse model (k = 25, cross_k = 5) and prints the models, the images registered and the
pose accuracy against the true cameras.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import numpy as np


def visibility(scene: Path) -> tuple[list[str], np.ndarray]:
    """View names and a (views, points) bool matrix: GT surface point seen by the view (in the image,
    in front, its depth agreeing with the view's exact depth map to 1 %)."""
    from recon.io.maps import read_pfm
    from recon.io.ply import read_point_cloud
    from recon.synthetic.scenes import load_views

    points = read_point_cloud(scene / "gt" / "points.ply").points
    views = load_views(scene)
    seen = np.zeros((len(views), len(points)), bool)
    for n, view in enumerate(views):
        X = points @ view.R.T + view.t
        z = X[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (X @ view.K.T)[:, :2] / z[:, None]
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < view.width) & (uv[:, 1] >= 0) & (uv[:, 1] < view.height)
        depth = read_pfm(scene / "gt" / "depth" / (Path(view.name).stem + ".pfm"))
        idx = np.nonzero(inside)[0]
        d = depth[uv[idx, 1].astype(int), uv[idx, 0].astype(int)]
        seen[n, idx[np.abs(d - z[idx]) < 0.01 * z[idx]]] = True
    return [v.name for v in views], seen


def main() -> int:
    from recon.config import PairOptions, load_options
    from recon.eval.poses import evaluate_poses, read_colmap_poses
    from recon.features.pairs import pair_graph_components, select_pairs
    from recon.pipeline import Context, run_pipeline
    from recon.synthetic.scenes import write_scene
    from recon.workspace import Workspace

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--views", type=int, default=150)
    parser.add_argument("--scene-dir", type=Path, help="a rings scene written before (skips rendering)")
    parser.add_argument("--sfm", action="store_true", help="also run the pipeline to the sparse model")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scene = args.scene_dir or Path(tmp) / "rings"
        if not (scene / "scene.json").exists():
            t0 = time.perf_counter()
            write_scene("rings", scene, views=args.views)
            print(f"rendered {args.views} views in {time.perf_counter() - t0:.0f} s")
        names, seen = visibility(scene)
        n = len(names)
        covisible = seen.astype(np.int32) @ seen.T.astype(np.int32)
        counts = seen.sum(1)
        share = covisible / np.maximum(np.minimum(counts[:, None], counts[None, :]), 1)
        levels = (0.5, 0.3)
        truth = {q: {(i, j) for i in range(n) for j in range(i + 1, n) if share[i, j] >= q} for q in levels}
        across = {q: {(i, j) for i, j in truth[q] if i % 3 != j % 3} for q in levels}  # view i: ring i % 3
        for q in levels:
            print(f"{n} views; sharing ≥ {q:.0%}: {len(truth[q])} pairs ({len(across[q])} between rings)")
        options = load_options("default", [])
        ws = Workspace(Path(tmp) / "ws")
        ws.create(scene / "images")
        run_pipeline(Context(ws, options, logging.getLogger("bench"), quiet=True), until="features")
        with ws.database() as db:
            images = db.images()
            order = [names.index(Path(im.name).name) for im in images]  # database order → view index
            descriptors = [db.read_descriptors(im.image_id) for im in images]
        print(f"{'k':>3} {'cross_k':>7} {'pairs/image':>11} " + " ".join(
            f"{f'recall@{q:.0%}':>11} {f'between rings@{q:.0%}':>19}" for q in levels) + f" {'parts':>5}")
        for k in (10, 25, 50):
            for cross_k in (0, 5):
                opts = PairOptions(method="retrieval", retrieval_k=k, retrieval_cross_k=cross_k)
                _, pairs = select_pairs(n, lambda: descriptors, opts)
                chosen = {tuple(sorted((order[a], order[b]))) for a, b in pairs}
                parts = pair_graph_components(n, pairs).max() + 1
                recall = " ".join(f"{len(chosen & truth[q]) / max(len(truth[q]), 1):>11.3f} "
                                  f"{len(chosen & across[q]) / max(len(across[q]), 1):>19.3f}" for q in levels)
                print(f"{k:>3} {cross_k:>7} {len(chosen) / n:>11.1f} {recall} {parts:>5}", flush=True)
        if args.sfm:
            t0 = time.perf_counter()
            run_pipeline(Context(ws, options, logging.getLogger("bench"), quiet=True), until="sfm")
            counts = ws.read_summary()["stages"]["sfm"]["counts"]
            sizes = [m["registered_images"] for m in counts["model_statistics"]]
            ours = {Path(k).name: v for k, v in read_colmap_poses(ws.root / "sparse" / "0").items()}
            m = evaluate_poses(ours, read_colmap_poses(scene / "gt" / "sparse"))
            print(f"pipeline to the sparse model (k = 25, cross_k = 5): {time.perf_counter() - t0:.0f} s, "
                  f"models {sizes}, registered {counts['registered']}/{n}, AUC@1/5/10 {m['auc1']:.1f} / "
                  f"{m['auc5']:.1f} / {m['auc10']:.1f}, median rotation error {m['rot_err_deg_median']:.3f}°")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
