"""Atomic file writes: a reader (or a process killed mid-write) sees the old file or the whole new one.

Used for policy files, training checkpoints, replay-log segments and progress.csv trims.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO


@contextmanager
def atomic_open(path: Path, tmp: Path | None = None) -> Iterator[BinaryIO]:
    """Open `path` for binary writing, atomically.

    Writes go to `tmp` (default `.NAME.tmpPID` beside `path`); on leaving the block the temp file
    is flushed, fsynced and renamed onto `path`. If the block raises, the temp file is removed
    and `path` is untouched.
    """
    path = Path(path)
    tmp = tmp or path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` atomically (see atomic_open)."""
    with atomic_open(path) as f:
        f.write(data)
