"""The ``recon`` command line. Exit codes: 0 done; 1 the job failed (one line on stderr: the reason and
what to do); 2 a usage, option or preset error (before any work); 3 ``check-colmap --strict`` found a
disagreement; 130 interrupted (SIGINT or SIGTERM), the work so far kept."""

from __future__ import annotations

import argparse
import errno
import json
import signal
import sys
import traceback
from pathlib import Path

from recon import Interrupted, OptionError, ReconError, __version__
from recon.export import FORMATS as EXPORT_FORMATS


def _add_run_arguments(p: argparse.ArgumentParser) -> None:
    from recon.config import available_presets
    from recon.pipeline import STAGE_NAMES

    p.add_argument("images", type=Path, nargs="?",
                   help="folder of photographs (searched recursively; JPEG, PNG, TIFF); default: the folder the "
                        "workspace was made for")
    p.add_argument("--images", dest="images_option", type=Path, metavar="DIR",
                   help="the same as IMAGES: a workspace whose folder moved is re-pointed to DIR when its files "
                        "are the same (names, sizes, content)")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="WORKSPACE",
                   help="run directory; rerunning on it skips finished stages and resumes interrupted ones")
    p.add_argument("--preset", default="default",
                   help=f"pipeline preset: {', '.join(available_presets())}, or a path to a .toml file "
                        "(default: %(default)s)")
    p.add_argument("--until", choices=STAGE_NAMES, metavar="STAGE",
                   help=f"stop after this stage ({', '.join(STAGE_NAMES)})")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a preset option, e.g. --set features.max_num_features=4096 (repeatable)")
    p.add_argument("--workers", type=int, metavar="N", help="parallel worker processes (default: all cores)")
    p.add_argument("--executor", choices=("local", "dask"), help="where parallel stages run: a local process "
                   "pool (default) or Dask distributed")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="with --executor dask: a running Dask scheduler (default: start a LocalCluster)")
    p.add_argument("--single-camera", action="store_true", help="one camera for all images")
    p.add_argument("--camera-model", metavar="MODEL",
                   help="SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL (default), RADIAL or OPENCV")
    p.add_argument("--camera-params", metavar="P1,P2,...",
                   help="known intrinsics in COLMAP's order for the camera model (trusted)")
    p.add_argument("--fix-intrinsics", action="store_true",
                   help="keep the intrinsics fixed in bundle adjustment (with --camera-params)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or stage messages on the terminal")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="recon",
        description="Photogrammetry on the CPU: photographs → camera poses, sparse model, dense cloud, mesh.",
    )
    parser.add_argument("--version", action="version", version=f"recon {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    run = sub.add_parser("run", help="run the pipeline on a folder of images",
                         description="Run the pipeline stages in order (ingest → features → pairs → matches → "
                                     "geometry → sfm → dense → fusion → mesh → export → report).")
    _add_run_arguments(run)

    sfm = sub.add_parser("sfm", help="run the pipeline up to the sparse model (= run --until sfm)",
                         description="Same as `recon run --until sfm`.")
    _add_run_arguments(sfm)

    info = sub.add_parser("info", help="what a workspace holds, per stage", description=
                          "Show each stage's status, wall time, peak memory and counts.")
    info.add_argument("workspace", type=Path, help="a run directory made by `recon run`")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")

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

    cloud = ev_sub.add_parser(
        "cloud", help="a point cloud against a ground-truth cloud or mesh (ETH3D-style)",
        description="Accuracy (reconstruction points within a tolerance of the GT, in observed space), "
                    "completeness (GT points within a tolerance of the reconstruction) and F1 per tolerance, "
                    "normalised per voxel as ETH3D does. Distances in the clouds' units.")
    cloud.add_argument("reconstruction", type=Path, help="PLY cloud, or a workspace (its dense/fused.ply)")
    cloud.add_argument("--gt", type=Path, required=True, help="GT point cloud or mesh (a mesh is sampled)")
    cloud.add_argument("--tolerances", default="0.01,0.02,0.05,0.1,0.2,0.5", metavar="T1,T2,...")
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
    cloud.add_argument("--errors-ply", type=Path, metavar="OUT.ply",
                       help="write the (aligned) reconstruction coloured by its distance to the GT")
    cloud.add_argument("--json", action="store_true", help="print one JSON object")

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
    rep = sub.add_parser("report", help="(re)write WORKSPACE/report.html",
                         description="A self-contained HTML page of the run: timings, images, keypoints, match "
                                     "graph, sparse model, COLMAP comparison, depth maps, cloud, mesh, evaluation "
                                     "and an interactive 3D view; no network needed to open it.")
    rep.add_argument("workspace", type=Path)
    rep.add_argument("--gt", type=Path, help="ground-truth cameras to evaluate the poses against")

    view = sub.add_parser("view", help="look at a workspace's model in a window, or render it to a PNG",
                          description="Open a pyvista window on the sparse model, the fused cloud or the mesh, "
                                      "with the cameras; --screenshot renders offscreen instead.")
    view.add_argument("workspace", type=Path)
    view.add_argument("--what", choices=("sparse", "dense", "mesh"), default=None,
                      help="default: the mesh if there is one, else the fused cloud, else the sparse model")
    view.add_argument("--screenshot", type=Path, metavar="FILE.png", help="render offscreen into this file")

    exp = sub.add_parser(
        "export", help="write a workspace's model, cloud or mesh in another format",
        description="colmap: OUT/sparse/ (binary, or --text) of sparse/0; ply: OUT/fused.ply (or OUT/sparse.ply "
                    "without a dense run); glb, obj: OUT/mesh.glb|obj from mesh/mesh.ply; nerfstudio: "
                    "OUT/transforms.json with the registered images undistorted into OUT/images/.")
    exp.add_argument("workspace", type=Path)
    exp.add_argument("--format", required=True, choices=EXPORT_FORMATS)
    exp.add_argument("-o", "--output", type=Path, required=True, metavar="OUT_DIR")
    exp.add_argument("--text", action="store_true", help="colmap: text files instead of binary")
    exp.add_argument("--max-size", type=int, default=0,
                     help="nerfstudio: longest image side in pixels (default: the original size)")

    merge = sub.add_parser(
        "merge", help="register several point clouds to each other and merge them",
        description="Pairwise global registration (FPFH + RANSAC) and ICP, then a multi-way pose graph "
                    "(Open3D), for clouds of several sub-models, runs or stereo pairs; writes the merged cloud "
                    "(in the first cloud's frame) and the transforms (OUT.json).")
    merge.add_argument("clouds", type=Path, nargs="+", help="PLY clouds (two or more)")
    merge.add_argument("-o", "--output", type=Path, required=True, metavar="MERGED.ply")
    merge.add_argument("--voxel", type=float, help="registration voxel (default: 1/50 of the first cloud's spread)")
    merge.add_argument("--with-scale", action="store_true", help="estimate a scale per cloud (separate SfM models)")

    chk = sub.add_parser(
        "check-colmap", help="compare a workspace's sparse model with COLMAP's on the same images",
        description="Run pycolmap's incremental mapper on the workspace's own database (same features and "
                    "matches) and pycolmap's full CPU pipeline on the same images, and compare each with "
                    "sparse/0: registered images, points, track length, reprojection error, per-image rotation "
                    "and centre differences after alignment, relative-pose AUC, time and memory. Writes "
                    "WORKSPACE/check/colmap.json.")
    chk.add_argument("workspace", type=Path)
    chk.add_argument("--gt", type=Path, help="ground-truth cameras (as for `eval poses --gt`): score all sides")
    chk.add_argument("--only", choices=("same-matches", "full"), help="run one COLMAP side only")
    chk.add_argument("--strict", action="store_true",
                     help="exit 3 when a disagreement is flagged (rotation > 1 degree, or a registration difference)")
    chk.add_argument("--json", action="store_true", help="print the JSON record")

    cal = sub.add_parser(
        "calibrate", help="chessboard calibration of a camera or a stereo rig",
        description="Detect chessboard corners (sub-pixel), calibrate (OpenCV), drop views whose RMS "
                    "reprojection error exceeds --max-view-rms, and write calibration.json, calibration.yml, "
                    "corners.png and (stereo) rectified.png into OUT.")
    cal.add_argument("images", type=Path, help="folder of chessboard images")
    cal.add_argument("-o", "--output", type=Path, required=True, metavar="OUT")
    cal.add_argument("--pattern", default="chessboard:9x6", help="chessboard:COLSxROWS inner corners "
                     "(default %(default)s)")
    cal.add_argument("--square", type=float, default=1.0, help="square size in the output units (e.g. 0.025 m)")
    cal.add_argument("--stereo", nargs=2, metavar=("LEFT_GLOB", "RIGHT_GLOB"),
                     help="calibrate a rig: globs inside IMAGES for the left and right views, paired in sorted order")
    cal.add_argument("--max-view-rms", type=float, default=1.0, help="drop views above this RMS (px)")

    st = sub.add_parser(
        "stereo", help="disparity, depth and a point cloud from a stereo pair",
        description="Rectify (with --calib), compute the disparity (census-sgm, sgbm or sgbm-wls) with a "
                    "left-right check and filling, then depth Z = f*B/(d + doffs), its uncertainty, and a "
                    "coloured cloud through Q. Already rectified pairs need no calibration.")
    st.add_argument("left", type=Path, nargs="?", help="left image")
    st.add_argument("right", type=Path, nargs="?", help="right image")
    st.add_argument("-o", "--output", type=Path, required=True, metavar="OUT")
    st.add_argument("--sequence", nargs=2, type=Path, metavar=("LEFT_DIR", "RIGHT_DIR"),
                    help="a sequence of pairs: one result per frame and a cloud merged by ICP")
    st.add_argument("--calib", type=Path, help="calibration.json from `recon calibrate --stereo`")
    st.add_argument("--method", choices=("census-sgm", "sgbm", "sgbm-wls"), default="census-sgm")
    st.add_argument("--num-disparities", type=int, default=64)
    st.add_argument("--min-disparity", type=int, default=0)
    st.add_argument("--block-size", type=int, default=5, help="SGBM window (odd)")
    st.add_argument("--no-fill", action="store_true", help="leave pixels failing the left-right check unknown")
    st.add_argument("--focal", type=float, help="rectified input without --calib: focal length (px)")
    st.add_argument("--baseline", type=float, help="rectified input without --calib: baseline (output units)")
    st.add_argument("--doffs", type=float, default=0.0, help="x difference of the principal points (px)")
    st.add_argument("--cx", type=float, help="rectified input: principal point x (px, OpenCV; default centre)")
    st.add_argument("--cy", type=float, help="rectified input: principal point y (px, OpenCV; default centre)")
    st.add_argument("--voxel", type=float, help="sequence: voxel size of the merged cloud")

    from recon.synthetic.scenes import DEFAULT_SEED, DEFAULT_VIEWS, SCENES

    syn = sub.add_parser(
        "synth", help="render a synthetic scene with exact ground truth (for tests and benchmarks)",
        description="Render a textured scene from known cameras: OUT/images/*.png, the true cameras "
                    "(OUT/gt/sparse, COLMAP text), z-depth maps (OUT/gt/depth/*.pfm), the mesh and 200 000 "
                    "points on its visible surface (OUT/gt/mesh.ply, points.ply), OUT/scene.json.")
    syn.add_argument("output", type=Path, metavar="OUT", help="folder to write the scene into")
    syn.add_argument("--scene", choices=SCENES, default="object",
                     help="object: boxes, a sphere and a cylinder on textured ground; building: a house seen "
                          "along an arc; texture: a textureless block beside a wall of repeated bricks "
                          "(default %(default)s)")
    syn.add_argument("--views", type=int, metavar="N",
                     help="views spread along the scene's path (default: " + ", ".join(
                         f"{k} {v}" for k, v in DEFAULT_VIEWS.items()) + "; neighbours ≤ 15° apart at those)")
    syn.add_argument("--size", default="640x480", metavar="WxH", help="image size in pixels (default %(default)s)")
    syn.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the surface texture (default "
                     "%(default)s)")
    return parser


