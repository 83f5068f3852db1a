"""``recon merge``: several point clouds registered to each other and merged."""

from __future__ import annotations

from pathlib import Path

from recon import ReconError


def register(sub) -> None:
    merge = sub.add_parser(
        "merge", help="register several point clouds to each other and merge them",
        description="Pairwise global registration (FPFH + RANSAC) and ICP, then a multi-way pose graph "
                    "(Open3D), for clouds of several sub-models, runs or stereo pairs; writes the merged cloud "
                    "(in the first cloud's frame) and the transforms (OUT.json).")
    merge.add_argument("clouds", type=Path, nargs="+", help="PLY clouds (two or more)")
    merge.add_argument("-o", "--output", type=Path, required=True, metavar="MERGED.ply",
                       help="the merged cloud; the transforms go beside it as MERGED.json")
    merge.add_argument("--voxel", type=float, help="registration voxel (default: 1/50 of the first cloud's spread)")
    merge.add_argument("--with-scale", action="store_true", help="estimate a scale per cloud (separate SfM models)")
    merge.set_defaults(func=command)


def command(args) -> int:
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
