"""``recon synth``: a rendered scene with exact ground truth."""

from __future__ import annotations

from pathlib import Path

from recon import OptionError


def register(sub) -> None:
    from recon.synthetic.scenes import DEFAULT_SEED, DEFAULT_VIEWS, SCENES

    syn = sub.add_parser(
        "synth", help="render a synthetic scene with exact ground truth (for tests and benchmarks)",
        description="Render a textured scene from known cameras: OUT/images/*.png, the true cameras "
                    "(OUT/gt/sparse, COLMAP text), z-depth maps (OUT/gt/depth/*.pfm), the mesh and 200 000 "
                    "points on its visible surface (OUT/gt/mesh.ply, points.ply), OUT/scene.json.")
    syn.add_argument("output", type=Path, metavar="OUT", help="folder to write the scene into")
    syn.add_argument("--scene", choices=SCENES, default="object",
                     help="object: boxes, a sphere and a cylinder on textured ground; building: a house seen "
                          "along an arc; texture: a textureless block beside a wall of repeated bricks; "
                          "rings: the object from three rings at 12, 30 and 52 degrees elevation; "
                          "street: façades on both sides of a street, seen walking down it; "
                          "aerial: a drone survey, a serpentine grid of views 40 m over terrain with buildings "
                          "(default %(default)s)")
    syn.add_argument("--views", type=int, metavar="N",
                     help="views spread along the scene's path (default: " + ", ".join(
                         f"{k} {v}" for k, v in DEFAULT_VIEWS.items()) + "; neighbours ≤ 15° apart at those)")
    syn.add_argument("--size", default="640x480", metavar="WxH", help="image size in pixels (default %(default)s)")
    syn.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the surface texture (default "
                     "%(default)s)")
    syn.set_defaults(func=command)


def command(args) -> int:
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