def _cmd_synth(args) -> int:
    from recon.synthetic.scenes import write_scene

    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise OptionError(f"--size {args.size!r}: expected WIDTHxHEIGHT, e.g. 1024x768") from None
    if width < 16 or height < 16:
        raise OptionError(f"--size {args.size}: at least 16x16 pixels")
    if args.views is not None and args.views < 2:
        raise OptionError(f"--views {args.views}: at least 2")
    out = write_scene(args.scene, args.output, width, height, views=args.views, seed=args.seed)
    count = len(list((out / "images").glob("*.png")))
    print(f"wrote the {args.scene} scene, {count} views of {width}x{height}, into {out}")
    return 0


def _cmd_report(args) -> int:
    from recon.report import build_report

    ws = _read_only(args.workspace)
    print(f"wrote {build_report(ws, args.gt)}")
    return 0


def _read_only(path: Path):
    """The workspace at ``path`` for a command that reads it: no lock, but a note on stderr when a run is
    writing it (what is read may change under the command)."""
    from recon.workspace import Workspace

    ws = Workspace(path)
    ws.require()
    writer = ws.writer()
    if writer:
        print(f"recon: note: {path} is being written by {writer}; reading it as it is now, without a lock",
              file=sys.stderr)
    return ws


def _cmd_view(args) -> int:
    from recon.report.view import show

    ws = _read_only(args.workspace)
    what = show(ws, args.what, args.screenshot)
    if args.screenshot:
        print(f"rendered the {what} into {args.screenshot}")
    return 0


