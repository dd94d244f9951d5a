"""Atomic file writes: every result file appears complete or not at all."""

import contextlib
import os
import tempfile
from pathlib import Path


def part_path(path):
    """The fixed hidden name a resumable result is written under: `.NAME.part` beside it."""
    path = Path(path)
    return path.parent / f".{path.name}.part"


def commit(tmp, path):
    """Sync the finished file `tmp` to disk and rename it onto `path`."""
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


@contextlib.contextmanager
def atomic_path(path):
    """`with atomic_path(path) as tmp:` write to `tmp`, a hidden temporary file beside
    `path`; it is synced and renamed onto `path` when the block completes, and removed on
    any exception (KeyboardInterrupt included), leaving `path` as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        commit(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
