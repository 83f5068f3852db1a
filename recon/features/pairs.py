"""Pair selection: which images are matched.

``exhaustive`` (all pairs), ``sequential`` (each image with the next ``sequential_overlap`` in name
order, plus retrieval neighbours for loop closure), ``retrieval`` (top-k by VLAD similarity of the
SIFT descriptors), ``pairs-file`` (a user's list, one ``name1 name2`` per line, tab-separated when
names contain spaces) and ``auto`` (exhaustive up to ``exhaustive_limit`` images, else retrieval).
"""

from __future__ import annotations

import hashlib
from itertools import combinations
from pathlib import Path

import cv2
import numpy as np

from recon import ReconError
from recon.config import PairOptions
from recon.workspace import Workspace


def exhaustive_pairs(n: int) -> list[tuple[int, int]]:
    return list(combinations(range(n), 2))


def sequential_pairs(n: int, overlap: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(n) for j in range(i + 1, min(n, i + 1 + overlap))]


def train_vocabulary(descriptor_sets: list[np.ndarray], size: int, seed: int = 0) -> np.ndarray:
    """k-means centres (size, 128) of a sample of the descriptors (float, unit norm)."""
    rng = np.random.default_rng(seed)
    per_image = max(50, 100_000 // max(1, len(descriptor_sets)))
    sample = []
    for d in descriptor_sets:
        if len(d):
            sample.append(d[rng.choice(len(d), min(len(d), per_image), replace=False)])
    data = np.concatenate(sample).astype(np.float32) / 512.0
    k = min(size, len(data))
    cv2.setRNGSeed(seed)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 1e-4)
    _, _, centres = cv2.kmeans(data, k, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    return centres


def vlad(descriptors: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """VLAD with intra-normalisation and signed square root, L2-normalised."""
    k = len(centres)
    out = np.zeros((k, centres.shape[1]), np.float32)
    if len(descriptors):
        d = descriptors.astype(np.float32) / 512.0
        dist = (d**2).sum(1)[:, None] - 2 * d @ centres.T + (centres**2).sum(1)[None]
        assign = dist.argmin(1)
        np.add.at(out, assign, d - centres[assign])
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
    out = np.sign(out) * np.sqrt(np.abs(out))
    v = out.ravel()
    return v / max(np.linalg.norm(v), 1e-12)


def retrieval_pairs(descriptor_sets: list[np.ndarray], k: int, vocab_size: int) -> list[tuple[int, int]]:
    """Each image with its ``k`` most similar images by VLAD; symmetric, each pair once."""
    n = len(descriptor_sets)
    centres = train_vocabulary(descriptor_sets, vocab_size)
    g = np.stack([vlad(d, centres) for d in descriptor_sets])
    sim = g @ g.T
    np.fill_diagonal(sim, -np.inf)
    pairs = set()
    for i in range(n):
        for j in np.argsort(-sim[i], kind="stable")[: min(k, n - 1)]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def read_pairs_file(path: Path, names: list[str]) -> list[tuple[int, int]]:
    index = {name: i for i, name in enumerate(names)}
    if not path.is_file():
        raise ReconError(f"pairs file {path}: not found")
    pairs = set()
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split("\t") if "\t" in line else line.split()
        if len(parts) != 2:
            raise ReconError(f"pairs file {path}, line {number}: expected two image names, got {line!r}")
        missing = [p for p in parts if p not in index]
        if missing:
            raise ReconError(f"pairs file {path}, line {number}: unknown image {missing[0]!r}")
        i, j = index[parts[0]], index[parts[1]]
        if i != j:
            pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


def select_pairs(names: list[str], descriptors, opts: PairOptions) -> tuple[str, list[tuple[int, int]]]:
    """The method used and the pairs (indices into ``names``); ``descriptors()`` loads descriptor sets."""
    n = len(names)
    method = opts.method
    if method == "auto":
        method = "exhaustive" if n <= opts.exhaustive_limit else "retrieval"
    if method == "exhaustive":
        return method, exhaustive_pairs(n)
    if method == "sequential":
        pairs = set(sequential_pairs(n, opts.sequential_overlap))
        if opts.loop_closure and n > opts.sequential_overlap + 1:
            pairs |= set(retrieval_pairs(descriptors(), opts.retrieval_k, opts.vocab_size))
        return method, sorted(pairs)
    if method == "retrieval":
        return method, retrieval_pairs(descriptors(), opts.retrieval_k, opts.vocab_size)
    return method, read_pairs_file(Path(opts.pairs_file), names)  # pairs-file (recon.config.validate)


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
        method, pairs = select_pairs(names, lambda: [db.read_descriptors(im.image_id) for im in images],
                                     ctx.options.pairs)
    ws.write_pairs([(names[i], names[j]) for i, j in pairs])
    return {"method": method, "images": len(names), "pairs": len(pairs)}
