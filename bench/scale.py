"""Parallel stages with 1 and 2 workers, local process pool and Dask LocalCluster, one run.

    python bench/scale.py [IMAGES]       (default: the embedded temple sample)
    python bench/scale.py --sequence N [--cluster-size C]   (cluster-split SfM only; default 200, 50)

Prints the wall time of feature extraction and of the depth maps (dense stage at 640 px) per
executor and worker count, and the speed-up over one local worker; then the cluster-split SfM
against the unsplit mapper on a synthetic N-image street sequence (``recon/synthetic/tracks.py``):
wall time, images registered and pose accuracy against the true cameras. One local worker runs in-process
and is held to one thread here (OpenCV would otherwise use every core), so the ratio is one core
against two. Each configuration runs in a fresh Python process from a fresh workspace; the sparse
model for the dense stage is computed once and copied.
"""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path


def stage_time(images: Path, ws_dir: Path, until: str, executor: str, workers: int, overrides=()) -> float:
    from recon.config import load_options
    from recon.pipeline import Context, run_pipeline
    from recon.workspace import Workspace

    options = load_options("default", list(overrides))
    options.workers, options.executor = workers, executor
    import cv2

    cv2.setNumThreads(1 if workers == 1 else -1)
    ws = Workspace(ws_dir)
    ws.create(images)
    run_pipeline(Context(ws, options, logging.getLogger("bench"), quiet=True), until=until)
    return json.loads((ws_dir / "summary.json").read_text())["stages"][until]["wall_s"]


def timed(images: Path, ws: Path, stage: str, executor: str, workers: int, overrides) -> float:
    """stage_time in a child process, so that no run inherits another's state."""
    args = [sys.executable, __file__, "--one", str(images), str(ws), stage, executor, str(workers), *overrides]
    out = subprocess.run(args, capture_output=True, text=True, check=True).stdout
    return float(out.strip().splitlines()[-1])


def sequence_sfm(n_images: int, cluster_size: int, workers: int = 2) -> None:
    """Cluster-split SfM against the unsplit mapper, same synthetic input, same process."""
    import time

    from recon.config import SfmOptions
    from recon.eval.poses import evaluate_poses
    from recon.executor import LocalExecutor
    from recon.sfm.clusters import clustered_sfm
    from recon.sfm.mapper import IncrementalMapper
    from recon.synthetic.tracks import sequence_input

    data, R, t = sequence_input(n_images)
    gt = {i: (R[i], t[i]) for i in range(n_images)}
    print(f"synthetic street sequence: {n_images} images, {len(data.geometries)} pairs; "
          f"clusters of ≤ {cluster_size} (+ 10 shared), {workers} workers")
    print(f"{'run':<10} {'wall s':>8} {'models':>6} {'registered':>10} {'AUC@5':>6} {'rot° med':>8}")
    rows = {}
    for label in ("unsplit", "split"):
        t0 = time.perf_counter()
        if label == "split":
            executor = LocalExecutor(workers)
            result = clustered_sfm(data, SfmOptions(max_cluster_size=cluster_size), executor)
            executor.close()
        else:
            result = IncrementalMapper(data, SfmOptions(max_cluster_size=0)).run()
        wall = time.perf_counter() - t0
        model = result.models[0]
        m = evaluate_poses({i: (model.R[i], model.t[i]) for i in model.R}, gt)
        rows[label] = wall
        print(f"{label:<10} {wall:>8.1f} {len(result.models):>6} {len(model.R):>6}/{n_images:<3} {m['auc5']:>6.1f} "
              f"{m['rot_err_deg_median']:>8.3f}", flush=True)
    print(f"split / unsplit wall time: {rows['split'] / rows['unsplit']:.2f}")


def main() -> int:
    if sys.argv[1:2] == ["--sequence"]:
        n = int(sys.argv[2]) if len(sys.argv) > 2 else 200
        size = int(sys.argv[sys.argv.index("--cluster-size") + 1]) if "--cluster-size" in sys.argv else 50
        sequence_sfm(n, size)
        return 0
    if sys.argv[1:2] == ["--one"]:
        images, ws, stage, executor, workers, *overrides = sys.argv[2:]
        print(stage_time(Path(images), Path(ws), stage, executor, int(workers), overrides))
        return 0
    root = Path(__file__).resolve().parent.parent
    images = Path(sys.argv[1]) if len(sys.argv) > 1 else root / "datasets" / "temple_sparse_ring"
    dense = ["dense.max_image_size=640"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        stage_time(images, tmp / "base", "sfm", "local", 2, dense)
        print(f"{'stage':<10} {'executor':<9} {'workers':>7} {'wall s':>8} {'speed-up':>9}")
        for stage in ("features", "dense"):
            reference = None
            for executor, workers in (("local", 1), ("local", 2), ("dask", 2)):
                ws = tmp / f"{stage}_{executor}_{workers}"
                if stage == "dense":
                    shutil.copytree(tmp / "base", ws)
                    for later in ("dense", "fusion"):
                        shutil.rmtree(ws / later, ignore_errors=True)
                    state = json.loads((ws / "state.json").read_text())
                    state.pop("dense", None)
                    (ws / "state.json").write_text(json.dumps(state))
                seconds = timed(images, ws, stage, executor, workers, dense)
                reference = reference or seconds
                print(f"{stage:<10} {executor:<9} {workers:>7} {seconds:>8.1f} {reference / seconds:>8.2f}×", flush=True)
    sequence_sfm(200, 50)
    return 0


if __name__ == "__main__":
    sys.exit(main())
