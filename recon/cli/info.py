"""``recon info``: what a workspace holds, per stage."""

from __future__ import annotations

import json
import sys

from recon.cli.common import add_workspace_argument, read_only


def register(sub) -> None:
    info = sub.add_parser("info", help="what a workspace holds, per stage", description=
                          "Show each stage's status, wall time, peak memory and counts.")
    add_workspace_argument(info)
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")
    info.set_defaults(func=command)


def print_info(ws) -> None:
    from recon.stages import format_counts
    from recon.workspace import workspace_info

    rows = workspace_info(ws)
    print(f"workspace {ws.root}")
    print(f"{'stage':<10} {'status':<14} {'wall s':>8} {'peak MiB':>9}  counts")
    for r in rows:
        counts = format_counts(r["counts"])
        wall = f"{r['wall_s']:.1f}" if r["wall_s"] is not None else "-"
        peak = f"{r['peak_rss_mb']:.0f}" if r["peak_rss_mb"] is not None else "-"
        print(f"{r['stage']:<10} {r['status']:<14} {wall:>8} {peak:>9}  {counts}")


def command(args) -> int:
    from recon.workspace import workspace_info

    ws = read_only(args.workspace)
    if args.json:
        print(json.dumps(workspace_info(ws), indent=2))
    else:
        print_info(ws)
    for notice in ws.notices:
        print(f"recon: note: {notice}", file=sys.stderr)
    return 0
