"""Dense reconstruction: recon's default preset from the sparse model to the fused cloud, measured.

    python bench/dense.py [--datasets fountain_p11_small,temple_sparse_ring] [--synthetic object,building]
                          [--size 800x600] [--views 24] [--scene-dir DIR] [--poses ours,true]
                          [--methods planesweep,patchmatch] [--tolerances 0.01,0.02] [--set dense.KEY=VALUE ...]

Per real dataset (in ``$RECON_DATA`` or ``../shared/datasets``): our SfM, then the dense and fusion
stages, timed (wall, peak memory of the driver and of the workers), the fused point count, and
``pycolmap.stereo_fusion`` run on our own depth maps (point count, and accuracy/completeness of the
two clouds against each other at 0.5 % of the scene extent). On temple: the fraction of fused points
inside the object's bounding box from its README, after a Sim(3) of our cameras onto the true ones.
On synthetic scenes (rendered by ``recon synth`` at ``--size`` and ``--views``, or read from
``--scene-dir``), with our SfM poses and/or the true ones (points triangulated by pycolmap from our
matches), per dense method, each in a fresh process: the dense, fusion and mesh stages' wall time and
the peak memory of the driver and of the workers, then F1, accuracy and completeness of the fused
cloud and of the mesh at two tolerances (default 0.2 % and 0.5 % of the scene's extent), and per view
the share of textured pixels within 1 % of the true depth (also asserted by tests/mvs/test_dense.py).
The OpenMVS anchors (DensifyPointCloud on these 2 cores: fountain at 768×512 164 s, 568 000 points,
358 MB; the dense issue's scenes) come from the issues; OpenMVS is not rerun here.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from recon.executor import die_with_parent
from recon.synthetic.datasets import shared_datasets_dir

TEMPLE_BOX = (np.array([-0.073568, 0.021728, -0.012445]), np.array([0.028855, 0.181892, 0.062736]))


def run_stages(images: Path, ws_dir: Path, until: str, overrides=()):
    from recon.config import load_options
    from recon.pipeline import Context, run_pipeline
    from recon.workspace import Workspace

    options = load_options("default", list(overrides))
    ws = Workspace(ws_dir)
    ws.create(images)
    run_pipeline(Context(ws, options, logging.getLogger("bench"), quiet=True), until=until)
    return ws, json.loads((ws_dir / "summary.json").read_text())["stages"]


def colmap_fusion(ws, out: Path) -> np.ndarray:
    """pycolmap.stereo_fusion on our depth maps, in a COLMAP dense workspace made for it."""
    import pycolmap

    from recon.io.maps import write_colmap_array
    from recon.mvs.fusion import depth_normals
    from recon.stages.dense import load_depth_views

    names, views, _ = load_depth_views(ws)
    (out / "images").mkdir(parents=True)
    (out / "stereo" / "depth_maps").mkdir(parents=True)
    (out / "stereo" / "normal_maps").mkdir(parents=True)
    cams = {}
    for name, v in zip(names, views):
        shutil.copy(ws.dense_images_dir / f"{Path(name).stem}.png", out / "images" / name)
        write_colmap_array(out / "stereo" / "depth_maps" / f"{name}.geometric.bin",
                           np.where(np.isfinite(v.depth), v.depth, 0))
        write_colmap_array(out / "stereo" / "normal_maps" / f"{name}.geometric.bin", depth_normals(v) @ v.R.T)
        cams[name] = (v.K, v.R, v.t, v.depth.shape[1], v.depth.shape[0])
    # our sparse model (its points tell COLMAP which images overlap) with the undistorted cameras
    rec = pycolmap.Reconstruction(str(ws.root / "sparse" / "0"))
    for image in rec.images.values():
        if image.name in cams:
            K, _, _, w, h = cams[image.name]
            cam = pycolmap.Camera(model="PINHOLE", width=w, height=h, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
                                  camera_id=image.camera_id)
            rec.cameras[image.camera_id] = cam
    (out / "sparse").mkdir()
    rec.write_binary(str(out / "sparse"))
    (out / "stereo" / "fusion.cfg").write_text("".join(f"{n}\n" for n in names))
    pycolmap.logging.minloglevel = 2
    options = pycolmap.StereoFusionOptions()
    options.min_num_pixels = 3  # as ours: the reference and two consistent views (COLMAP's default: 5)
    pycolmap.stereo_fusion(str(out / "fused.ply"), str(out), input_type="geometric", options=options,
                           output_type="PLY")
    from recon.io.ply import read_point_cloud

    return read_point_cloud(out / "fused.ply").points


def real(name: str, root: Path, tmp: Path, overrides=()) -> None:
    from recon.eval.cloud import evaluate_cloud
    from recon.io.ply import read_point_cloud

    base = root / name
    images = base / "images" if (base / "images").is_dir() else base
    ws, _ = run_stages(images, tmp / name, "sfm")
    t0 = time.perf_counter()
    ws, stages = run_stages(images, tmp / name, "fusion", overrides)
    wall = time.perf_counter() - t0
    cloud = read_point_cloud(ws.root / "dense" / "fused.ply")
    dense, fusion = stages["dense"], stages["fusion"]
    peak = max(dense["peak_rss_mb"], dense["workers_peak_rss_mb"], fusion["peak_rss_mb"])
    print(f"{name}: sparse → fused {wall:.1f} s (dense {dense['wall_s']:.1f} s, fusion {fusion['wall_s']:.1f} s), "
          f"{len(cloud)} points, peak {peak:.0f} MiB, {dense['counts']['image_size']} px", flush=True)
    theirs = colmap_fusion(ws, tmp / f"{name}_colmap")
    extent = float(np.linalg.norm(np.percentile(cloud.points, 99, 0) - np.percentile(cloud.points, 1, 0)))
    tau = 0.005 * extent
    vs = evaluate_cloud(cloud.points, theirs, (tau,), voxel_size=tau)
    print(f"  pycolmap.stereo_fusion on our depth maps: {len(theirs)} points; ours against it at {tau:.4g}: "
          f"accuracy {vs.accuracy[0]:.3f}, completeness {vs.completeness[0]:.3f}", flush=True)
    if name == "temple_sparse_ring":
        from recon.eval.poses import align_centres, read_colmap_poses, read_gt_poses

        s, R, t = align_centres(read_colmap_poses(ws.model_dir(0)), read_gt_poses(base / "templeSR_par.txt"))
        aligned = s * cloud.points @ R.T + t
        lo, hi = TEMPLE_BOX
        margin = 0.05 * (hi - lo)
        inside = np.all((aligned >= lo - margin) & (aligned <= hi + margin), axis=1)
        print(f"  temple: {100 * inside.mean():.1f} % of fused points inside the README bounding box (+5 %)")
        import trimesh

        t0 = time.perf_counter()
        ws, stages = run_stages(images, tmp / name, "mesh", overrides)
        closed = trimesh.load(ws.root / "mesh" / "mesh_closed.ply", force="mesh")
        vertices = s * closed.vertices @ R.T + t
        within = np.all((vertices >= lo - margin) & (vertices <= hi + margin), axis=1)
        print(f"  temple mesh stage {time.perf_counter() - t0:.1f} s: closed mesh {len(closed.faces)} faces, "
              f"watertight {closed.is_watertight}, volume {closed.volume * s**3 * 1e6:.0f} cm³, "
              f"{100 * within.mean():.1f} % of its vertices inside the box (+5 %)", flush=True)


def synthetic(name: str, tmp: Path, args) -> None:
    """Per method: dense → mesh on the scene with our SfM poses and/or the true ones, timed, with the
    peak memory of the driver and the workers per stage, and scored against the truth."""
    from recon.synthetic.scenes import write_scene

    if args.scene_dir:
        scene = Path(args.scene_dir)
    else:
        width, height = (int(v) for v in args.size.lower().split("x"))
        scene = write_scene(name, tmp / f"synthetic_{name}", width, height, views=args.views)
    info = json.loads((scene / "scene.json").read_text())
    print(f"synthetic {info['name']}: {len(info['views'])} views of {info['width']}×{info['height']}", flush=True)
    tolerances = ([float(t) for t in args.tolerances.split(",")] if args.tolerances
                  else [0.002 * info["extent_m"], 0.005 * info["extent_m"]])
    sides = []
    if "ours" in args.poses:
        ws, _ = run_stages(scene / "images", tmp / f"ws_{name}", "sfm")
        sides.append(("our SfM poses", ws))
    if "true" in args.poses:
        sides.append(("true poses", true_pose_model(scene, tmp / f"ws_{name}_true")))
    for label, ws in sides:
        for method in args.methods.split(","):
            overrides = [*args.set, f"dense.method={method}"]
            # in a fresh process: a driver's memory is not returned to the system between runs
            sets = [a for o in overrides for a in ("--set", o)]
            out = subprocess.run([sys.executable, __file__, "--stages-of", str(ws.root), *sets],
                                 capture_output=True, text=True, check=True, preexec_fn=die_with_parent)
            stages = json.loads(out.stdout.strip().splitlines()[-1])
            d, f, m = stages["dense"], stages["fusion"], stages["mesh"]
            print(f"synthetic {name} ({label}) {method}: dense {d['wall_s']:.1f} s (driver {d['peak_mb']:.0f} MiB, "
                  f"workers {d['workers_peak_mb']:.0f} MiB), fusion {f['wall_s']:.1f} s (driver {f['peak_mb']:.0f}, "
                  f"workers {f['workers_peak_mb']:.0f} MiB), mesh {m['wall_s']:.1f} s ({m['peak_mb']:.0f} MiB); "
                  f"{f['counts']['points']} fused points", flush=True)
            score(f"{name}_{method}", f"{label}, {method}", ws, scene, tmp, tolerances)


def true_pose_model(scene: Path, ws_dir: Path):
    """A workspace whose sparse/0 holds the true cameras with points triangulated by pycolmap from our
    verified matches (the dense stage needs sparse points for its sources and depth ranges)."""
    import pycolmap

    from recon.io.database import Database
    from recon.synthetic.scenes import load_views

    ws, _ = run_stages(scene / "images", ws_dir, "geometry")
    with Database(ws.database_path, readonly=True) as db:
        ids = {im.name: (im.image_id, im.camera_id) for im in db.images()}
    rec = pycolmap.Reconstruction()
    for view in sorted(load_views(scene), key=lambda v: v.name):
        image_id, camera_id = ids[view.name]
        if camera_id not in rec.cameras:  # the database's model (SIMPLE_RADIAL) with the true intrinsics
            rec.add_camera_with_trivial_rig(pycolmap.Camera(
                model="SIMPLE_RADIAL", width=view.width, height=view.height,
                params=[view.K[0, 0], view.K[0, 2], view.K[1, 2], 0.0], camera_id=camera_id))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=view.name, camera_id=camera_id, image_id=image_id),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(view.R), view.t))
    out = ws.root / "sparse" / "0"
    out.mkdir(parents=True)
    pycolmap.logging.minloglevel = 2
    pycolmap.triangulate_points(rec, ws.database_path, scene / "images", out)
    return ws


def dense_fusion_mesh(ws, overrides=()) -> dict:
    """The dense, fusion and mesh stages on a workspace's sparse/0, outside the orchestrator: per stage
    its counts, wall time and the peak memory of this process (the driver) and of the workers (MiB)."""
    from recon.config import load_options
    from recon.executor import peak_rss_mb, reset_peak_rss
    from recon.pipeline import Context
    from recon.stages import dense, fusion, mesh

    ctx = Context(ws, load_options("default", list(overrides)), logging.getLogger("bench"), quiet=True)
    out = {}
    try:
        for stage in (dense, fusion, mesh):
            stage.clear(ws)
            reset_peak_rss()
            ctx.executor.worker_peak_mb = 0.0
            t0 = time.perf_counter()
            counts = stage.run(ctx)
            out[stage.__name__.rsplit(".", 1)[1]] = {"counts": counts, "wall_s": time.perf_counter() - t0,
                                                     "peak_mb": peak_rss_mb(), "workers_peak_mb": ctx.executor.worker_peak_mb}
    finally:
        ctx.executor.close()
    return out


def depth_shares(ws, scene: Path) -> dict[str, float]:
    """Per view: the share of its textured pixels with a true depth (grey std > 1.5 over 7×7, as the
    tests) that get a point of our depth map within 1 % of the true depth — our pixels carried into the
    true camera by the Sim(3) of our camera centres onto the true ones, so it holds for our SfM poses."""
    import cv2

    from recon.geometry import umeyama
    from recon.io.maps import read_pfm
    from recon.mvs.fusion import backproject
    from recon.stages.dense import load_depth_views
    from recon.synthetic.scenes import load_views

    names, views, _ = load_depth_views(ws)
    truth = {v.name: v for v in load_views(scene)}
    ours_c = np.array([-v.R.T @ v.t for v in views])
    true_c = np.array([-truth[n].R.T @ truth[n].t for n in names])
    s, R_a, t_a = umeyama(ours_c, true_c)
    shares = {}
    for name, view in zip(names, views):
        gt = read_pfm(scene / "gt" / "depth" / f"{Path(name).stem}.pfm")
        gray = cv2.imread(str(scene / "images" / name), cv2.IMREAD_GRAYSCALE).astype(np.float32)
        std = np.sqrt(np.maximum(cv2.blur(gray**2, (7, 7)) - cv2.blur(gray, (7, 7)) ** 2, 0))
        textured = np.isfinite(gt) & (std > 1.5)
        rows, cols = np.nonzero(np.isfinite(view.depth))
        X = s * backproject(view, rows, cols) @ R_a.T + t_a  # in the true world
        true = truth[name]
        Xc = X @ true.R.T + true.t
        q = Xc @ true.K.T
        u, v = np.floor(q[:, 0] / q[:, 2]).astype(int), np.floor(q[:, 1] / q[:, 2]).astype(int)
        inside = (Xc[:, 2] > 0) & (u >= 0) & (u < gt.shape[1]) & (v >= 0) & (v < gt.shape[0])
        u, v, z = u[inside], v[inside], Xc[inside, 2]
        with np.errstate(invalid="ignore"):
            close = np.abs(z - gt[v, u]) < 0.01 * gt[v, u]
        good = np.zeros(gt.shape, bool)
        good[v[close], u[close]] = True
        shares[name] = float((good & textured).sum() / max(textured.sum(), 1))
    return shares


def score(name: str, label: str, ws, scene: Path, tmp: Path, tolerances: list[float]) -> None:
    """F1, accuracy and completeness of the fused cloud and of the mesh (sampled) against the scene's
    truth at ``tolerances`` (m), and the depth maps' share of good pixels."""
    import trimesh

    from recon.cli import main as cli
    from recon.io.ply import PointCloud, write_ply

    mesh = trimesh.load(ws.root / "mesh" / "mesh.ply", force="mesh")
    samples, _ = trimesh.sample.sample_surface(mesh, 500_000, seed=0)
    write_ply(tmp / f"{name}_mesh.ply", PointCloud(np.asarray(samples)))
    def evaluate(path: Path, *options: str) -> dict:
        out = tmp / f"{name}_{path.stem}.json"
        with open(out, "w") as handle:
            stdout, sys.stdout = sys.stdout, handle
            try:
                cli(["eval", "cloud", str(path), "--gt", str(scene / "gt" / "points.ply"), *options,
                     "--tolerances", ",".join(f"{t:.5g}" for t in tolerances), "--json"])
            finally:
                sys.stdout = stdout
        return json.loads(out.read_text())

    for kind, path in (("fused", ws.root / "dense" / "fused.ply"), ("mesh", tmp / f"{name}_mesh.ply")):
        r = evaluate(path, "--align", "icp", "--cameras", str(ws.root), "--gt-cameras", str(scene / "gt" / "sparse"))
        print(f"  {label} {kind}: " + "; ".join(
            f"@{t:.3g} m F1 {r['f1'][k]:.3f} (accuracy {r['accuracy'][k]:.3f}, completeness {r['completeness'][k]:.3f})"
            for k, t in enumerate(tolerances)), flush=True)
        if label.startswith("true poses"):  # in the scene's frame: accuracy to the exact mesh too
            r = evaluate(path, "--gt-surface", str(scene / "gt" / "mesh.ply"))
            print(f"  {label} {kind}, accuracy to the exact mesh (unaligned): " + "; ".join(
                f"@{t:.3g} m {a:.3f} (F1 {f:.3f})" for t, a, f in zip(tolerances, r["accuracy"], r["f1"])), flush=True)
    shares = np.array(list(depth_shares(ws, scene).values()))
    print(f"  {label} depth maps: textured pixels within 1 % of the true depth per view: min {shares.min():.3f}, "
          f"median {np.median(shares):.3f}, {int((shares >= 0.8).sum())} of {len(shares)} views ≥ 0.8", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", default="fountain_p11_small,temple_sparse_ring")
    parser.add_argument("--synthetic", default="object,building", help="synthetic scenes (recon synth --scene)")
    parser.add_argument("--size", default="640x480", metavar="WxH", help="their image size (default %(default)s)")
    parser.add_argument("--views", type=int, help="their number of views (default: the scene's)")
    parser.add_argument("--scene-dir", help="a scene written by recon synth, instead of rendering --synthetic")
    parser.add_argument("--poses", default="ours,true", help="which cameras densify: ours (our SfM), true")
    parser.add_argument("--methods", default="planesweep", help="dense methods to compare, e.g. planesweep,patchmatch")
    parser.add_argument("--tolerances", help="metres, comma-separated (default: 0.2 %% and 0.5 %% of the extent)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="preset overrides for the dense side, e.g. dense.method=sgbm")
    parser.add_argument("--stages-of", help=argparse.SUPPRESS)  # the dense, fusion and mesh stages of a workspace
    args = parser.parse_args()
    if args.stages_of:
        from recon.workspace import Workspace

        print(json.dumps(dense_fusion_mesh(Workspace(Path(args.stages_of)), args.set)))
        return 0
    if args.set:
        print("overrides:", " ".join(args.set))
    root = shared_datasets_dir()
    with tempfile.TemporaryDirectory() as tmp:
        for name in [Path(args.scene_dir).name] if args.scene_dir else filter(None, args.synthetic.split(",")):
            synthetic(name, Path(tmp), args)
        for name in filter(None, args.datasets.split(",")):
            if root is None:
                print("shared datasets not found: set RECON_DATA")
                return 1
            real(name, root, Path(tmp), args.set)
    return 0


if __name__ == "__main__":
    sys.exit(main())
