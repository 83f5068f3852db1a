"""``recon stereo``: disparity, depth and a point cloud from a stereo pair or a sequence of pairs."""

from __future__ import annotations

from pathlib import Path

from recon import ReconError


def register(sub) -> None:
    st = sub.add_parser(
        "stereo", help="disparity, depth and a point cloud from a stereo pair",
        description="Rectify (with --calib), compute the disparity (census-sgm, sgbm or sgbm-wls) with a "
                    "left-right check and filling, then depth Z = f*B/(d + doffs), its uncertainty, and a "
                    "coloured cloud through Q. Already rectified pairs need no calibration.")
    st.add_argument("left", type=Path, nargs="?", help="left image")
    st.add_argument("right", type=Path, nargs="?", help="right image")
    st.add_argument("-o", "--output", type=Path, required=True, metavar="OUT",
                    help="folder for disparity.pfm, depth, the coloured cloud and the pictures")
    st.add_argument("--sequence", nargs=2, type=Path, metavar=("LEFT_DIR", "RIGHT_DIR"),
                    help="a sequence of pairs: one result per frame and a cloud merged by ICP")
    st.add_argument("--calib", type=Path, help="calibration.json from `recon calibrate --stereo`")
    st.add_argument("--method", choices=("census-sgm", "sgbm", "sgbm-wls"), default="census-sgm",
                    help="census-sgm: our census cost with SGM; sgbm: OpenCV's SGBM; sgbm-wls: SGBM with a "
                         "WLS filter (default %(default)s)")
    st.add_argument("--num-disparities", type=int, default=64,
                    help="disparity search range in px, from --min-disparity (default %(default)s)")
    st.add_argument("--min-disparity", type=int, default=0, help="smallest disparity searched, px (default 0)")
    st.add_argument("--block-size", type=int, default=5, help="SGBM window (odd)")
    st.add_argument("--no-fill", action="store_true", help="leave pixels failing the left-right check unknown")
    st.add_argument("--focal", type=float, help="rectified input without --calib: focal length (px)")
    st.add_argument("--baseline", type=float, help="rectified input without --calib: baseline (output units)")
    st.add_argument("--doffs", type=float, default=0.0, help="x difference of the principal points (px)")
    st.add_argument("--cx", type=float, help="rectified input: principal point x (px, OpenCV; default centre)")
    st.add_argument("--cy", type=float, help="rectified input: principal point y (px, OpenCV; default centre)")
    st.add_argument("--voxel", type=float, help="sequence: voxel size of the merged cloud")
    st.set_defaults(func=command)


def command(args) -> int:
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
