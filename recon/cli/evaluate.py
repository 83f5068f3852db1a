"""``recon eval poses|cloud|stereo``: results against ground truth."""

from __future__ import annotations

import json
from pathlib import Path

from recon import ReconError
from recon.cli.common import model_dir, read_only


def register(sub) -> None:
    ev = sub.add_parser("eval", help="evaluate results against ground truth")
    ev_sub = ev.add_subparsers(dest="what", metavar="WHAT", required=True)
    poses = ev_sub.add_parser(
        "poses", help="camera poses against ground-truth cameras",
        description="Rotation errors after a chordal-mean rotation alignment, position errors after a Sim(3) "
                    "alignment of camera centres (relative to the GT extent), and relative-pose AUC at 1/5/10 "
                    "degrees over all ground-truth pairs (unregistered images count as failures).")
    poses.add_argument("model", type=Path, help="a COLMAP model folder, or a workspace (its sparse/0)")
    poses.add_argument("--gt", type=Path, required=True,
                       help="Middlebury *_par.txt, a folder of Strecha .camera files, or a COLMAP model")
    poses.add_argument("--json", action="store_true", help="print one JSON object")
    poses.set_defaults(func=poses_command)

    cloud = ev_sub.add_parser(
        "cloud", help="a point cloud against a ground-truth cloud or mesh (ETH3D-style)",
        description="Accuracy (reconstruction points within a tolerance of the GT, in observed space), "
                    "completeness (GT points within a tolerance of the reconstruction) and F1 per tolerance, "
                    "normalised per voxel as ETH3D does. Distances in the clouds' units.")
    cloud.add_argument("reconstruction", type=Path, help="PLY cloud, or a workspace (its dense/fused.ply)")
    cloud.add_argument("--gt", type=Path, required=True, help="GT point cloud or mesh (a mesh is sampled)")
    cloud.add_argument("--tolerances", default="0.01,0.02,0.05,0.1,0.2,0.5", metavar="T1,T2,...",
                       help="distance thresholds in the clouds' units (default %(default)s)")
    cloud.add_argument("--align", choices=("none", "icp"), default="none",
                       help="icp: coarse Sim(3) (from camera centres when --cameras/--gt-cameras are given, "
                            "else FPFH + RANSAC after a scale from the spread) refined by ICP")
    cloud.add_argument("--cameras", type=Path, metavar="MODEL",
                       help="the reconstruction's COLMAP model (or workspace) for the coarse alignment")
    cloud.add_argument("--gt-cameras", type=Path, metavar="GT",
                       help="ground-truth cameras (as for `eval poses --gt`) for the coarse alignment")
    cloud.add_argument("--voxel", type=float, metavar="SIZE",
                       help="voxel size for per-volume normalisation (default: the smallest tolerance)")
    cloud.add_argument("--observed-radius", type=float, metavar="R",
                       help="evaluate accuracy only on points within R of the GT (default: every point counts)")
    cloud.add_argument("--mesh-samples", type=int, default=1_000_000, metavar="N",
                       help="points sampled on a GT mesh (default %(default)s)")
    cloud.add_argument("--gt-surface", type=Path, metavar="MESH",
                       help="the GT's exact surface (a synthetic scene's gt/mesh.ply): accuracy is the distance "
                            "to it, point to triangle, not to the nearest --gt point; completeness stays")
    cloud.add_argument("--errors-ply", type=Path, metavar="OUT.ply",
                       help="write the (aligned) reconstruction coloured by its distance to the GT")
    cloud.add_argument("--json", action="store_true", help="print one JSON object")
    cloud.set_defaults(func=cloud_command)

    st = ev_sub.add_parser(
        "stereo", help="a disparity map against ground truth (Middlebury / ETH3D two-view metrics)",
        description="bad-0.5/1/2/4 (percent), avgerr, rms, A50/A90/A95/A99 (px) and coverage.")
    st.add_argument("disparity", type=Path, help="estimated disparity of the left view (PFM, PNG/TIFF, NPY/NPZ)")
    st.add_argument("--gt", type=Path, required=True, help="GT disparity (PFM, PGM, PNG, ...); 0 or inf = unknown")
    st.add_argument("--scale", type=float, default=1.0,
                    help="GT stored value = disparity × SCALE (teddy/cones quarter size: 4, tsukuba: 16)")
    st.add_argument("--disparity-scale", type=float, default=1.0, help="the same for the estimate")
    st.add_argument("--mask", type=Path, metavar="NONOCC",
                    help="evaluate only where this mask image is white (e.g. Middlebury nonocc.png)")
    st.add_argument("--missing", choices=("bad", "skip"), default="bad",
                    help="pixels without an estimate count as errors (bad, default) or are left out (skip)")
    st.add_argument("--json", action="store_true", help="print one JSON object")
    st.set_defaults(func=stereo_command)


