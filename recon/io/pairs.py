"""A pairs file: one ``name1 name2`` per line (tab-separated when names contain spaces), ``#`` comments."""

from __future__ import annotations

from pathlib import Path

from recon import ReconError


def read_pairs_file(path: Path, names: list[str]) -> list[tuple[int, int]]:
    """The listed pairs as sorted index pairs (i < j) into ``names``; a line naming an unknown image fails."""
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
