"""The run directory: the one place that knows its paths and files, and who may write them.

Layout::

    WORKSPACE/
      workspace.json   where the images are, and each image file's size and content hash
      .lock            held (flock) by the one run writing the workspace; its pid and start time
      database.db      COLMAP schema: cameras, images, keypoints, descriptors, matches, two_view_geometries
      ingest.json      every file found, used or rejected with the reason; duplicates; camera groups and priors
      pairs.txt        the image pairs chosen for matching (one "name1 name2" per line)
      sparse/N/        COLMAP binary models, 0 the largest
      sparse/clusters.json  a cluster-split SfM run's view-graph parts
      check/           the COLMAP comparison
      dense/           images/, stereo/depth_maps/, stereo/confidence/, views.json, fused.ply
      mesh/            mesh.ply, mesh_closed.ply, mesh.glb, mesh.obj
      report.html      the report
      state.json       per stage: fingerprint, status, and the size and hash of every file it wrote
      summary.json     per stage: times, peak memory, counts, options
      log.txt          the structured log of every run

A damaged record (``state.json``, ``summary.json``, ``database.db``) is moved aside as
``NAME.corrupt-TIME`` for the user and the run goes on without it (``notices`` says so).
"""

from __future__ import annotations

import datetime as dt
import fcntl
import hashlib
import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path

from recon import ReconError, __version__
from recon.io import atomic
from recon.io.database import Database
from recon.stages import STAGE_NAMES

_held_locks: dict[str, list] = {}  # real path of a workspace -> [fd, depth]: this process's exclusive locks


class WorkspaceBusy(ReconError):
    """Another process is writing the workspace."""