def _cmd_export(args) -> int:
    from recon.export import export

    _read_only(args.workspace)
    files = export(args.workspace, args.format, args.output, text=args.text, max_size=args.max_size)
    print(f"exported {args.format}: {len(files)} files in {args.output}")
    return 0


def _cmd_merge(args) -> int:
    import numpy as np

    from recon.geometry.cloud import concatenate, transformed
    from recon.io.atomic import write_json
    from recon.io.ply import read_point_cloud, write_ply
    from recon.registration import merge_clouds

    if len(args.clouds) < 2:
        raise ReconError("recon merge needs at least two clouds")
    clouds = [read_point_cloud(p) for p in args.clouds]
    transforms = merge_clouds([c.points for c in clouds], args.voxel, args.with_scale)
    merged = concatenate([transformed(c, T) for T, c in zip(transforms, clouds)])
    write_ply(args.output, merged)
    write_json(args.output.with_suffix(".json"), {
        "convention": "X_first = T X_cloud", "clouds": [str(p) for p in args.clouds],
        "transforms": [np.asarray(T).tolist() for T in transforms]})
    print(f"merged {len(clouds)} clouds, {len(merged)} points, into {args.output}")
    return 0


def _cmd_check_colmap(args) -> int:
    from recon.check import SIDES, check_colmap, format_table
    from recon.config import RunOptions, set_option
    from recon.pipeline import setup_logging
    from recon.workspace import Workspace

    ws = Workspace(args.workspace)
    ws.require()
    options = RunOptions()
    for key, value in (ws.read_summary(repair=False).get("options") or {}).get("features", {}).items():
        set_option(options, f"features.{key}", value)  # COLMAP's side runs at our processing size
    sides = (args.only.replace("-", "_"),) if args.only else SIDES
    with ws.lock("check-colmap"):
        log = setup_logging(ws, args.json)
        record = check_colmap(ws, options, args.gt, sides, log)
    print(json.dumps(record, indent=2) if args.json else format_table(record, sides))
    return 3 if args.strict and record["flagged"] else 0


