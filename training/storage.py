"""Run directories kept on a storage that need not be the training machine's disk.

A storage is a folder of run directories (the layout `qmlp report` reads) named by a local
path or by any URI that pyarrow.fs understands: `file:///...`, `s3://bucket/prefix`,
`gs://bucket/prefix`, `hdfs://...` (a shared NFS mount is a local path on every node).

The Ray backend of `qmlp sweep` trains each run in a directory of its worker's own disk and
keeps the storage's copy with RunSync:

- `pull()` before training copies what the storage has of the run into the scratch
  directory, so a run that was started before (on any node) resumes from its last synced
  checkpoint;
- `push()` at every checkpoint and at the end copies what changed since the last push or pull.

A push keeps the storage's copy resumable at every moment. Each file goes to a temporary name
(`NAME.part`) and is moved into place; `checkpoint/latest.json`, the pointer to the newest
complete training state, goes after everything else; files the run deleted (older states,
replay segments past the buffer's capacity) are deleted in the storage only after that. A push
cut short (the worker killed) leaves the storage with the previous checkpoint complete and
perhaps some newer files beside it, which the resumed run trims or overwrites, as it does
after a kill on one disk (training.trainer, training.checkpoint). Leftover `.part` files are
never pulled and are deleted by the next push.

A local file's copy counts as current while its size and modification time are those it had
when pushed or pulled; pulled files get the storage's modification time, so the replay log's
"newest segment wins" rule (training.buffer) sees the order they were written in.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path
from typing import Any

POINTER = "checkpoint/latest.json"
"""a run directory's pointer to its newest complete checkpoint: pushed last"""
PART = ".part"
"""suffix of a file being written to the storage"""
CHUNK = 1 << 20


def is_uri(location: str) -> bool:
    """A URI (scheme://...) rather than a local path."""
    return "://" in str(location)


class Storage:
    """A folder of run directories: a local path or a pyarrow.fs URI.

    `filesystem` (a pyarrow.fs.FileSystem) with `location` as the folder's path in it is for
    filesystems that have no URI, such as an fsspec one wrapped in pyarrow.fs.PyFileSystem; such
    a Storage cannot be handed to another process by its `uri`.
    """

    def __init__(self, location: str, filesystem: Any = None) -> None:
        import pyarrow.fs as pafs

        location = str(location)
        if filesystem is not None:
            self.fs, self.root, self.uri = filesystem, location.rstrip("/"), location.rstrip("/")
        elif is_uri(location):
            self.fs, root = pafs.FileSystem.from_uri(location)
            self.root, self.uri = root.rstrip("/"), location.rstrip("/")
        else:  # a local path: made absolute here, where it was given (a worker's cwd is another)
            self.fs = pafs.LocalFileSystem()
            self.root = self.uri = str(Path(location).expanduser().resolve())

    def __repr__(self) -> str:
        return f"Storage({self.uri!r})"

    def _path(self, rel: str) -> str:
        return f"{self.root}/{rel}" if rel else self.root

    def url(self, rel: str = "") -> str:
        """Where `rel` (a path inside the storage, '/'-separated) is, as a user would name it."""
        return f"{self.uri}/{rel}" if rel else self.uri

    # --- reading ----------------------------------------------------------------------
    def read_text(self, rel: str) -> str | None:
        """The text of file `rel`, or None if there is none."""
        import pyarrow.fs as pafs

        path = self._path(rel)
        if self.fs.get_file_info(path).type != pafs.FileType.File:
            return None
        with self.fs.open_input_stream(path) as f:
            return f.read().decode()

    def files(self, rel: str = "") -> dict[str, tuple[int, int]]:
        """Every file under folder `rel` (recursively): its path relative to the storage -> (size, mtime in ns)."""
        import pyarrow.fs as pafs

        base = self._path(rel)
        if self.fs.get_file_info(base).type != pafs.FileType.Directory:
            return {}
        out = {}
        for info in self.fs.get_file_info(pafs.FileSelector(base, recursive=True)):
            if info.type == pafs.FileType.File:
                out[info.path[len(self.root) + 1:]] = (int(info.size), int(info.mtime_ns or 0))
        return out

    def file(self, rel: str) -> tuple[int, int] | None:
        """(size, mtime in ns) of file `rel`, or None if there is none."""
        import pyarrow.fs as pafs

        info = self.fs.get_file_info(self._path(rel))
        return (int(info.size), int(info.mtime_ns or 0)) if info.type == pafs.FileType.File else None

    def download(self, rel: str, local: Path, mtime_ns: int | None = None) -> None:
        """Copy file `rel` to `local` (its folders made); its modification time set to `mtime_ns` if given."""
        local.parent.mkdir(parents=True, exist_ok=True)
        tmp = local.with_name(local.name + PART)
        with self.fs.open_input_stream(self._path(rel)) as src, open(tmp, "wb") as dst:
            shutil.copyfileobj(src, dst, CHUNK)
        os.replace(tmp, local)
        if mtime_ns:
            os.utime(local, ns=(mtime_ns, mtime_ns))

    # --- writing ----------------------------------------------------------------------
    def upload(self, local: Path, rel: str) -> None:
        """Copy `local` to file `rel`: written as `rel.part`, then moved into place."""
        path = self._path(rel)
        self.fs.create_dir(path.rsplit("/", 1)[0], recursive=True)
        with open(local, "rb") as src, self.fs.open_output_stream(path + PART) as dst:
            shutil.copyfileobj(src, dst, CHUNK)
        self.fs.move(path + PART, path)

    def delete(self, rel: str) -> None:
        """Delete file `rel` if it is there."""
        with contextlib.suppress(FileNotFoundError):
            self.fs.delete_file(self._path(rel))


