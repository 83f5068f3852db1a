"""``recon check-colmap``: a workspace's sparse model beside COLMAP's on the same images."""

from __future__ import annotations

import json
from pathlib import Path

from recon.cli.common import add_workspace_argument


def register(sub) -> None:
    chk = sub.add_parser(
        "check-colmap", help="compare a workspace's sparse model with COLMAP's on the same images",
        description="Run pycolmap's incremental mapper and its global mapper (GLOMAP) on the workspace's own "
                    "database (same features and matches) and pycolmap's full CPU pipeline on the same images, "
                    "and compare each with "
                    "sparse/0: registered images, points, track length, reprojection error, per-image rotation "
                    "and centre differences after alignment, relative-pose AUC, time and memory. Writes "
                    "WORKSPACE/check/colmap.json.")
    add_workspace_argument(chk)
    chk.add_argument("--gt", type=Path, help="ground-truth cameras (as for `eval poses --gt`): score all sides")
    chk.add_argument("--only", choices=("same-matches", "global-same-matches", "full"), help="run one COLMAP side only")
    chk.add_argument("--strict", action="store_true",
                     help="exit 3 when a disagreement is flagged (rotation > 1 degree, or a registration difference)")
    chk.add_argument("--json", action="store_true", help="print the JSON record")
    chk.set_defaults(func=command, imports_pycolmap=True)


def command(args) -> int:
    from recon.config import RunOptions, set_option
    from recon.pipeline import setup_logging
    from recon.stages.check import SIDES, check_colmap, format_table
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
