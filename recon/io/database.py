"""The workspace database, in COLMAP's ``database.db`` schema (readable by COLMAP and ``pycolmap.Database``).

Conventions (COLMAP's): keypoints are float32 rows ``x, y, a11, a12, a21, a22`` in full-size image pixels
with pixel centres at integer + 0.5; descriptors are uint8 rows of 128; a pair is stored once under
``pair_id = 2147483647 * min_id + max_id`` with the match columns in (min_id, max_id) order; matrices are
row-major float64; ``qvec`` (w, x, y, z) and ``tvec`` give ``cam2_from_cam1``.

Every write runs in its own transaction, so a process killed at any point leaves a consistent database.
"""

from __future__ import annotations

import os
import sqlite3
import tempfile
from collections import OrderedDict
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path

import numpy as np

MAX_IMAGE_ID = 2147483647
CAMERA_SENSOR = 0  # COLMAP's SensorType::CAMERA


def pair_id(image_id1: int, image_id2: int) -> int:
    a, b = (image_id1, image_id2) if image_id1 < image_id2 else (image_id2, image_id1)
    return MAX_IMAGE_ID * a + b


def pair_ids(pid: int) -> tuple[int, int]:
    return pid // MAX_IMAGE_ID, pid % MAX_IMAGE_ID


@dataclass
class DbCamera:
    camera_id: int
    model_id: int
    width: int
    height: int
    params: np.ndarray
    prior_focal_length: bool


@dataclass
class DbImage:
    image_id: int
    name: str
    camera_id: int


class TwoViewConfig(IntEnum):
    """The configuration of a verified pair, with COLMAP's ``TwoViewGeometry::ConfigurationType`` values."""

    UNDEFINED = 0
    DEGENERATE = 1
    CALIBRATED = 2
    UNCALIBRATED = 3
    PLANAR = 4
    PANORAMIC = 5
    PLANAR_OR_PANORAMIC = 6


@dataclass
class TwoViewGeometry:
    """Verified geometry of one pair; ``inliers`` index the keypoints of (image_id1, image_id2)."""

    config: TwoViewConfig
    inliers: np.ndarray
    F: np.ndarray | None = None
    E: np.ndarray | None = None
    H: np.ndarray | None = None
    qvec: np.ndarray | None = None  # cam2_from_cam1 rotation, (w, x, y, z)
    tvec: np.ndarray | None = None


def _blob(array: np.ndarray | None, dtype) -> bytes | None:
    if array is None:
        return None
    return np.ascontiguousarray(array, dtype=dtype).tobytes()


def _create_schema(path: Path) -> None:
    """Create an empty database with the schema of the installed COLMAP (through pycolmap), atomically."""
    import pycolmap

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".database.", suffix=".db")
    os.close(fd)
    os.unlink(tmp)
    try:
        pycolmap.Database.open(tmp).close()
    except RuntimeError as exc:  # pycolmap says only that SQLite failed: a full disk, a limit, permissions
        for leftover in (tmp, tmp + "-wal", tmp + "-shm"):
            if os.path.exists(leftover):
                os.unlink(leftover)
        raise OSError(f"{path}: cannot create the database ({exc}); is the disk full or not writable?") from None
    os.replace(tmp, path)


