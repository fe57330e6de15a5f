"""Crash-safe file writes: a reader sees a file whole or not at all, never half of it."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

__all__ = ["TMP_SUFFIX", "check_writable", "fsync_dir", "write_atomic"]

TMP_SUFFIX = ".tmp"  # a file being written; never a finished one


def fsync_dir(path: Path) -> None:
    """Make the entries (creations, renames) of a folder durable; a no-op where folders can't be opened."""
    if os.name != "posix":
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, data: bytes, durable: bool = True) -> None:
    """Write `path` under a temporary name and rename it into place: readers see all of it or none.

    `durable` flushes the data to the disk before the rename, and the rename itself after it,
    so that a power cut leaves the old file or the new one; without it (many small files
    whose folder is synced once at the end) a crash may leave the file out, never torn.
    """
    path = Path(path)
    tmp = path.with_name(path.name + TMP_SUFFIX)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise
    if durable:
        fsync_dir(path.parent)


def check_writable(folder: Path) -> None:
    """Create `folder` if need be and write and remove a probe file in it: OSError (with the
    system's reason) where files cannot be written there, before any work depends on it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    probe = folder / ".write-test"
    probe.write_bytes(b"")
    probe.unlink()
