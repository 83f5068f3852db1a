"""What several commands share: reading a workspace without its lock, finding its model."""

from __future__ import annotations

import sys
from pathlib import Path

from recon import ReconError


def add_workspace_argument(parser) -> None:
    parser.add_argument("workspace", type=Path, help="a run directory made by `recon run`")


def read_only(path: Path):
    """The workspace at ``path`` for a command that reads it: no lock, but a note on stderr when a run is
    writing it (what is read may change under the command)."""
    from recon.workspace import Workspace

    ws = Workspace(path)
    ws.require()
    writer = ws.writer()
    if writer:
        print(f"recon: note: {path} is being written by {writer}; reading it as it is now, without a lock",
              file=sys.stderr)
    return ws


def model_dir(path: Path) -> Path:
    model = read_only(path).model_dir(0) if (path / "workspace.json").exists() else path
    if not model.is_dir():
        raise ReconError(f"{model}: no COLMAP model here")
    return model
