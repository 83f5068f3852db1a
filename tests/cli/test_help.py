"""The command line explains itself: every argument of every command has help, and ``recon options``
lists every ``--set`` key."""

from __future__ import annotations

import argparse
import json

import pytest

from recon.cli import build_parser, main
from recon.config import RunOptions, load_options, set_option


def arguments_without_help(parser: argparse.ArgumentParser, path: str = "recon") -> list[str]:
    missing = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                missing += arguments_without_help(sub, f"{path} {name}")
        elif not action.help and not isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
            missing.append(f"{path} {'/'.join(action.option_strings) or action.dest}")
    return missing


def commands_without_function(parser: argparse.ArgumentParser, path: str = "recon") -> list[str]:
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        return [] if "func" in parser._defaults else [path]
    return [m for s in subs for name, sub in s.choices.items() for m in commands_without_function(sub, f"{path} {name}")]


def test_every_argument_of_every_command_has_help_and_every_command_runs_something():
    parser = build_parser()
    assert arguments_without_help(parser) == []
    assert commands_without_function(parser) == []


def test_recon_options_lists_every_key_with_its_meaning(capsys):
    assert main(["options", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    options = RunOptions()
    sections = [name for name in vars(options) if hasattr(getattr(options, name), "__dataclass_fields__")]
    expected = {f"{s}.{k}" for s in sections for k in vars(getattr(options, s))}
    expected |= {name for name in vars(options) if name not in sections}
    assert {r["key"] for r in rows} == expected
    assert all(r["help"] and r["type"] in ("int", "float", "bool", "str") for r in rows)
    # each key and its listed value go back through --set
    fast = load_options("fast")
    assert main(["options", "--preset", "fast", "--json"]) == 0
    for row in json.loads(capsys.readouterr().out):
        set_option(fast, row["key"], row["value"])
    assert fast == load_options("fast")
    by_key = {r["key"]: r for r in rows}
    assert by_key["mesh.method"]["allowed"] == "poisson | tsdf" and by_key["mesh.poisson_depth"]["value"] == 9


def test_recon_options_of_one_section_and_of_an_unknown_one(capsys):
    assert main(["options", "mesh"]) == 0
    out = capsys.readouterr().out
    assert "mesh.poisson_depth" in out and "features." not in out
    assert main(["options", "nosuch"]) == 2
    assert "unknown section 'nosuch'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["options", "--help"])
