"""Small file systems for full-disk tests, made at the OS level (never a mock of the writer).

`small_fs(tmp_path, size)`: a tmpfs of `size` bytes mounted on a fresh directory (writes past it
fail with ENOSPC), unmounted afterwards; None where this machine does not allow mounting (not
root, or no mount namespace rights). Tests then fall back to `fsize_limit(bytes)`: a preexec_fn
for subprocess that sets RLIMIT_FSIZE, the largest file a process may write (a write past it
fails with EFBIG, Python ignoring SIGXFSZ), which the writer treats like a full disk.
"""

from __future__ import annotations

import contextlib
import resource
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

MOUNT_TIMEOUT_S = 10


@contextlib.contextmanager
def small_fs(tmp_path: Path, size: int) -> Iterator[Path | None]:
    """A tmpfs of `size` bytes at tmp_path/small-<size> (None if mounting is not allowed); unmounted after."""
    mnt = tmp_path / f"small-{size}"
    mnt.mkdir()
    try:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0755", "tmpfs", str(mnt)],
                           capture_output=True, text=True, timeout=MOUNT_TIMEOUT_S)
    except (OSError, subprocess.SubprocessError):
        r = None
    if r is None or r.returncode != 0:
        yield None
        return
    try:
        yield mnt
    finally:
        for _ in range(20):  # a child that still has a file open there: wait a moment, then detach lazily
            if subprocess.run(["umount", str(mnt)], capture_output=True, timeout=MOUNT_TIMEOUT_S).returncode == 0:
                break
            time.sleep(0.25)
        else:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=MOUNT_TIMEOUT_S)


def fsize_limit(limit: int) -> Callable[[], None]:
    """preexec_fn: the child (and what it starts) may not write any file past `limit` bytes."""

    def set_limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return set_limit
