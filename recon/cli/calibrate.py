"""``recon calibrate``: chessboard calibration of a camera or a stereo rig."""

from __future__ import annotations

from pathlib import Path

from recon import ReconError


def register(sub) -> None:
    cal = sub.add_parser(
        "calibrate", help="chessboard calibration of a camera or a stereo rig",
        description="Detect chessboard corners (sub-pixel), calibrate (OpenCV), drop views whose RMS "
                    "reprojection error exceeds --max-view-rms, and write calibration.json, calibration.yml, "
                    "corners.png and (stereo) rectified.png into OUT.")
    cal.add_argument("images", type=Path, help="folder of chessboard images")
    cal.add_argument("-o", "--output", type=Path, required=True, metavar="OUT",
                     help="folder for calibration.json/.yml and the pictures")
    cal.add_argument("--pattern", default="chessboard:9x6", help="chessboard:COLSxROWS inner corners "
                     "(default %(default)s)")
    cal.add_argument("--square", type=float, default=1.0, help="square size in the output units (e.g. 0.025 m)")
    cal.add_argument("--stereo", nargs=2, metavar=("LEFT_GLOB", "RIGHT_GLOB"),
                     help="calibrate a rig: globs inside IMAGES for the left and right views, paired in sorted order")
    cal.add_argument("--max-view-rms", type=float, default=1.0, help="drop views above this RMS (px)")
    cal.set_defaults(func=command)


def command(args) -> int:
    import cv2

    from recon.io.images import write_png
    from recon.stereo.calibrate import (
        CalibrationOptions,
        calibrate,
        corners_picture,
        write_calibration,
    )
    from recon.stereo.rectify import lines_picture, rectification, rectify_pair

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
