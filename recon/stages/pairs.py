"""The pairs stage: which images are matched (``recon.features.pairs``, or a user's pairs file), written
to ``pairs.txt``."""

from __future__ import annotations

import hashlib
from pathlib import Path

from recon.features.pairs import select_pairs
from recon.io.pairs import read_pairs_file
from recon.workspace import Workspace


def pairs_file_digest(ctx) -> str | None:
    opts = ctx.options.pairs
    if opts.method != "pairs-file" or not opts.pairs_file or not Path(opts.pairs_file).is_file():
        return None
    return hashlib.sha256(Path(opts.pairs_file).read_bytes()).hexdigest()


def clear(ws: Workspace) -> None:
    ws.remove(ws.pairs_path)


def run(ctx) -> dict:
    ws = ctx.workspace
    with ws.database() as db:
        images = db.images()
        names = [im.name for im in images]
        if ctx.options.pairs.method == "pairs-file":  # a user's list (checked to exist by recon.config.validate)
            method, pairs = "pairs-file", read_pairs_file(Path(ctx.options.pairs.pairs_file), names)
        else:
            method, pairs = select_pairs(len(names), lambda: [db.read_descriptors(im.image_id) for im in images],
                                         ctx.options.pairs)
    ws.write_pairs([(names[i], names[j]) for i, j in pairs])
    return {"method": method, "images": len(names), "pairs": len(pairs)}
