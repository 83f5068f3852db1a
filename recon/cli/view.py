"""``recon view``: a workspace's model in a window, or rendered to a PNG."""

from __future__ import annotations

from pathlib import Path

from recon.cli.common import add_workspace_argument, read_only


def register(sub) -> None:
    view = sub.add_parser("view", help="look at a workspace's model in a window, or render it to a PNG",
                          description="Open a pyvista window on the sparse model, the fused cloud or the mesh, "
                                      "with the cameras; --screenshot renders offscreen instead.")
    add_workspace_argument(view)
    view.add_argument("--what", choices=("sparse", "dense", "mesh"), default=None,
                      help="default: the mesh if there is one, else the fused cloud, else the sparse model")
    view.add_argument("--screenshot", type=Path, metavar="FILE.png", help="render offscreen into this file")
    view.set_defaults(func=command)


def command(args) -> int:
    from recon.report.view import show

    ws = read_only(args.workspace)
    what = show(ws, args.what, args.screenshot)
    if args.screenshot:
        print(f"rendered the {what} into {args.screenshot}")
    return 0
