"""``recon run`` and ``recon sfm``: the pipeline on a folder of images, into a workspace."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from recon import OptionError, ReconError, __version__
from recon.cli.info import print_info


def register(sub) -> None:
    run = sub.add_parser("run", help="run the pipeline on a folder of images",
                         description="Run the pipeline stages in order (ingest → features → pairs → matches → "
                                     "geometry → sfm → check → dense → fusion → mesh → export → texture → "
                                     "report; check only with check_colmap, texture with texture.enabled).")
    add_run_arguments(run)
    run.set_defaults(func=command, imports_pycolmap=True)

    sfm = sub.add_parser("sfm", help="run the pipeline up to the sparse model (= run --until check)",
                         description="Same as `recon run --until check`: the stages up to the sparse model, "
                                     "and its comparison with COLMAP when check_colmap is set.")
    add_run_arguments(sfm)
    sfm.set_defaults(func=command, until="check", imports_pycolmap=True)


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    from recon.config import available_presets
    from recon.stages import STAGE_NAMES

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


def options_from_args(args):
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


def images_folder(args) -> Path:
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


def command(args) -> int:
    from recon.pipeline import Context, run_pipeline, setup_logging
    from recon.workspace import Workspace

    options = options_from_args(args)  # before the workspace is created or touched
    images = images_folder(args)
    ws = Workspace(args.output)
    with ws.lock("run"):
        moved = ws.create(images)
        log = setup_logging(ws, args.quiet)
        log.debug(f"recon {__version__}: {' '.join(sys.argv)}")
        if moved:
            log.info(moved)
        ctx = Context(ws, options, log, quiet=args.quiet)
        summary = run_pipeline(ctx, until=args.until)
        if not args.quiet:
            print_info(ws)
        log.debug("finished: " + json.dumps({k: v.get("status") for k, v in summary["stages"].items()}))
    return 0
