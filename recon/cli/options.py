"""``recon options``: every ``--set`` key with its type, its value in a preset, what it may be and its help."""

from __future__ import annotations

import json


def register(sub) -> None:
    from recon.config import available_presets

    opt = sub.add_parser("options", help="list the options (--set SECTION.KEY=VALUE) with their meaning",
                         description="Every option of the presets and of --set: its type, its value in the "
                                     "preset, the values it may take and what it does.")
    opt.add_argument("section", nargs="?", help="one section only (ingest, features, pairs, matches, geometry, "
                                                "sfm, dense, fusion, mesh)")
    opt.add_argument("--preset", default="default",
                     help=f"show the values of this preset ({', '.join(available_presets())}, or a .toml file; "
                          "default %(default)s)")
    opt.add_argument("--json", action="store_true", help="print JSON instead of a table")
    opt.set_defaults(func=command)


def command(args) -> int:
    from recon.config import describe_options, load_options

    rows = describe_options(load_options(args.preset), args.section)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    width = max(len(r["key"]) for r in rows)
    for r in rows:
        value = json.dumps(r["value"]) if not isinstance(r["value"], str) else repr(r["value"])
        allowed = f"  [{r['allowed']}]" if r["allowed"] else ""
        print(f"{r['key']:<{width}}  {r['type']:<5} = {value}{allowed}\n{'':<{width}}  {r['help']}")
    return 0