class Workspace:
    def __init__(self, root: Path):
        self.root = Path(root)
        self.notices: list[str] = []  # damaged records found and what was done, for the log

    # paths -----------------------------------------------------------------------------------
    @property
    def meta_path(self) -> Path:
        return self.root / "workspace.json"

    @property
    def lock_path(self) -> Path:
        return self.root / ".lock"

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

    @property
    def sparse_dir(self) -> Path:
        return self.root / "sparse"

    def model_dir(self, number: int = 0) -> Path:
        """``sparse/N``: SfM model N (0 the largest)."""
        return self.sparse_dir / str(number)

    @property
    def clusters_path(self) -> Path:
        return self.sparse_dir / "clusters.json"

    @property
    def check_dir(self) -> Path:
        return self.root / "check"

    @property
    def dense_dir(self) -> Path:
        return self.root / "dense"

    @property
    def dense_images_dir(self) -> Path:
        return self.dense_dir / "images"

    @property
    def views_path(self) -> Path:
        return self.dense_dir / "views.json"

    def map_kind(self, name: str) -> str:
        """The kind of a view's final depth map: ``geometric`` where PatchMatch's geometric pass wrote
        one, else ``photometric``."""
        geometric = self.dense_dir / "stereo" / "depth_maps" / f"{name}.geometric.bin"
        return "geometric" if geometric.exists() else "photometric"

    def depth_map_path(self, name: str, kind: str | None = None) -> Path:
        """A view's depth map of ``kind`` (photometric or geometric; by default its final one)."""
        return self.dense_dir / "stereo" / "depth_maps" / f"{name}.{kind or self.map_kind(name)}.bin"

    def normal_map_path(self, name: str, kind: str | None = None) -> Path:
        return self.dense_dir / "stereo" / "normal_maps" / f"{name}.{kind or self.map_kind(name)}.bin"

    def confidence_path(self, name: str, kind: str | None = None) -> Path:
        kind = kind or self.map_kind(name)
        return self.dense_dir / "stereo" / "confidence" / (f"{name}.ncc.bin" if kind == "photometric"
                                                           else f"{name}.{kind}.ncc.bin")

    @property
    def fused_path(self) -> Path:
        return self.dense_dir / "fused.ply"

    @property
    def mesh_dir(self) -> Path:
        return self.root / "mesh"

    @property
    def mesh_path(self) -> Path:
        return self.mesh_dir / "mesh.ply"

    @property
    def transform_path(self) -> Path:
        """The transform from the SfM frame to that of the GLB and OBJ files."""
        return self.mesh_dir / "transform.json"

    @property
    def report_path(self) -> Path:
        return self.root / "report.html"

    # one writer ------------------------------------------------------------------------------
    @contextmanager
    def lock(self, command: str = "run"):
        """Hold the workspace's exclusive lock (re-entrant in this process); ``WorkspaceBusy`` at once
        when another process holds it. The lock is the kernel's (flock): a process that dies frees it."""
        if self.root.exists() and not self.root.is_dir():
            raise ReconError(f"{self.root}: exists and is not a folder")
        self.root.mkdir(parents=True, exist_ok=True)
        key = os.path.realpath(self.root)
        if key in _held_locks:
            _held_locks[key][1] += 1
            try:
                yield
            finally:
                _held_locks[key][1] -= 1
            return
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise WorkspaceBusy(f"{self.root} is in use by {holder}; wait for it to finish or choose another "
                                "workspace") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "started": now(), "command": command}).encode(), 0)
        _held_locks[key] = [fd, 1]
        try:
            yield
        finally:
            del _held_locks[key]
            os.ftruncate(fd, 0)
            os.close(fd)

    def writer(self) -> str | None:
        """Who holds the exclusive lock ("pid N (recon run, started …)"), or None: for read-only commands,
        which take no lock and say when a run is writing what they read."""
        if not self.lock_path.exists() or os.path.realpath(self.root) in _held_locks:
            return None
        fd = os.open(self.lock_path, os.O_RDONLY | os.O_CLOEXEC)
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _holder(fd)
        finally:
            os.close(fd)
        return None

    # lifecycle -------------------------------------------------------------------------------
    def create(self, images_dir: Path) -> str | None:
        """Create the workspace for ``images_dir``, or reopen it. A workspace whose image folder moved is
        re-pointed to ``images_dir`` when the files there are the same (names, sizes, content hashes);
        returns a line saying so, else None."""
        images_dir = Path(images_dir).resolve()
        if not images_dir.is_dir():
            raise ReconError(f"{images_dir}: not a folder of images")
        if self.root.exists() and not self.root.is_dir():
            raise ReconError(f"{self.root}: exists and is not a folder")
        self.root.mkdir(parents=True, exist_ok=True)
        meta = self._read_record(self.meta_path, "the image folder is taken from the command line")
        if meta is None or "images_dir" not in meta:
            atomic.write_json(self.meta_path, {"images_dir": str(images_dir), "created": now(),
                                               "recon_version": __version__, "files": {}})
            return None
        if Path(meta["images_dir"]) == images_dir:
            return None
        known = {name: entry[2] for name, entry in meta.get("files", {}).items()}
        current = _hash_files(images_dir, self.root, meta.get("files", {}))
        now_files = {name: entry[2] for name, entry in current.items()}
        if not known or known != now_files:
            differ = sorted(set(known) ^ set(now_files)) or sorted(n for n in known if known[n] != now_files.get(n))
            detail = f" (e.g. {differ[0]})" if differ else ""
            raise ReconError(f"{self.root} is the workspace of {meta['images_dir']}, not {images_dir}, whose files "
                             f"differ{detail}; choose another -o")
        old = meta["images_dir"]
        meta.update(images_dir=str(images_dir), files=current)
        atomic.write_json(self.meta_path, meta)
        return f"image folder moved: {old} -> {images_dir} (same {len(current)} files); nothing is recomputed"

    def exists(self) -> bool:
        return self.meta_path.is_file()

    def require(self) -> None:
        if not self.exists():
            raise ReconError(f"{self.root}: not a recon workspace (no workspace.json)")

    @property
    def images_dir(self) -> Path:
        self.require()
        return Path(atomic.read_json(self.meta_path)["images_dir"])

    def image_files(self) -> dict[str, list]:
        """Image files of the folder: relative name → [size, mtime_ns, content hash]. Hashes are
        computed once per file and kept in workspace.json (again when the size or time changes)."""
        meta = atomic.read_json(self.meta_path)
        files = _hash_files(Path(meta["images_dir"]), self.root, meta.get("files", {}))
        if files != meta.get("files"):
            meta["files"] = files
            atomic.write_json(self.meta_path, meta)
        return files

    def database(self, readonly: bool = False) -> Database:
        return Database(self.database_path, readonly=readonly)

    def check_database(self) -> str | None:
        """``PRAGMA quick_check`` of database.db; a damaged one is moved aside as database.db.corrupt-TIME
        (with its journal) and a line saying so is returned, else None."""
        if not self.database_path.exists():
            return None
        reason = Database.damage(self.database_path)
        if reason is None:
            return None
        kept = self._move_aside(self.database_path)
        for suffix in ("-journal", "-wal", "-shm"):  # SQLite's companions go with it
            companion = self.database_path.with_name(self.database_path.name + suffix)
            if companion.exists():
                companion.rename(kept.with_name(kept.name + suffix))
        return f"{self.database_path.name} is damaged ({reason}): kept as {kept.name}; the stages that write it run again"

    # records ---------------------------------------------------------------------------------
    def _move_aside(self, path: Path) -> Path:
        stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%S")
        target = path.with_name(f"{path.name}.corrupt-{stamp}")
        n = 1
        while target.exists():
            target = path.with_name(f"{path.name}.corrupt-{stamp}-{n}")
            n += 1
        path.rename(target)
        return target

    def _read_record(self, path: Path, consequence: str, repair: bool = True):
        """A JSON record, or None when missing; a damaged one is moved aside with a notice (``repair``,
        for the writer), or only noticed (read-only commands)."""
        try:
            record = atomic.read_json(path)
            if record is None or isinstance(record, dict):
                return record
            reason = f"a JSON {type(record).__name__}, not an object"
        except atomic.DamagedFile as exc:
            reason = exc.reason
        if not repair:
            self.notices.append(f"{path.name} is damaged ({reason}); the next run will repair it")
            return None
        kept = self._move_aside(path)
        self.notices.append(f"{path.name} is damaged ({reason}): kept as {kept.name}; {consequence}")
        return None

    def read_state(self, repair: bool = True) -> dict:
        """Per-stage records; with a damaged state.json, ``{"_untrusted": True}`` (every stage starts over:
        what is on disk cannot be told from what a killed run left half done)."""
        before = len(self.notices)
        state = self._read_record(self.state_path, "every stage runs again", repair)
        if state is None and len(self.notices) > before:
            return {"_untrusted": True} if repair else {}
        return state or {}

    def write_state(self, state: dict) -> None:
        atomic.write_json(self.state_path, state)

    def read_summary(self, repair: bool = True) -> dict:
        return self._read_record(self.summary_path, "a new summary is started", repair) or {"stages": {}}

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