class Database:
    """Reader and writer of the COLMAP database of one workspace."""

    def __init__(self, path: Path, readonly: bool = False):
        self.path = Path(path)
        if not self.path.exists():
            if readonly:
                raise FileNotFoundError(f"{self.path}: no database")
            _create_schema(self.path)
        uri = f"file:{self.path}?mode=ro" if readonly else f"file:{self.path}"
        self.conn = sqlite3.connect(uri, uri=True, timeout=120, isolation_level=None)
        self.conn.execute("PRAGMA foreign_keys = ON")

    def close(self) -> None:
        self.conn.close()

    @staticmethod
    def damage(path: Path) -> str | None:
        """Why the database file at ``path`` is damaged (SQLite's ``PRAGMA quick_check``), or None. Errors
        of the machine (I/O, full disk, file-size limit, locks) are raised, not taken for damage."""
        try:
            conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=30)
            try:
                rows = [r[0] for r in conn.execute("PRAGMA quick_check")]
                tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            finally:
                conn.close()
        except sqlite3.DatabaseError as exc:
            if getattr(exc, "sqlite_errorname", "") in ("SQLITE_CORRUPT", "SQLITE_NOTADB"):
                return str(exc)
            raise
        if rows != ["ok"]:
            return "; ".join(rows[:3])
        missing = sorted({"cameras", "images", "keypoints", "descriptors", "matches", "two_view_geometries"} - tables)
        return f"tables missing: {', '.join(missing)}" if missing else None

    def table_counts(self, tables: tuple[str, ...]) -> dict[str, list[int]]:
        """Per table: [rows, sum of the ``rows`` column (keypoints, matches, ...) or 0]."""
        out = {}
        for table in tables:
            columns = {r[1] for r in self.conn.execute(f"PRAGMA table_info({table})")}
            total = "COALESCE(SUM(rows), 0)" if "rows" in columns else "0"
            out[table] = list(self.conn.execute(f"SELECT COUNT(*), {total} FROM {table}").fetchone())
        return out

    def table_digest(self, tables: tuple[str, ...]) -> str:
        """A hash of the contents of ``tables`` (rows in key order)."""
        import hashlib

        h = hashlib.blake2b(digest_size=16)
        for table in tables:
            h.update(table.encode())
            for row in self.conn.execute(f"SELECT * FROM {table} ORDER BY 1"):
                for value in row:
                    h.update(value if isinstance(value, bytes) else repr(value).encode())
                    h.update(b"\x1f")
        return h.hexdigest()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @contextmanager
    def transaction(self):
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            yield self.conn
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise
        self.conn.execute("COMMIT")

    # cameras, rigs, images, frames -------------------------------------------------------------
    def add_camera(self, model_id: int, width: int, height: int, params, prior_focal_length: bool) -> int:
        """A camera and the trivial rig COLMAP 3.12+ expects for it; returns the camera id."""
        with self.transaction() as c:
            cur = c.execute(
                "INSERT INTO cameras (model, width, height, params, prior_focal_length) VALUES (?, ?, ?, ?, ?)",
                (model_id, width, height, _blob(params, np.float64), int(prior_focal_length)),
            )
            camera_id = cur.lastrowid
            c.execute(
                "INSERT INTO rigs (ref_sensor_id, ref_sensor_type) VALUES (?, ?)", (camera_id, CAMERA_SENSOR)
            )
        return camera_id

    def update_camera(self, camera_id: int, params, prior_focal_length: bool) -> None:
        with self.transaction() as c:
            c.execute(
                "UPDATE cameras SET params = ?, prior_focal_length = ? WHERE camera_id = ?",
                (_blob(params, np.float64), int(prior_focal_length), camera_id),
            )

    def add_image(self, name: str, camera_id: int) -> int:
        """An image and its single-sensor frame; returns the image id."""
        with self.transaction() as c:
            cur = c.execute("INSERT INTO images (name, camera_id) VALUES (?, ?)", (name, camera_id))
            image_id = cur.lastrowid
            (rig_id,) = c.execute(
                "SELECT rig_id FROM rigs WHERE ref_sensor_id = ? AND ref_sensor_type = ?", (camera_id, CAMERA_SENSOR)
            ).fetchone()
            frame = c.execute("INSERT INTO frames (rig_id) VALUES (?)", (rig_id,)).lastrowid
            c.execute(
                "INSERT INTO frame_data (frame_id, data_id, sensor_id, sensor_type) VALUES (?, ?, ?, ?)",
                (frame, image_id, camera_id, CAMERA_SENSOR),
            )
        return image_id

    def cameras(self) -> dict[int, DbCamera]:
        rows = self.conn.execute("SELECT camera_id, model, width, height, params, prior_focal_length FROM cameras")
        return {
            r[0]: DbCamera(r[0], r[1], r[2], r[3], np.frombuffer(r[4], np.float64).copy(), bool(r[5])) for r in rows
        }

    def images(self) -> list[DbImage]:
        rows = self.conn.execute("SELECT image_id, name, camera_id FROM images ORDER BY name")
        return [DbImage(*r) for r in rows]

    def clear_all(self) -> None:
        with self.transaction() as c:
            for table in (
                "two_view_geometries", "matches", "descriptors", "keypoints", "frame_data", "frames",
                "images", "rig_sensors", "rigs", "cameras", "pose_priors",
            ):
                c.execute(f"DELETE FROM {table}")
            c.execute("DELETE FROM sqlite_sequence")

    # features ------------------------------------------------------------------------------------
    def write_features(self, image_id: int, keypoints: np.ndarray, descriptors: np.ndarray) -> None:
        """Keypoints (N, 6) float32 and descriptors (N, 128) uint8 of one image, in one transaction."""
        keypoints = np.asarray(keypoints, np.float32).reshape(-1, 6)
        descriptors = np.asarray(descriptors, np.uint8).reshape(-1, 128)
        with self.transaction() as c:
            c.execute(
                "INSERT OR REPLACE INTO keypoints (image_id, rows, cols, data) VALUES (?, ?, ?, ?)",
                (image_id, len(keypoints), 6, keypoints.tobytes()),
            )
            c.execute(
                "INSERT OR REPLACE INTO descriptors (image_id, type, rows, cols, data) VALUES (?, 0, ?, ?, ?)",
                (image_id, len(descriptors), 128, descriptors.tobytes()),
            )

    def image_ids_with_features(self) -> set[int]:
        rows = self.conn.execute(
            "SELECT k.image_id FROM keypoints k JOIN descriptors d ON k.image_id = d.image_id"
        )
        return {r[0] for r in rows}

    def read_keypoints(self, image_id: int) -> np.ndarray:
        row = self.conn.execute("SELECT rows, cols, data FROM keypoints WHERE image_id = ?", (image_id,)).fetchone()
        if row is None:
            return np.zeros((0, 6), np.float32)
        return np.frombuffer(row[2], np.float32).reshape(row[0], row[1]).copy()

    def read_descriptors(self, image_id: int) -> np.ndarray:
        row = self.conn.execute("SELECT rows, cols, data FROM descriptors WHERE image_id = ?", (image_id,)).fetchone()
        if row is None:
            return np.zeros((0, 128), np.uint8)
        return np.frombuffer(row[2], np.uint8).reshape(row[0], row[1]).copy()

    def num_keypoints(self) -> dict[int, int]:
        return dict(self.conn.execute("SELECT image_id, rows FROM keypoints"))

    def clear_features(self) -> None:
        with self.transaction() as c:
            c.execute("DELETE FROM keypoints")
            c.execute("DELETE FROM descriptors")

    # matches -------------------------------------------------------------------------------------
    def write_matches(self, image_id1: int, image_id2: int, matches: np.ndarray) -> None:
        matches = np.asarray(matches, np.uint32).reshape(-1, 2)
        if image_id1 > image_id2:
            matches = matches[:, ::-1]
        with self.transaction() as c:
            c.execute(
                "INSERT OR REPLACE INTO matches (pair_id, rows, cols, data) VALUES (?, ?, 2, ?)",
                (pair_id(image_id1, image_id2), len(matches), np.ascontiguousarray(matches).tobytes()),
            )

    def read_matches(self, image_id1: int, image_id2: int) -> np.ndarray:
        row = self.conn.execute(
            "SELECT rows, data FROM matches WHERE pair_id = ?", (pair_id(image_id1, image_id2),)
        ).fetchone()
        if row is None or row[0] == 0:
            return np.zeros((0, 2), np.uint32)
        m = np.frombuffer(row[1], np.uint32).reshape(row[0], 2).copy()
        return m[:, ::-1].copy() if image_id1 > image_id2 else m

    def matched_pair_ids(self) -> set[int]:
        return {r[0] for r in self.conn.execute("SELECT pair_id FROM matches")}

    def num_matches(self) -> dict[int, int]:
        return dict(self.conn.execute("SELECT pair_id, rows FROM matches"))

    def clear_matches(self) -> None:
        with self.transaction() as c:
            c.execute("DELETE FROM matches")

    # two-view geometries -------------------------------------------------------------------------
    def write_two_view_geometry(self, image_id1: int, image_id2: int, geom: TwoViewGeometry) -> None:
        """Stores ``geom`` given for (image_id1, image_id2); swapped to COLMAP's order when needed."""
        inliers = np.asarray(geom.inliers, np.uint32).reshape(-1, 2)
        F, E, H, qvec, tvec = geom.F, geom.E, geom.H, geom.qvec, geom.tvec
        if image_id1 > image_id2:
            inliers = inliers[:, ::-1]
            F = None if F is None else F.T
            E = None if E is None else E.T
            H = None if H is None else np.linalg.inv(H)
            if qvec is not None and tvec is not None:
                from recon.geometry import quat_to_rotmat, rotmat_to_quat

                R = quat_to_rotmat(qvec)
                qvec, tvec = rotmat_to_quat(R.T), -R.T @ tvec
        with self.transaction() as c:
            c.execute(
                "INSERT OR REPLACE INTO two_view_geometries (pair_id, rows, cols, data, config, F, E, H, qvec, tvec)"
                " VALUES (?, ?, 2, ?, ?, ?, ?, ?, ?, ?)",
                (
                    pair_id(image_id1, image_id2), len(inliers), np.ascontiguousarray(inliers).tobytes(),
                    int(geom.config), _blob(F, np.float64), _blob(E, np.float64), _blob(H, np.float64),
                    _blob(qvec, np.float64), _blob(tvec, np.float64),
                ),
            )

    def two_view_geometries(self) -> dict[tuple[int, int], TwoViewGeometry]:
        """All stored geometries keyed by (min_id, max_id)."""

        def mat(b, shape):
            return None if b is None else np.frombuffer(b, np.float64).reshape(shape).copy()

        out = {}
        for pid, rows, data, config, F, E, H, q, t in self.conn.execute(
            "SELECT pair_id, rows, data, config, F, E, H, qvec, tvec FROM two_view_geometries"
        ):
            inl = np.frombuffer(data, np.uint32).reshape(rows, 2).copy() if rows else np.zeros((0, 2), np.uint32)
            out[pair_ids(pid)] = TwoViewGeometry(
                TwoViewConfig(config), inl, mat(F, (3, 3)), mat(E, (3, 3)), mat(H, (3, 3)), mat(q, (4,)), mat(t, (3,))
            )
        return out

    def verified_pair_ids(self) -> set[int]:
        return {r[0] for r in self.conn.execute("SELECT pair_id FROM two_view_geometries")}

    def clear_two_view_geometries(self) -> None:
        with self.transaction() as c:
            c.execute("DELETE FROM two_view_geometries")


_read_cache: OrderedDict = OrderedDict()
_READ_CACHE_BYTES = 256 << 20  # per process: 64 images of 8192 float32 descriptors


def read_cached(database: str, kind: str, image_id: int, convert: Callable | None = None) -> np.ndarray:
    """Keypoints (``kind = "keypoints"``) or descriptors of one image, passed through ``convert`` when
    given, from a per-process LRU cache (at most 256 MiB) for workers that read the same images for many
    pairs. ``clear_read_cache`` before features change."""
    key = (database, kind, image_id, convert)
    if key in _read_cache:
        _read_cache.move_to_end(key)
        return _read_cache[key]
    with Database(database, readonly=True) as db:
        value = db.read_keypoints(image_id) if kind == "keypoints" else db.read_descriptors(image_id)
    if convert is not None:
        value = convert(value)
    _read_cache[key] = value
    total = sum(v.nbytes for v in _read_cache.values())
    while total > _READ_CACHE_BYTES and len(_read_cache) > 1:
        total -= _read_cache.popitem(last=False)[1].nbytes
    return value


def clear_read_cache() -> None:
    _read_cache.clear()
