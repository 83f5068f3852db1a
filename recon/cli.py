"""The ``recon`` command line. Exit codes: 0 done, 1 failure (one-line reason on stderr), 2 usage error."""

from __future__ import annotations

import argparse
import json
import sys
import traceback
from pathlib import Path

from recon import ReconError, __version__


def _add_run_arguments(p: argparse.ArgumentParser) -> None:
    from recon.config import available_presets
    from recon.pipeline import STAGE_NAMES

    p.add_argument("images", type=Path, help="folder of photographs (searched recursively; JPEG, PNG, TIFF)")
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
    return parser


def _options_from_args(args):
    from recon.config import load_options, set_option

    options = load_options(args.preset, args.overrides)
    if args.workers is not None:
        if args.workers < 1:
            raise ReconError("--workers must be at least 1")
        options.workers = args.workers
    if args.single_camera:
        options.ingest.single_camera = True
    if args.camera_model:
        set_option(options, "ingest.camera_model", args.camera_model.upper())
    if args.camera_params:
        set_option(options, "ingest.camera_params", args.camera_params)
    if args.fix_intrinsics:
        options.sfm.fix_intrinsics = True
    if options.ingest.camera_params:
        from recon.camera import parse_params

        parse_params(options.ingest.camera_model, options.ingest.camera_params)
    return options


def _cmd_run(args, until: str | None) -> int:
    from recon.pipeline import Context, run_pipeline, setup_logging
    from recon.workspace import Workspace

    options = _options_from_args(args)
    ws = Workspace(args.output)
    ws.create(args.images)
    log = setup_logging(ws, args.quiet)
    log.debug(f"recon {__version__}: {' '.join(sys.argv)}")
    ctx = Context(ws, options, log, quiet=args.quiet)
    summary = run_pipeline(ctx, until=until or args.until)
    if not args.quiet:
        _print_info(ws)
    log.debug("finished: " + json.dumps({k: v.get("status") for k, v in summary["stages"].items()}))
    return 0


def _print_info(ws) -> None:
    from recon.pipeline import workspace_info

    rows = workspace_info(ws)
    print(f"workspace {ws.root}")
    print(f"{'stage':<10} {'status':<14} {'wall s':>8} {'peak MiB':>9}  counts")
    for r in rows:
        counts = ", ".join(f"{k}={v}" for k, v in r["counts"].items() if isinstance(v, (int, float, str)))
        if r["status"] == "not_available":
            counts = f"not built yet ({r['issue']})"
        wall = f"{r['wall_s']:.1f}" if r["wall_s"] is not None else "-"
        peak = f"{r['peak_rss_mb']:.0f}" if r["peak_rss_mb"] is not None else "-"
        print(f"{r['stage']:<10} {r['status']:<14} {wall:>8} {peak:>9}  {counts}")


def _cmd_info(args) -> int:
    from recon.pipeline import workspace_info
    from recon.workspace import Workspace

    ws = Workspace(args.workspace)
    if args.json:
        print(json.dumps(workspace_info(ws), indent=2))
    else:
        ws.require()
        _print_info(ws)
    return 0


def _cmd_eval_poses(args) -> int:
    from recon.eval.poses import evaluate_poses, read_colmap_poses, read_gt_poses

    model = args.model / "sparse" / "0" if (args.model / "workspace.json").exists() else args.model
    if not model.is_dir():
        raise ReconError(f"{model}: no COLMAP model here")
    result = evaluate_poses(read_colmap_poses(model), read_gt_poses(args.gt))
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


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)  # exits with 2 on usage errors
    try:
        if args.command == "run":
            return _cmd_run(args, None)
        if args.command == "sfm":
            return _cmd_run(args, "sfm")
        if args.command == "info":
            return _cmd_info(args)
        if args.command == "eval" and args.what == "poses":
            return _cmd_eval_poses(args)
    except ReconError as exc:
        print(f"recon: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("recon: interrupted; rerun the same command to resume", file=sys.stderr)
        return 1
    except Exception as exc:  # a bug: one line for the user, the traceback in the log
        import logging

        logging.getLogger("recon").debug(traceback.format_exc())
        print(f"recon: error: unexpected {type(exc).__name__}: {exc} (details in the workspace's log.txt)",
              file=sys.stderr)
        return 1
    parser.error(f"unknown command {args.command}")
    return 2