def _holder(fd: int) -> str:
    """The lock holder's record, as text. A holder writes it just after taking the lock: an empty or
    half-written record is read again for up to half a second."""
    import time

    for _ in range(25):
        try:
            info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        except (OSError, ValueError):
            info = {}
        if "pid" in info:
            break
        time.sleep(0.02)
    else:
        return "another process"
    return f"pid {info['pid']} (recon {info.get('command', 'run')}, started {info.get('started', '?')})"


def _hash_files(images_dir: Path, workspace: Path, known: dict) -> dict[str, list]:
    """name → [size, mtime_ns, blake2b] of the image files of ``images_dir``; ``known`` entries whose
    size and time are unchanged keep their hash."""
    from recon.io.images import scan_images

    out = {}
    for path in scan_images(images_dir, exclude=workspace).paths:
        name = path.relative_to(images_dir).as_posix()
        st = path.stat()
        entry = known.get(name)
        if entry and entry[0] == st.st_size and entry[1] == st.st_mtime_ns:
            out[name] = list(entry)
        else:
            try:
                digest = file_hash(path)
            except OSError as exc:  # ingest rejects it with the reason
                digest = f"unreadable: {exc.strerror}"
            out[name] = [st.st_size, st.st_mtime_ns, digest]
    return out


def file_hash(path: Path) -> str:
    """BLAKE2b (128 bits) of a file's content, hex."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def workspace_info(ws: Workspace) -> list[dict]:
    """What is in a workspace, per stage, for ``recon info``."""
    ws.require()
    state, summary = ws.read_state(repair=False), ws.read_summary(repair=False)
    writing = ws.writer() is not None or os.path.realpath(ws.root) in _held_locks  # another process, or this one
    rows = []
    for name in STAGE_NAMES:
        entry = summary.get("stages", {}).get(name, {})
        status = state.get(name, {}).get("status") or entry.get("status") or "not run"
        if status == "running" and not writing:
            status = entry.get("status") if entry.get("status") in ("failed", "interrupted") else "interrupted"
        rows.append(
            {
                "stage": name,
                "status": status,
                "wall_s": entry.get("wall_s"),
                "peak_rss_mb": entry.get("peak_rss_mb"),
                "counts": entry.get("counts", {}),
            }
        )
    return rows

