"""Parallel stages with 1 and 2 workers, local process pool and Dask LocalCluster, one run.

    python bench/scale.py [IMAGES]       (default: the embedded temple sample)
    python bench/scale.py --sequence N [--cluster-size C]   (cluster-split SfM only; default 200, 50)
    python bench/scale.py --mapping 50,100,200,400 [--scene sequence|aerial|courtyard] [--sides S1,S2] [--repeat K]
                          [--seeds 0,1,2]   (mapping time by N)
    python bench/scale.py --end-to-end N [--scene-dir DIR]   (rendered aerial survey: features → sparse)

Prints the wall time of feature extraction and of the depth maps (dense stage at 640 px) per
executor and worker count, and the speed-up over one local worker; then the cluster-split SfM
against the unsplit mapper on a synthetic N-image street sequence (``recon/synthetic/tracks.py``):
wall time, images registered and pose accuracy against the true cameras.

``--mapping``: a synthetic scene at each N (``recon/synthetic/tracks.py``: the street sequence, an
aerial survey grid, or a walk round a courtyard of alike façades and bays, whose repeated structure
verifies wrong pairs), written to a COLMAP database; our incremental and global mappers, pycolmap's
incremental mapper and pycolmap's global mapper (GLOMAP) each read it in a fresh process. Prints per
N and side the mapping wall time (database read included, imports not) and CPU time (all the
process's threads; steadier than wall time where the machine is shared), the process's peak RSS,
the images registered in the largest model and AUC@1/5/10 against the true cameras; then our times
over COLMAP's and GLOMAP's and the growth exponent of each side's times (least-squares slope of log
time on log N, over N ≥ 100). ``--repeat K``: K sweeps over every N and side, one after the other,
the fastest of each counting. ``--seeds``: one scene per seed of its random points, noise and wrong
matches (default 0 alone); with several, the times are summed over the seeds and each side's mean
AUC per N is printed, so that a difference of one scene can be told from a systematic one. One local worker runs in-process
and is held to one thread here (OpenCV would otherwise use every core), so the ratio is one core
against two. Each configuration runs in a fresh Python process from a fresh workspace; the sparse
model for the dense stage is computed once and copied.

``--end-to-end N``: the rendered aerial survey (``recon synth DIR --scene aerial --views N --size
1024x768``, rendered into DIR unless it holds the scene already) through ``recon run --until sfm``
(default preset, all cores) in a fresh workspace: wall time and peak memory of each stage (the
driver's and its workers'), models and images registered, AUC@1/5/10 against the true cameras; then
COLMAP's incremental mapper on the run's own database (same features and matches), its mapping time
over our sfm stage's, and its accuracy.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from recon.executor import die_with_parent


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
    out = subprocess.run(args, capture_output=True, text=True, check=True, preexec_fn=die_with_parent).stdout
    return float(out.strip().splitlines()[-1])


def sequence_sfm(n_images: int, cluster_size: int, workers: int = 2) -> None:
    """Cluster-split SfM against the unsplit mapper, same synthetic input, same process."""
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


def write_synthetic_database(scene: str, n_images: int, path: Path, seed: int = 0):
    """A synthetic scene's keypoints and verified matches as a COLMAP database; the true poses."""
    from dataclasses import replace

    import cv2

    from recon.camera.projection import from_unified
    from recon.io.database import Database
    from recon.synthetic.tracks import (
        HEIGHT,
        WIDTH,
        aerial_input,
        courtyard_input,
        sequence_input,
    )

    scenes = {"aerial": aerial_input, "courtyard": courtyard_input, "sequence": sequence_input}
    data, R, t = scenes[scene](n_images, seed=seed)
    with Database(path) as db:
        camera = db.add_camera(data.camera_models[0], WIDTH, HEIGHT,
                               from_unified(data.camera_models[0], data.camera_unified[0]),
                               prior_focal_length=scene == "courtyard")  # its prior is an EXIF one
        ids = [db.add_image(f"{i:04d}.png", camera) for i in range(n_images)]
        for image_id, kp in zip(ids, data.keypoints):
            shapes = np.tile([1.0, 0.0, 0.0, 1.0], (len(kp), 1))
            db.write_features(image_id, np.c_[kp, shapes], np.zeros((len(kp), 128), np.uint8))
        for (i, j), g in data.geometries.items():
            db.write_matches(ids[i], ids[j], g.inliers)
            # the fundamental matrix a verification would store (GLOMAP's view graph starts from it)
            x1, x2 = data.keypoints[i][g.inliers[:, 0]], data.keypoints[j][g.inliers[:, 1]]
            cv2.setRNGSeed(i * 100003 + j)
            try:
                F, _ = cv2.findFundamentalMat(x1, x2, cv2.USAC_MAGSAC, 2.0, 0.9999)
            except cv2.error:  # a degenerate sample everywhere (a pair that sees one wall's plane)
                F = None
            if F is not None and F.shape == (3, 3):
                g = replace(g, F=F)
            db.write_two_view_geometry(ids[i], ids[j], g)
    return {f"{i:04d}.png": (R[i], t[i]) for i in range(n_images)}


