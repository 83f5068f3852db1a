"""``recon report``: (re)write a workspace's report.html."""

from __future__ import annotations

from pathlib import Path

from recon.cli.common import add_workspace_argument, read_only


def register(sub) -> None:
    rep = sub.add_parser("report", help="(re)write WORKSPACE/report.html",
                         description="A self-contained HTML page of the run: timings, images, keypoints, match "
                                     "graph, sparse model, COLMAP comparison, depth maps, cloud, mesh, evaluation "
                                     "and an interactive 3D view; no network needed to open it.")
    add_workspace_argument(rep)
    rep.add_argument("--gt", type=Path, help="ground-truth cameras to evaluate the poses against")
    rep.set_defaults(func=command)


def command(args) -> int:
    from recon.report import build_report

    ws = read_only(args.workspace)
    print(f"wrote {build_report(ws, args.gt)}")
    return 0
