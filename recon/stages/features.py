"""The features stage: SIFT keypoints and descriptors of every ingested image into the database, in
parallel over images, resumable per image (``recon.features.extract``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon import ReconError
from recon.config import FeatureOptions
from recon.features.extract import sift_features
from recon.io.images import ImageError, read_image, to_gray
from recon.workspace import Workspace


@dataclass
class ExtractTask:
    image_id: int
    path: str
    options: FeatureOptions
    max_pixels: int


def extract_file(task: ExtractTask) -> tuple[np.ndarray, np.ndarray]:
    try:
        rgb, _ = read_image(Path(task.path), task.max_pixels)
    except ImageError as exc:
        raise ReconError(f"{task.path}: {exc}") from None
    return sift_features(to_gray(rgb), task.options)


def clear(ws: Workspace) -> None:
    if ws.database_path.exists():
        with ws.database() as db:
            db.clear_features()


def run(ctx) -> dict:
    ws, opts = ctx.workspace, ctx.options.features
    root = ws.images_dir
    with ws.database() as db:
        images = db.images()
        done = db.image_ids_with_features()
        todo = [
            ExtractTask(im.image_id, str(root / im.name), opts, ctx.options.ingest.max_image_pixels)
            for im in images
            if im.image_id not in done
        ]
        with ctx.progress(len(todo), "features") as bar:
            for task, (kps, desc) in ctx.executor.map_unordered(extract_file, todo):
                db.write_features(task.image_id, kps, desc)
                bar.update()
        counts = np.array(list(db.num_keypoints().values()))
    return {
        "images": len(images),
        "extracted": len(todo),
        "reused": len(images) - len(todo),
        "keypoints_median": int(np.median(counts)) if len(counts) else 0,
        "keypoints_min": int(counts.min()) if len(counts) else 0,
    }