def map_side(side: str, database: str, out: str) -> dict:
    """One mapper on the database, in this (fresh) process: wall time, CPU time (all threads), peak
    RSS, poses by name."""
    from recon.executor import peak_rss_mb
    from recon.io.database import Database

    if side.startswith("recon"):
        from recon.config import SfmOptions
        from recon.sfm.global_mapper import GlobalMapper
        from recon.sfm.mapper import IncrementalMapper
        from recon.stages.sfm import load_input

        start, cpu_start = time.perf_counter(), time.process_time()
        with Database(Path(database), readonly=True) as db:
            data, images, _ = load_input(db)
        mapper = GlobalMapper if side == "recon-global" else IncrementalMapper
        result = mapper(data, SfmOptions(max_cluster_size=0, mapper=side.removeprefix("recon-"))).run()
        model = max(result.models, key=lambda m: len(m.R))
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
        poses = {images[i].name: (model.R[i], model.t[i]) for i in model.R}
    else:
        import pycolmap

        from recon.eval.poses import poses_of

        pycolmap.logging.minloglevel = 2
        Path(out).mkdir(parents=True, exist_ok=True)
        mapper = pycolmap.incremental_mapping if side == "colmap" else pycolmap.global_mapping
        start, cpu_start = time.perf_counter(), time.process_time()
        models = mapper(database, out, out)
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
        best = max(models.values(), key=lambda m: m.num_reg_images()) if models else None
        poses = poses_of(best) if best is not None else {}
    return {"wall_s": wall, "cpu_s": cpu, "peak_rss_mb": peak_rss_mb(), "poses": poses}


SIDES = ("recon-incremental", "colmap", "recon-global", "glomap")


