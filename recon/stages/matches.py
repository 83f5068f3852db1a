"""The matches stage: descriptor matches of every selected pair into the database, in parallel over
pairs (grouped by first image, so that workers reuse cached descriptors), resumable per pair."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.config import MatchOptions
from recon.executor import chunk_size
from recon.features.match import (
    coarse_to_fine_matches,
    match_descriptors,
    unit_descriptors,
)
from recon.io.database import clear_read_cache, pair_id, read_cached
from recon.workspace import Workspace


@dataclass
class MatchTask:
    database: str
    image_id1: int
    image_id2: int
    options: MatchOptions
    sizes: tuple[tuple[int, int], tuple[int, int]]  # (width, height) of both images


def match_pair(task: MatchTask) -> np.ndarray:
    """All-against-all matches (brute force or FLANN), or coarse to fine when both images have more than
    twice ``coarse_features`` and the brute force would be used."""
    opts = task.options
    d1 = read_cached(task.database, "descriptors", task.image_id1, unit_descriptors)
    d2 = read_cached(task.database, "descriptors", task.image_id2, unit_descriptors)
    smaller = min(len(d1), len(d2))
    brute = opts.matcher == "brute" or (opts.matcher == "auto" and smaller <= opts.flann_min_features)
    if brute and opts.coarse_features and smaller > 2 * opts.coarse_features:
        kps1 = read_cached(task.database, "keypoints", task.image_id1)
        kps2 = read_cached(task.database, "keypoints", task.image_id2)
        return coarse_to_fine_matches(kps1, kps2, d1, d2, task.sizes, opts)
    return match_descriptors(d1, d2, opts)


def clear(ws: Workspace) -> None:
    if ws.database_path.exists():
        with ws.database() as db:
            db.clear_matches()


def run(ctx) -> dict:
    ws, opts = ctx.workspace, ctx.options.matches
    clear_read_cache()  # in-process runs: features may have changed since the last run (pools are per run)
    pairs = ws.read_pairs()
    with ws.database() as db:
        images = db.images()
        ids = {im.name: im.image_id for im in images}
        cameras = db.cameras()
        size = {im.image_id: (cameras[im.camera_id].width, cameras[im.camera_id].height) for im in images}
        done = db.matched_pair_ids()
        todo = [
            MatchTask(str(ws.database_path), ids[a], ids[b], opts, (size[ids[a]], size[ids[b]]))
            for a, b in pairs
            if pair_id(ids[a], ids[b]) not in done
        ]
        # group by first image so that workers reuse cached descriptors
        todo.sort(key=lambda t: (t.image_id1, t.image_id2))
        with ctx.progress(len(todo), "matches") as bar:
            chunk = chunk_size(len(todo), ctx.executor.workers)
            for task, matches in ctx.executor.map_unordered(match_pair, todo, chunk):
                db.write_matches(task.image_id1, task.image_id2, matches)
                bar.update()
        stored = db.num_matches()
        counts = np.array([stored.get(pair_id(ids[a], ids[b]), 0) for a, b in pairs])
    return {
        "pairs": len(pairs),
        "matched": len(todo),
        "reused": len(pairs) - len(todo),
        "matches_median": int(np.median(counts)) if len(counts) else 0,
    }