def _cmd_calibrate(args) -> int:
    import cv2

    from recon.stereo.calibrate import CalibrationOptions, calibrate, corners_picture, write_calibration
    from recon.stereo.rectify import lines_picture, rectification, rectify_pair
    from recon.io.images import write_png

    kind, _, dims = args.pattern.partition(":")
    try:
        cols, rows = (int(x) for x in dims.lower().split("x"))
    except ValueError:
        raise ReconError(f"--pattern {args.pattern!r}: expected chessboard:COLSxROWS, e.g. chessboard:9x6") from None
    if kind != "chessboard":
        raise ReconError(f"--pattern {args.pattern!r}: only chessboard patterns are supported")
    if not args.images.is_dir():
        raise ReconError(f"{args.images}: not a folder")
    options = CalibrationOptions(pattern=(cols, rows), square_size=args.square, max_view_rms=args.max_view_rms)
    exts = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".ppm", ".pgm"}
    if args.stereo:
        left = sorted(args.images.glob(args.stereo[0]))
        right = sorted(args.images.glob(args.stereo[1]))
        if not left:
            raise ReconError(f"{args.images}: no image matches {args.stereo[0]!r}")
    else:
        left, right = sorted(p for p in args.images.iterdir() if p.suffix.lower() in exts), None
    calib = calibrate(left, right, options)
    out = args.output
    out.mkdir(parents=True, exist_ok=True)
    write_calibration(out / "calibration.json", calib)
    write_calibration(out / "calibration.yml", calib)
    first = next(p for p in left if p.name in calib.views)
    picture = corners_picture(first, options.pattern)
    if picture is not None:
        write_png(out / "corners.png", picture)
    print(f"views used {len(calib.views)}, dropped {len(calib.dropped)}"
          + "".join(f"\n  {name}: {why}" for name, why in calib.dropped.items()))
    print(f"left: RMS {calib.left.rms:.3f} px, fx {calib.left.K[0][0]:.1f} fy {calib.left.K[1][1]:.1f}")
    if calib.right is not None:
        rect = rectification(calib)
        i = [p.name for p in left].index(first.name)
        pair = rectify_pair(rect, cv2.imread(str(left[i])), cv2.imread(str(right[i])))
        write_png(out / "rectified.png", lines_picture(*pair))
        print(f"right: RMS {calib.right.rms:.3f} px; stereo RMS {calib.rms:.3f} px; baseline {calib.baseline:.5g}")
    print(f"wrote {out / 'calibration.json'}")
    return 0