def map_in_fresh_process(side: str, database: Path, out: Path) -> dict:
    """``map_side`` in a spawned process, so that no side inherits another's imports or memory."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=die_with_parent) as pool:
        return pool.submit(map_side, side, str(database), str(out)).result()


def mapping_scale(sizes: list[int], scene: str, sides: tuple[str, ...] = SIDES, repeat: int = 1,
                  seeds: tuple[int, ...] = (0,)) -> None:
    """Mapping time by N: ours against pycolmap's incremental and global mappers (module docstring);
    ``sides``: some of ``SIDES``; ``repeat``: sweeps over every N and side, one after the other, of
    which each side's fastest run at each N counts (a drift of the machine's speed during a sweep
    then biases no N); ``seeds``: the scenes at each N (times summed over them, AUC averaged)."""
    from recon.eval.poses import evaluate_poses

    print(f"synthetic {scene}, mapping only: each side reads the same database in a fresh process")
    wall = {s: {} for s in sides}  # side → (N, seed) → the fastest run's seconds
    cpu = {s: {} for s in sides}
    auc = {s: {} for s in sides}  # side → (N, seed) → AUC@1/5/10 (0 where it failed)
    seed_column = f" {'seed':>4}" if len(seeds) > 1 else ""
    print(f"{'N':>4}{seed_column} {'side':<17} {'map s':>8} {'cpu s':>8} {'peak MiB':>8} {'registered':>10} "
          f"{'AUC@1':>6} {'AUC@5':>6} {'AUC@10':>6} {'rot° med':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        databases = {(n, seed): Path(tmp) / f"{scene}_{n}_{seed}.db" for n in sizes for seed in seeds}
        truth = {key: write_synthetic_database(scene, key[0], db, key[1]) for key, db in databases.items()}
        os.sync()  # the databases on disk before the first side runs, not flushed while it does
        for sweep in range(repeat):
            for (n, seed), database in databases.items():
                for side in sides:
                    run = map_in_fresh_process(side, database, Path(tmp) / f"{side}_{n}_{seed}_{sweep}")
                    wall[side][n, seed] = min(wall[side].get((n, seed), np.inf), run["wall_s"])
                    cpu[side][n, seed] = min(cpu[side].get((n, seed), np.inf), run["cpu_s"])
                    m = evaluate_poses(run["poses"], truth[n, seed]) if len(run["poses"]) >= 3 else None
                    auc[side][n, seed] = (m["auc1"], m["auc5"], m["auc10"]) if m else (0.0, 0.0, 0.0)
                    accuracy = (f"{m['auc1']:>6.2f} {m['auc5']:>6.2f} {m['auc10']:>6.2f} {m['rot_err_deg_median']:>8.4f}"
                                if m else f"{'-':>6} {'-':>6} {'-':>6} {'-':>8}")
                    seed_cell = f" {seed:>4}" if len(seeds) > 1 else ""
                    print(f"{n:>4}{seed_cell} {side:<17} {run['wall_s']:>8.1f} {run['cpu_s']:>8.1f} "
                          f"{run['peak_rss_mb']:>8.0f} {len(run['poses']):>6}/{n:<3} {accuracy}", flush=True)
    if repeat > 1:
        print(f"fastest of {repeat} sweeps:")
    if len(seeds) > 1:
        print(f"mean AUC@1/5/10 over the {len(seeds)} seeds:")
        for n in sizes:
            for side in sides:
                mean = np.mean([auc[side][n, seed] for seed in seeds], axis=0)
                print(f"{n:>4} {side:<17} {mean[0]:>6.2f} {mean[1]:>6.2f} {mean[2]:>6.2f}")
    wall, cpu = ({s: {n: sum(times[s][n, seed] for seed in seeds) for n in sizes} for s in sides}
                 for times in (wall, cpu))
    for n in sizes:
        for ours, theirs in (("recon-incremental", "colmap"), ("recon-global", "glomap")):
            if ours in sides and theirs in sides:
                print(f"{n:>4} mapping time, {ours} over {theirs}: {wall[ours][n] / wall[theirs][n]:.2f} "
                      f"({wall[ours][n]:.1f} / {wall[theirs][n]:.1f} s; cpu {cpu[ours][n] / cpu[theirs][n]:.2f})")
    large = [n for n in sizes if n >= 100]
    if len(large) >= 2:
        for side in sides:
            slopes = [np.polyfit(np.log(large), np.log([t[side][n] for n in large]), 1)[0] for t in (wall, cpu)]
            print(f"growth exponent of {side} mapping time, N = {large[0]}..{large[-1]}: {slopes[0]:.2f} "
                  f"(cpu time: {slopes[1]:.2f})")


def end_to_end(n_views: int, scene_dir: Path) -> None:
    """The rendered aerial survey through features → sparse model (module docstring)."""
    import pycolmap

    from recon.eval.poses import evaluate_poses, poses_of

    if not (scene_dir / "scene.json").exists():
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "recon", "synth", str(scene_dir), "--scene", "aerial", "--views",
                        str(n_views), "--size", "1024x768"], check=True, capture_output=True,
                       preexec_fn=die_with_parent)
        print(f"rendered {n_views} views into {scene_dir} in {time.perf_counter() - t0:.0f} s (not counted)")
    gt = poses_of(pycolmap.Reconstruction(str(scene_dir / "gt" / "sparse")))
    with tempfile.TemporaryDirectory() as tmp:
        ws = Path(tmp) / "ws"
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "recon", "run", str(scene_dir / "images"), "-o", str(ws), "--until",
                        "sfm", "--quiet"], check=True, preexec_fn=die_with_parent)
        wall = time.perf_counter() - t0
        stages = json.loads((ws / "summary.json").read_text())["stages"]
        print(f"aerial survey, {len(gt)} views of 1024x768: recon run --until sfm, {wall:.0f} s in all")
        print(f"{'stage':<10} {'wall s':>8} {'driver MiB':>10} {'workers MiB':>11}")
        for name in ("ingest", "features", "pairs", "matches", "geometry", "sfm"):
            st = stages[name]
            print(f"{name:<10} {st['wall_s']:>8.1f} {st['peak_rss_mb']:>10.0f} {st['workers_peak_rss_mb']:>11.0f}")
        sfm = stages["sfm"]["counts"]
        ours = poses_of(pycolmap.Reconstruction(str(ws / "sparse" / "0")))
        m = evaluate_poses(ours, gt)
        print(f"recon: {sfm['models']} model(s), {len(ours)}/{len(gt)} registered in the largest; AUC@1/5/10 "
              f"{m['auc1']:.1f} / {m['auc5']:.1f} / {m['auc10']:.1f}, median rotation error "
              f"{m['rot_err_deg_median']:.4f}°")
        database = Path(tmp) / "colmap.db"
        shutil.copy(ws / "database.db", database)
        run = map_in_fresh_process("colmap", database, Path(tmp) / "colmap")
        m = evaluate_poses(run["poses"], gt) if len(run["poses"]) >= 3 else None
        print(f"COLMAP's incremental mapper on the same database: {run['wall_s']:.1f} s, peak {run['peak_rss_mb']:.0f} "
              f"MiB, {len(run['poses'])}/{len(gt)} registered"
              + (f"; AUC@1/5/10 {m['auc1']:.1f} / {m['auc5']:.1f} / {m['auc10']:.1f}, median rotation error "
                 f"{m['rot_err_deg_median']:.4f}°" if m else ""))
        print(f"our sfm stage over COLMAP's mapping: {stages['sfm']['wall_s'] / run['wall_s']:.2f}")


def main() -> int:
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        return 0
    if sys.argv[1:2] == ["--end-to-end"]:
        n = int(sys.argv[2]) if len(sys.argv) > 2 and not sys.argv[2].startswith("--") else 400
        if "--scene-dir" in sys.argv:
            end_to_end(n, Path(sys.argv[sys.argv.index("--scene-dir") + 1]))
        else:
            with tempfile.TemporaryDirectory() as tmp:
                end_to_end(n, Path(tmp) / "aerial")
        return 0
    if sys.argv[1:2] == ["--mapping"]:
        sizes = sys.argv[2] if len(sys.argv) > 2 and not sys.argv[2].startswith("--") else "50,100,200,400"
        scene = sys.argv[sys.argv.index("--scene") + 1] if "--scene" in sys.argv else "sequence"
        sides = tuple(sys.argv[sys.argv.index("--sides") + 1].split(",")) if "--sides" in sys.argv else SIDES
        repeat = int(sys.argv[sys.argv.index("--repeat") + 1]) if "--repeat" in sys.argv else 1
        seeds = sys.argv[sys.argv.index("--seeds") + 1] if "--seeds" in sys.argv else "0"
        if set(sides) - set(SIDES):
            print(f"--sides: each of {', '.join(SIDES)}", file=sys.stderr)
            return 2
        if scene not in ("sequence", "aerial", "courtyard"):
            print("--scene: sequence, aerial or courtyard", file=sys.stderr)
            return 2
        mapping_scale([int(n) for n in sizes.split(",")], scene, sides, repeat, tuple(int(k) for k in seeds.split(",")))
        return 0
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
