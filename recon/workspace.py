"""The run directory: the one place that knows its paths and files.

Layout::

    WORKSPACE/
      workspace.json   where the images are, recon version
      database.db      COLMAP schema: cameras, images, keypoints, descriptors, matches, two_view_geometries
      ingest.json      every file found, used or rejected with the reason; camera groups and focal priors
      pairs.txt        the image pairs chosen for matching (one "name1 name2" per line)
      sparse/N/        COLMAP binary models, 0 the largest
      dense/ mesh/     dense depth maps, fused cloud, meshes
      state.json       per stage: fingerprint of inputs and options, status
      summary.json     per stage: times, peak memory, counts, options
      log.txt          the structured log of every run
"""

from __future__ import annotations

import datetime as dt
import shutil
from pathlib import Path

from recon import ReconError, __version__
from recon.io import atomic
from recon.io.database import Database


class Workspace:
    def __init__(self, root: Path):
        self.root = Path(root)

    # paths -----------------------------------------------------------------------------------
    @property
    def meta_path(self) -> Path:
        return self.root / "workspace.json"

    @property
    def database_path(self) -> Path:
        return self.root / "database.db"

    @property
    def ingest_path(self) -> Path:
        return self.root / "ingest.json"

    @property
    def pairs_path(self) -> Path:
        return self.root / "pairs.txt"

    @property
    def state_path(self) -> Path:
        return self.root / "state.json"

    @property
    def summary_path(self) -> Path:
        return self.root / "summary.json"

    @property
    def log_path(self) -> Path:
        return self.root / "log.txt"

    # lifecycle -------------------------------------------------------------------------------
    def create(self, images_dir: Path) -> None:
        """Create the workspace for ``images_dir``, or reopen it when it was made for the same folder."""
        images_dir = Path(images_dir).resolve()
        if not images_dir.is_dir():
            raise ReconError(f"{images_dir}: not a folder of images")
        if self.root.exists() and not self.root.is_dir():
            raise ReconError(f"{self.root}: exists and is not a folder")
        meta = atomic.read_json(self.meta_path)
        if meta is not None and Path(meta["images_dir"]) != images_dir:
            raise ReconError(
                f"{self.root} is the workspace of {meta['images_dir']}, not {images_dir}; choose another -o"
            )
        self.root.mkdir(parents=True, exist_ok=True)
        if meta is None:
            atomic.write_json(
                self.meta_path,
                {"images_dir": str(images_dir), "created": now(), "recon_version": __version__},
            )

    def exists(self) -> bool:
        return self.meta_path.is_file()

    def require(self) -> None:
        if not self.exists():
            raise ReconError(f"{self.root}: not a recon workspace (no workspace.json)")

    @property
    def images_dir(self) -> Path:
        self.require()
        return Path(atomic.read_json(self.meta_path)["images_dir"])

    def database(self, readonly: bool = False) -> Database:
        return Database(self.database_path, readonly=readonly)

    # records ---------------------------------------------------------------------------------
    def read_state(self) -> dict:
        return atomic.read_json(self.state_path, {})

    def write_state(self, state: dict) -> None:
        atomic.write_json(self.state_path, state)

    def read_summary(self) -> dict:
        return atomic.read_json(self.summary_path, {"stages": {}})

    def write_summary(self, summary: dict) -> None:
        atomic.write_json(self.summary_path, summary)

    def read_ingest(self) -> dict:
        data = atomic.read_json(self.ingest_path)
        if data is None:
            raise ReconError(f"{self.ingest_path}: missing; run the ingest stage first")
        return data

    def write_ingest(self, record: dict) -> None:
        atomic.write_json(self.ingest_path, record)

    def read_pairs(self) -> list[tuple[str, str]]:
        if not self.pairs_path.exists():
            raise ReconError(f"{self.pairs_path}: missing; run the pairs stage first")
        lines = self.pairs_path.read_text(encoding="utf-8").splitlines()
        return [tuple(line.split("\t")) for line in lines if line.strip()]

    def write_pairs(self, pairs: list[tuple[str, str]]) -> None:
        """Pairs as tab-separated names (names may contain spaces)."""
        atomic.write_text(self.pairs_path, "".join(f"{a}\t{b}\n" for a, b in pairs))

    def remove(self, *paths: Path) -> None:
        for path in paths:
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()


def now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