def _cmd_stereo(args) -> int:
    from recon.stereo.calibrate import Calibration
    from recon.stereo.disparity import DisparityOptions
    from recon.stereo.workflow import StereoOptions, run_pair, run_sequence

    calib = Calibration.from_file(args.calib) if args.calib else None
    if calib is not None and calib.right is None:
        raise ReconError(f"{args.calib}: a mono calibration; run `recon calibrate --stereo` for a rig")
    options = StereoOptions(
        DisparityOptions(method=args.method, num_disparities=args.num_disparities,
                         min_disparity=args.min_disparity, block_size=args.block_size, fill=not args.no_fill),
        focal=args.focal, baseline=args.baseline, doffs=args.doffs, cx=args.cx, cy=args.cy)
    if args.sequence:
        if args.left or args.right:
            raise ReconError("give either LEFT RIGHT or --sequence LEFT_DIR RIGHT_DIR, not both")
        summary = run_sequence(*args.sequence, args.output, options, calib, args.voxel)
        print(f"{summary['frames']} frames merged into {args.output / 'merged.ply'} ({summary['points']} points)")
        return 0
    if not (args.left and args.right):
        raise ReconError("recon stereo needs LEFT and RIGHT images (or --sequence LEFT_DIR RIGHT_DIR)")
    record, _ = run_pair(args.left, args.right, args.output, options, calib)
    print(f"disparity {args.output / 'disparity.pfm'}: {100 * record['consistent_fraction']:.1f} % consistent, "
          f"{record['disparity_s']:.2f} s ({record['disparity_s_per_megapixel']:.2f} s/MP)")
    if "points" in record:
        print(f"depth and cloud: {record['points']} points in {args.output / 'cloud.ply'}")
    return 0


def _options_from_args(args):
    """The run's options: the preset, ``--set`` and the flags, validated (``OptionError``: exit 2)."""
    from recon.config import load_options, set_option, validate

    options = load_options(args.preset, args.overrides)
    if args.workers is not None:
        if args.workers < 1:
            raise OptionError(f"--workers {args.workers}: must be at least 1")
        options.workers = args.workers
    if args.executor:
        options.executor = args.executor
    if args.scheduler:
        options.scheduler = args.scheduler
    if args.single_camera:
        options.ingest.single_camera = True
    if args.camera_model:
        set_option(options, "ingest.camera_model", args.camera_model.upper())
    if args.camera_params:
        set_option(options, "ingest.camera_params", args.camera_params)
    if args.fix_intrinsics:
        options.sfm.fix_intrinsics = True
    return validate(options)


def _images_folder(args) -> Path:
    """The image folder of ``recon run``: IMAGES or --images, else the one the workspace remembers."""
    from recon.io.atomic import DamagedFile, read_json
    from recon.workspace import Workspace

    if args.images and args.images_option and args.images.resolve() != args.images_option.resolve():
        raise OptionError("give the image folder once: IMAGES or --images")
    images = args.images or args.images_option
    if images is None:
        try:
            meta = read_json(Workspace(args.output).meta_path)
        except DamagedFile:
            meta = None
        if not meta or "images_dir" not in meta:
            raise OptionError(f"{args.output} is not a workspace yet: give the folder of images")
        images = Path(meta["images_dir"])
    if not images.is_dir():
        raise ReconError(f"{images}: not a folder of images")
    return images


