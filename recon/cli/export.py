"""``recon export``: a workspace's model, cloud or mesh in another format."""

from __future__ import annotations

from pathlib import Path

from recon.cli.common import add_workspace_argument, read_only
from recon.stages.export import FORMATS


def register(sub) -> None:
    exp = sub.add_parser(
        "export", help="write a workspace's model, cloud or mesh in another format",
        description="colmap: OUT/sparse/0/ (binary, or --text) of sparse/0 and OUT/images/ as the model sees "
                    "them; colmap-dense: COLMAP's undistorted workspace (OUT/images, OUT/sparse with PINHOLE "
                    "cameras, OUT/stereo) for OpenMVS, 3DGS or COLMAP's dense stereo; ply: OUT/fused.ply (or "
                    "OUT/sparse.ply without a dense run); glb, obj: OUT/mesh.glb|obj from mesh/mesh.ply, Y up; "
                    "nerfstudio: OUT/transforms.json with the registered images undistorted into OUT/images/ and "
                    "the sparse points.")
    add_workspace_argument(exp)
    exp.add_argument("--format", required=True, choices=FORMATS, help="what to write (see above)")
    exp.add_argument("-o", "--output", type=Path, required=True, metavar="OUT_DIR",
                     help="folder to write into (made if missing)")
    exp.add_argument("--text", action="store_true", help="colmap: text files instead of binary")
    exp.add_argument("--max-size", type=int, default=0,
                     help="nerfstudio: longest image side in pixels (default: the original size)")
    exp.set_defaults(func=command)


def command(args) -> int:
    from recon.stages.export import export

    read_only(args.workspace)
    files = export(args.workspace, args.format, args.output, text=args.text, max_size=args.max_size)
    print(f"exported {args.format}: {len(files)} files in {args.output}")
    return 0