def checkpoint_step(text: str | None) -> int | None:
    """The step named by a checkpoint/latest.json's text (None: no checkpoint)."""
    import json

    return None if text is None else int(json.loads(text)["step"])


class RunSync:
    """Keeps the storage's copy of run `name` (its directory and its log `name.log`) that of `local_root`.

    The local layout is the storage's: local_root/name/ and local_root/name.log.
    """

    def __init__(self, storage: Storage, name: str, local_root: Path) -> None:
        self.storage, self.name, self.local_root = storage, name, Path(local_root)
        self.log_rel = f"{name}.log"
        self.synced: dict[str, tuple[int, int]] = {}
        """storage path -> (size, mtime_ns) of the local file when it was last pushed or pulled"""
        self.remote: set[str] = set()
        """the storage's files of this run as far as this RunSync knows (listed by pull, then pushed)"""

    @property
    def run_dir(self) -> Path:
        """The local run directory."""
        return self.local_root / self.name

    def _remote_files(self) -> dict[str, tuple[int, int]]:
        have = self.storage.files(self.name)
        log = self.storage.file(self.log_rel)
        if log is not None:
            have[self.log_rel] = log
        return have

    def _local_files(self) -> dict[str, tuple[int, int]]:
        out = {}
        paths = [p for p in self.run_dir.rglob("*") if p.is_file()] if self.run_dir.is_dir() else []
        log = self.local_root / self.log_rel
        for p in [*paths, *([log] if log.is_file() else [])]:
            st = p.stat()
            out[p.relative_to(self.local_root).as_posix()] = (st.st_size, st.st_mtime_ns)
        return out

    def pull(self) -> int | None:
        """Copy the storage's files of the run here; the step of the checkpoint they hold (None: none)."""
        remote = self._remote_files()
        for rel, (_, mtime) in sorted(remote.items()):
            if rel.endswith(PART):
                continue  # a push cut short: not part of the run (the next push deletes it)
            local = self.local_root / rel
            self.storage.download(rel, local, mtime)
            st = local.stat()
            self.synced[rel] = (st.st_size, st.st_mtime_ns)
        self.remote = set(remote)
        ptr = self.local_root / self.name / POINTER
        return checkpoint_step(ptr.read_text() if ptr.is_file() else None)

    def push(self) -> int:
        """Copy what changed here since the last push or pull, pointer last, then delete what the run deleted;
        the number of files copied."""
        local = self._local_files()
        pointer = f"{self.name}/{POINTER}"
        changed = sorted((rel for rel, sig in local.items() if self.synced.get(rel) != sig),
                         key=lambda rel: (rel == pointer, rel))
        for rel in changed:
            self.storage.upload(self.local_root / rel, rel)
            self.synced[rel] = local[rel]
        for rel in sorted(self.remote - set(local)):
            self.storage.delete(rel)
            self.synced.pop(rel, None)
        self.remote = set(local)
        return len(changed)


def fetch_runs(storage: Storage, into: Path, names: tuple[str, ...] = ("config.json", "progress.csv")) -> Path:
    """Copy the files `names` of the run directory `storage` is, or of every run directory in it, to `into`
    (same layout): what `qmlp report` reads, for a storage that is not a local path. Returns `into`."""
    for rel, (_, mtime) in storage.files().items():
        parts = rel.split("/")
        if len(parts) <= 2 and parts[-1] in names:
            storage.download(rel, into / rel, mtime)
    into.mkdir(parents=True, exist_ok=True)
    return into