def _cmd_run(args, until: str | None) -> int:
    from recon.pipeline import Context, run_pipeline, setup_logging
    from recon.workspace import Workspace

    options = _options_from_args(args)  # before the workspace is created or touched
    images = _images_folder(args)
    ws = Workspace(args.output)
    with ws.lock("run"):
        moved = ws.create(images)
        log = setup_logging(ws, args.quiet)
        log.debug(f"recon {__version__}: {' '.join(sys.argv)}")
        if moved:
            log.info(moved)
        ctx = Context(ws, options, log, quiet=args.quiet)
        summary = run_pipeline(ctx, until=until or args.until)
        if not args.quiet:
            _print_info(ws)
        if options.check_colmap and summary["stages"].get("sfm", {}).get("status") in ("done", "cached"):
            from recon.check import check_colmap, format_table

            record = check_colmap(ws, options, log=log)
            if not args.quiet:
                print(format_table(record))
            if summary["stages"].get("report", {}).get("status") in ("done", "cached"):
                from recon.report import build_report

                build_report(ws)  # with the comparison
        log.debug("finished: " + json.dumps({k: v.get("status") for k, v in summary["stages"].items()}))
    return 0


def _print_info(ws) -> None:
    from recon.pipeline import format_counts, workspace_info

    rows = workspace_info(ws)
    print(f"workspace {ws.root}")
    print(f"{'stage':<10} {'status':<14} {'wall s':>8} {'peak MiB':>9}  counts")
    for r in rows:
        counts = format_counts(r["counts"])
        wall = f"{r['wall_s']:.1f}" if r["wall_s"] is not None else "-"
        peak = f"{r['peak_rss_mb']:.0f}" if r["peak_rss_mb"] is not None else "-"
        print(f"{r['stage']:<10} {r['status']:<14} {wall:>8} {peak:>9}  {counts}")


def _cmd_info(args) -> int:
    from recon.pipeline import workspace_info

    ws = _read_only(args.workspace)
    if args.json:
        print(json.dumps(workspace_info(ws), indent=2))
    else:
        _print_info(ws)
    for notice in ws.notices:
        print(f"recon: note: {notice}", file=sys.stderr)
    return 0


def _cmd_eval_poses(args) -> int:
    from recon.eval.poses import evaluate_poses, read_colmap_poses, read_gt_poses

    result = evaluate_poses(read_colmap_poses(_model_dir(args.model)), read_gt_poses(args.gt))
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


def _model_dir(path: Path) -> Path:
    model = _read_only(path).model_dir(0) if (path / "workspace.json").exists() else path
    if not model.is_dir():
        raise ReconError(f"{model}: no COLMAP model here")
    return model