def poses_command(args) -> int:
    from recon.eval.poses import evaluate_poses, read_colmap_poses, read_gt_poses

    result = evaluate_poses(read_colmap_poses(model_dir(args.model)), read_gt_poses(args.gt))
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"registered {result['n_registered']}/{result['n_gt']}")
    print(f"AUC@1/5/10: {result['auc1']:.1f} / {result['auc5']:.1f} / {result['auc10']:.1f}")
    print(f"rotation error: median {result['rot_err_deg_median']:.3f} deg, max {result['rot_err_deg_max']:.3f} deg")
    print(f"position error (relative to GT extent): median {result['pos_err_rel_median']:.4f}, "
          f"max {result['pos_err_rel_max']:.4f}")
    if result["unregistered"]:
        print("unregistered: " + ", ".join(result["unregistered"]))
    return 0


def parse_floats(text: str, what: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ReconError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if not values or min(values) <= 0:
        raise ReconError(f"{what}: expected positive numbers, got {text!r}")
    return values


def cloud_command(args) -> int:
    import numpy as np

    from recon.eval.cloud import error_colors, evaluate_cloud
    from recon.io.ply import PointCloud, read_point_cloud, write_ply

    tolerances = parse_floats(args.tolerances, "--tolerances")
    path = args.reconstruction
    if (path / "workspace.json").exists():
        path = read_only(path).fused_path
    rec = read_point_cloud(path)
    gt = read_point_cloud(args.gt, mesh_samples=args.mesh_samples)
    surface = None
    if args.gt_surface:
        from recon.io.ply import read_mesh

        mesh = read_mesh(args.gt_surface)
        surface = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    points = rec.points
    transform = None
    if args.align == "icp":
        from recon import registration

        if args.cameras or args.gt_cameras:
            if not (args.cameras and args.gt_cameras):
                raise ReconError("--cameras and --gt-cameras go together")
            from recon.eval.poses import align_centres, read_colmap_poses, read_gt_poses

            s, R, t = align_centres(read_colmap_poses(model_dir(args.cameras)), read_gt_poses(args.gt_cameras))
            coarse = np.eye(4)
            coarse[:3, :3], coarse[:3, 3] = s * R, t
        else:
            coarse = registration.coarse_sim3(points, gt.points)
        transform = registration.icp_sim3(points, gt.points, coarse, voxel=min(tolerances))
        points = registration.apply(transform, points)
    result = evaluate_cloud(points, gt.points, tolerances, voxel_size=args.voxel or min(tolerances),
                            observed_radius=args.observed_radius, surface=surface)
    if args.errors_ply:
        write_ply(args.errors_ply, PointCloud(points, error_colors(result.rec_distances, max(tolerances)),
                                              scalars={"distance": result.rec_distances}))
    out = result.as_dict()
    if transform is not None:
        out["transform"] = np.asarray(transform).tolist()
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"reconstruction {result.n_points} points ({result.n_evaluated} in observed space), GT {result.n_gt}")
    print(f"{'tolerance':>10} {'accuracy':>9} {'complete':>9} {'F1':>7}")
    for t, a, c, f in zip(out["tolerances"], out["accuracy"], out["completeness"], out["f1"]):
        print(f"{t:>10g} {a:>9.4f} {c:>9.4f} {f:>7.4f}")
    return 0


def stereo_command(args) -> int:
    import cv2

    from recon.eval.stereo import evaluate_disparity
    from recon.io.maps import read_disparity

    est = read_disparity(args.disparity, args.disparity_scale)
    gt = read_disparity(args.gt, args.scale)
    if est.shape != gt.shape:
        raise ReconError(f"{args.disparity}: size {est.shape[1]}x{est.shape[0]} differs from the GT's "
                         f"{gt.shape[1]}x{gt.shape[0]}")
    mask = None
    if args.mask:
        raw = cv2.imread(str(args.mask), cv2.IMREAD_GRAYSCALE)
        if raw is None:
            raise ReconError(f"{args.mask}: not a readable mask image")
        if raw.shape != gt.shape:
            raise ReconError(f"{args.mask}: size differs from the GT's")
        mask = raw == 255 if raw.max() == 255 else raw > 0
    result = evaluate_disparity(est, gt, mask, args.missing)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"pixels evaluated {result['n_pixels']}, coverage {100 * result['coverage']:.1f} %")
    print("bad-0.5/1/2/4 (%): " + " / ".join(f"{result[f'bad_{t}']:.2f}" for t in ("0.5", "1", "2", "4")))
    print(f"avgerr {result['avgerr']:.3f} px, rms {result['rms']:.3f} px")
    print("A50/A90/A95/A99 (px): " + " / ".join(f"{result[f'a{q}']:.2f}" for q in (50, 90, 95, 99)))
    return 0
