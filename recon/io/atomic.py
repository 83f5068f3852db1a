"""Atomic, verified file writes: a temporary file in the same folder, fsync, a check of what was written
(its size, and the caller's parse of it), then rename over the target and fsync of the folder.

A short write (full disk, file-size limit) raises ``OSError`` before the target is touched: the previous
file, if any, is still there.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

from recon import ReconError


class DamagedFile(ReconError):
    """A file that exists but cannot be parsed; ``reason`` says why."""

    def __init__(self, path: Path, reason: str):
        super().__init__(f"{path}: damaged ({reason})")
        self.path, self.reason = Path(path), reason


def fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_bytes(path: Path, data, check: Callable[[Path], None] | None = None) -> None:
    """Write ``data`` (bytes, or a list of buffers written one after the other: no joined copy) to
    ``path`` atomically; ``check(temporary_path)`` may parse the written file and raise ``OSError`` or
    ``ReconError`` to refuse it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    chunks = data if isinstance(data, list) else [data]
    expected = sum(memoryview(c).nbytes for c in chunks)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            for chunk in chunks:
                handle.write(chunk)
            handle.flush()
            os.fsync(handle.fileno())
            size = os.fstat(handle.fileno()).st_size
        if size != expected:
            raise OSError(f"short write: {size} of {expected} bytes written to {path}")
        if check is not None:
            check(Path(tmp))
        os.replace(tmp, path)
        fsync_folder(path.parent)
    except OSError as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if exc.filename is None and exc.errno is not None:  # name the file the user would look for
            raise OSError(exc.errno, exc.strerror, str(path)) from None
        raise
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text(path: Path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: Path, obj) -> None:
    text = json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n"
    write_bytes(path, text.encode("utf-8"), check=lambda tmp: json.loads(tmp.read_bytes()))


def read_json(path: Path, default=None):
    """The JSON object in ``path``, ``default`` when there is no file; ``DamagedFile`` when it is not JSON."""
    path = Path(path)
    if not path.exists():
        return default
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise DamagedFile(path, f"not valid JSON: {exc}") from None


def _json_default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