def _parse_floats(text: str, what: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ReconError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if not values or min(values) <= 0:
        raise ReconError(f"{what}: expected positive numbers, got {text!r}")
    return values


def _cmd_eval_cloud(args) -> int:
    import numpy as np

    from recon.eval.cloud import error_colors, evaluate_cloud
    from recon.io.ply import PointCloud, read_point_cloud, write_ply

    tolerances = _parse_floats(args.tolerances, "--tolerances")
    path = args.reconstruction
    if (path / "workspace.json").exists():
        path = _read_only(path).fused_path
    rec = read_point_cloud(path)
    gt = read_point_cloud(args.gt, mesh_samples=args.mesh_samples)
    points = rec.points
    transform = None
    if args.align == "icp":
        from recon import registration

        if args.cameras or args.gt_cameras:
            if not (args.cameras and args.gt_cameras):
                raise ReconError("--cameras and --gt-cameras go together")
            from recon.eval.poses import read_colmap_poses, read_gt_poses, umeyama

            est, ref = read_colmap_poses(_model_dir(args.cameras)), read_gt_poses(args.gt_cameras)
            common = sorted(set(est) & set(ref))
            if len(common) < 3:
                raise ReconError(f"only {len(common)} images in common between --cameras and --gt-cameras")
            centre = lambda R, t: -R.T @ t  # noqa: E731
            s, R, t = umeyama(np.array([centre(*est[n]) for n in common]), np.array([centre(*ref[n]) for n in common]))
            coarse = np.eye(4)
            coarse[:3, :3], coarse[:3, 3] = s * R, t
        else:
            coarse = registration.coarse_sim3(points, gt.points)
        transform = registration.icp_sim3(points, gt.points, coarse, voxel=min(tolerances))
        points = registration.apply(transform, points)
    result = evaluate_cloud(points, gt.points, tolerances, voxel_size=args.voxel or min(tolerances),
                            observed_radius=args.observed_radius)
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


def _cmd_eval_stereo(args) -> int:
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


_COMMANDS = {
    "run": lambda args: _cmd_run(args, None),
    "sfm": lambda args: _cmd_run(args, "sfm"),
    "info": lambda args: _cmd_info(args),
    "report": lambda args: _cmd_report(args),
    "view": lambda args: _cmd_view(args),
    "export": lambda args: _cmd_export(args),
    "merge": lambda args: _cmd_merge(args),
    "check-colmap": lambda args: _cmd_check_colmap(args),
    "calibrate": lambda args: _cmd_calibrate(args),
    "stereo": lambda args: _cmd_stereo(args),
    "synth": lambda args: _cmd_synth(args),
    "eval poses": lambda args: _cmd_eval_poses(args),
    "eval cloud": lambda args: _cmd_eval_cloud(args),
    "eval stereo": lambda args: _cmd_eval_stereo(args),
}


def _terminate(signum, frame):
    raise Interrupted(f"stopped by {signal.Signals(signum).name}")


def environment_error(exc: BaseException) -> str | None:
    """A one-line description of a failure of the machine rather than of recon (full disk, file-size limit,
    read-only file system, permissions, memory), or None."""
    import sqlite3

    if isinstance(exc, MemoryError):
        return "out of memory; use a machine with more memory, or smaller dense.max_image_size or fewer --workers"
    if isinstance(exc, sqlite3.OperationalError):
        text = str(exc)
        if "full" in text or "disk I/O" in text:
            return f"cannot write the database ({text}): the disk is full or a file-size limit was reached"
        if "readonly" in text or "read-only" in text:
            return f"cannot write the database ({text}): read-only file system or no permission"
        return None
    if not isinstance(exc, OSError):
        return None
    where = f": {exc.filename}" if exc.filename else ""
    messages = {
        errno.ENOSPC: f"disk full while writing{where}; free some space",
        errno.EDQUOT: f"disk quota exceeded while writing{where}",
        errno.EFBIG: f"file-size limit reached while writing{where} (ulimit -f)",
        errno.EROFS: f"read-only file system{where}",
        errno.EACCES: f"permission denied{where}",
        errno.EPERM: f"operation not permitted{where}",
        errno.ENOMEM: "out of memory",
    }
    if exc.errno in messages:
        return messages[exc.errno]
    if exc.errno is None and exc.args:  # ours: a short write or a file that does not read back
        return str(exc.args[0])
    return None


def _log_traceback() -> bool:
    """Append the current traceback to the workspace's log; False when it cannot be written."""
    import logging

    handlers = [h for h in logging.getLogger("recon").handlers if isinstance(h, logging.FileHandler)]
    if not handlers:
        return False
    try:
        with open(handlers[0].baseFilename, "a", encoding="utf-8") as log:
            log.write(traceback.format_exc())
        return True
    except OSError:
        return False


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)  # exits with 2 on usage errors
    command = f"eval {args.what}" if args.command == "eval" else args.command
    if command in ("run", "sfm", "check-colmap"):
        import pycolmap  # noqa: F401  (its import installs glog's SIGTERM handler, which must not replace ours)
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        return _COMMANDS[command](args)
    except OptionError as exc:
        print(f"recon: error: {exc}", file=sys.stderr)
        return 2
    except ReconError as exc:
        print(f"recon: error: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # the reader of our output went away (recon info | head)
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except (KeyboardInterrupt, Interrupted) as exc:
        what = exc if isinstance(exc, Interrupted) else "interrupted"
        print(f"recon: {what}; the work so far is kept: rerun the same command to resume", file=sys.stderr)
        return 130
    except Exception as exc:  # the machine's failure, or a bug: one line for the user
        stage = getattr(exc, "recon_stage", "")
        where = f"[{stage}] " if stage else ""
        problem = environment_error(exc)
        if problem is not None:
            print(f"recon: error: {where}{problem}; finished stages are kept: rerun the same command to resume",
                  file=sys.stderr)
            return 1
        logged = _log_traceback()
        print(f"recon: error: {where}unexpected {type(exc).__name__}: {exc}"
              + (" (details in the workspace's log.txt)" if logged else ""), file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, previous)
