"""Locating the shared datasets (ground-truth readers live in ``recon.io.groundtruth``)."""

from __future__ import annotations

import os
from pathlib import Path


def shared_datasets_dir() -> Path | None:
    """``$RECON_DATA``, else ``shared/datasets`` beside the checkout of this package or one of its parent
    folders; None if absent."""
    env = os.environ.get("RECON_DATA")
    if env:
        return Path(env) if Path(env).is_dir() else None
    here = Path(__file__).resolve().parent.parent
    for base in (here, *here.parents):
        candidate = base.parent / "shared" / "datasets"
        if candidate.is_dir():
            return candidate
    return None
