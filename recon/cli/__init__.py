"""The ``recon`` command line. Exit codes: 0 done; 1 the job failed (one line on stderr: the reason and
what to do); 2 a usage, option or preset error (before any work); 3 ``check-colmap --strict`` found a
disagreement; 130 interrupted (SIGINT or SIGTERM), the work so far kept."""

from __future__ import annotations

import argparse
import errno
import importlib
import signal
import sys
import traceback

from recon import Interrupted, OptionError, ReconError, __version__

# one module per command, in the order of ``recon --help``; each registers its parser with
# ``set_defaults(func=...)`` (and ``imports_pycolmap=True`` where the command loads pycolmap)
COMMAND_MODULES = ("run", "info", "options", "evaluate", "report", "view", "export", "merge", "check", "calibrate",
                   "stereo", "synth")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="recon",
        description="Photogrammetry on the CPU: photographs → camera poses, sparse model, dense cloud, mesh.",
    )
    parser.add_argument("--version", action="version", version=f"recon {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"recon.cli.{name}").register(sub)
    return parser


def _terminate(signum, frame):
    raise Interrupted(f"stopped by {signal.Signals(signum).name}")


def environment_error(exc: BaseException) -> str | None:
    """A one-line description of a failure of the machine rather than of recon (full disk, file-size limit,
    read-only file system, permissions, memory), or None."""
    import sqlite3

    if isinstance(exc, MemoryError):
        return "out of memory; use a machine with more memory, or smaller dense.max_image_size or fewer --workers"
    if isinstance(exc, sqlite3.OperationalError):
        text = str(exc)
        if "full" in text or "disk I/O" in text:
            return f"cannot write the database ({text}): the disk is full or a file-size limit was reached"
        if "readonly" in text or "read-only" in text:
            return f"cannot write the database ({text}): read-only file system or no permission"
        return None
    if not isinstance(exc, OSError):
        return None
    where = f": {exc.filename}" if exc.filename else ""
    messages = {
        errno.ENOSPC: f"disk full while writing{where}; free some space",
        errno.EDQUOT: f"disk quota exceeded while writing{where}",
        errno.EFBIG: f"file-size limit reached while writing{where} (ulimit -f)",
        errno.EROFS: f"read-only file system{where}",
        errno.EACCES: f"permission denied{where}",
        errno.EPERM: f"operation not permitted{where}",
        errno.ENOMEM: "out of memory",
    }
    if exc.errno in messages:
        return messages[exc.errno]
    if exc.errno is None and exc.args:  # ours: a short write or a file that does not read back
        return str(exc.args[0])
    return None


def _log_traceback() -> bool:
    """Append the current traceback to the workspace's log; False when it cannot be written."""
    import logging

    handlers = [h for h in logging.getLogger("recon").handlers if isinstance(h, logging.FileHandler)]
    if not handlers:
        return False
    try:
        with open(handlers[0].baseFilename, "a", encoding="utf-8") as log:
            log.write(traceback.format_exc())
        return True
    except OSError:
        return False


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)  # exits with 2 on usage errors
    if getattr(args, "imports_pycolmap", False):
        import pycolmap  # noqa: F401  (its import installs glog's SIGTERM handler, which must not replace ours)
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        return args.func(args)
    except OptionError as exc:
        print(f"recon: error: {exc}", file=sys.stderr)
        return 2
    except ReconError as exc:
        print(f"recon: error: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # the reader of our output went away (recon info | head)
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except (KeyboardInterrupt, Interrupted) as exc:
        what = exc if isinstance(exc, Interrupted) else "interrupted"
        print(f"recon: {what}; the work so far is kept: rerun the same command to resume", file=sys.stderr)
        return 130
    except Exception as exc:  # the machine's failure, or a bug: one line for the user
        stage = getattr(exc, "recon_stage", "")
        where = f"[{stage}] " if stage else ""
        problem = environment_error(exc)
        if problem is not None:
            print(f"recon: error: {where}{problem}; finished stages are kept: rerun the same command to resume",
                  file=sys.stderr)
            return 1
        logged = _log_traceback()
        print(f"recon: error: {where}unexpected {type(exc).__name__}: {exc}"
              + (" (details in the workspace's log.txt)" if logged else ""), file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, previous)
