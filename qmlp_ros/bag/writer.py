"""BagWriter: one rosbag2-compatible bag directory (metadata.yaml + one .mcap), written live.

Used by the recorder (messages arrive as CDR bytes from raw subscriptions) and by
`qmlp bag recover` (messages copied from a damaged file). The record layout is in
qmlp_ros/bag/__init__.py.

    writer = BagWriter(bag_dir, run_metadata={"env": "HalfCheetah-v5"})
    ch = writer.add_topic("/qmlp/step", "sensor_msgs/msg/JointState", offered_qos)
    writer.write(ch, data, log_time_ns, publish_time_ns, sequence)
    writer.flush()      # at least every flush period: bounds what a SIGKILL loses
    writer.close()      # summary, final metadata records, metadata.yaml

A full disk is an expected event, not a crash. When the file system refuses a write or a flush
(ENOSPC, EDQUOT, EFBIG: a file-size limit, `ulimit -f`; EIO), the writer raises StorageError
and is done: it cuts the file back to the end of the last chunk it had flushed whole (which
also gives that space back), closes it, deletes its space reserve and writes nothing more.
The file is then a clean MCAP prefix without summary, holding exactly `StorageError.durable`
(every message up to that flush, at most one flush period before the failure), and `qmlp bag
recover` finishes it in place, in the room the reserve leaves (recover.py, finish.py).

The space reserve (RESERVE_NAME in the bag directory, RESERVE_BYTES or 1/16 of a smaller file
system, best effort) is there so that a disk filled by this bag, to the last block, still has
room for its summary: a summary is mostly chunk indexes, ~130 bytes per flush, so 1 MiB covers
about 8,000 flushes (an hour at 0.5 s) plus schemas and metadata. It is deleted at close.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, cast

from mcap.writer import CompressionType, Writer

from . import qos_yaml, schema
from .metadata import BagMetadata, FileInfo, TopicInfo

PROFILE = "ros2"
RUN_METADATA = "qmlp_run"
"""Name of the MCAP metadata record with the run's description (string values, JSON where nested)."""
ROSBAG2_METADATA = "rosbag2"
CHUNK_SIZE = 1 << 20
RESERVE_NAME = ".qmlp-space-reserve"
RESERVE_BYTES = 1 << 20


STORAGE_ERRNOS = {errno.ENOSPC: "no space left on device", errno.EDQUOT: "disk quota exceeded",
                  errno.EFBIG: "file size limit reached (RLIMIT_FSIZE, `ulimit -f`, or the file system's largest file)",
                  errno.EIO: "I/O error"}
"""errno values of a write or flush that mean "the storage cannot take more": the writer stops (StorageError)"""


class BagExistsError(FileExistsError):
    """The output bag directory exists and is not empty."""


@dataclass(frozen=True)
class Durable:
    """What is whole on disk: everything up to the last flush that completed."""

    messages: int = 0
    counts: dict[str, int] = field(default_factory=dict)
    """messages per topic"""
    last_log_ns: int = 0


class StorageError(OSError):
    """The file system refused a write (STORAGE_ERRNOS): the bag stopped at `durable`, recoverable.

    str(): `no space left on device writing DIR`; `errno` is the refusing call's.
    """

    def __init__(self, err: int, bag_dir: Path, durable: Durable, detail: str = "") -> None:
        super().__init__(err, f"{STORAGE_ERRNOS.get(err, os.strerror(err))} writing {bag_dir}")
        self.bag_dir, self.durable, self.detail = bag_dir, durable, detail

    def __str__(self) -> str:
        return str(self.strerror)


class _FileStream:
    """The MCAP writer's output: unbuffered os.write on one file descriptor.

    Unbuffered on purpose: after a refused write no bytes wait in a user-space buffer to be
    written later (a buffered file would write them on close, behind a truncation), and
    `pos` is exactly what the OS took. The MCAP writer hands over whole chunks, so the
    system calls are few.
    """

    def __init__(self, path: Path) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self.fd, view)  # may take part of it, then refuse the rest (ENOSPC, EFBIG)
            self.pos += n
            view = view[n:]
        return len(data)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self.fd >= 0:
            fd, self.fd = self.fd, -1
            os.close(fd)


@dataclass
class _Channel:
    id: int
    info: TopicInfo
    first_ns: int = 0
    last_ns: int = 0
    publishers: set[int] = field(default_factory=set)


class BagWriter:
    """Writes one bag directory; not thread-safe (the recorder calls it from one thread)."""

    def __init__(self, bag_dir: Path | str, run_metadata: dict[str, Any] | None = None,
                 library: str = "", chunk_size: int = CHUNK_SIZE, file_name: str | None = None) -> None:
        self.dir = Path(bag_dir)
        if self.dir.exists() and any(self.dir.iterdir()):
            raise BagExistsError(f"bag directory {self.dir} exists and is not empty; "
                                 f"choose another --out, or remove it first")
        self.dir.mkdir(parents=True, exist_ok=True)
        self.file_name = file_name or f"{self.dir.name}_0.mcap"
        self.path = self.dir / self.file_name
        self._stream = _FileStream(self.path)
        # mcap's Writer calls only write, tell, flush (and close) of a stream: _FileStream has them
        self._mcap = Writer(cast(IO[bytes], self._stream), chunk_size=chunk_size, compression=CompressionType.NONE)
        self._schemas: dict[str, int] = {}
        self._channels: list[_Channel] = []
        self.run_metadata: dict[str, str] = {k: _as_str(v) for k, v in (run_metadata or {}).items()}
        self.closed = False
        self.failed: StorageError | None = None
        """set once the file system refused a write: the file ends at `durable`, nothing more is written"""
        self.durable = Durable()
        self._good_pos = 0
        """file offset after the last complete flush: where a refused write cuts the file back to"""
        self.reserve = self.dir / RESERVE_NAME
        make_reserve(self.reserve)
        with self._storage_guard():
            self._mcap.start(profile=PROFILE, library=library or _library())
            # Like rosbag2: a `rosbag2` record at open, so even a killed file names its metadata version.
            self._mcap.add_metadata(ROSBAG2_METADATA, {"serialized_metadata": self.metadata().serialized()})
            self._mcap.add_metadata(RUN_METADATA, dict(self.run_metadata))
        self.flush()

    # --- topics and messages ---------------------------------------------------------
    def add_topic(self, name: str, type_name: str, offered_qos: list[dict[str, Any]] | None = None,
                  type_hash: str | None = None, schema_text: str | None = None) -> int:
        """Register a channel (and its schema, once per type); returns the channel handle for write()."""
        if type_name not in self._schemas:
            text = schema.ros2msg_schema(type_name) if schema_text is None else schema_text
            self._schemas[type_name] = self._mcap.register_schema(type_name, "ros2msg", text.encode())
        th = schema.type_hash(type_name) if type_hash is None else type_hash
        profiles = list(offered_qos or [])
        meta = {"offered_qos_profiles": qos_yaml.dump(profiles), "topic_type_hash": th}
        self._mcap.register_channel(name, "cdr", self._schemas[type_name], meta)
        self._channels.append(_Channel(len(self._channels) + 1, TopicInfo(name, type_name, profiles, th)))
        return len(self._channels) - 1

    def write(self, channel: int, data: bytes, log_time: int, publish_time: int = 0, sequence: int = 0) -> None:
        """Append one serialized (CDR) message; times in ns since the epoch. StorageError: see the module doc."""
        if self.failed is not None:
            raise self.failed
        ch = self._channels[channel]
        with self._storage_guard():  # a chunk that fills up is written here
            self._mcap.add_message(ch.id, log_time, data, publish_time or log_time, sequence & 0xFFFFFFFF)
        info = ch.info
        if info.message_count == 0:
            ch.first_ns = log_time
        else:
            ch.first_ns = min(ch.first_ns, log_time)
        ch.last_ns = max(ch.last_ns, log_time)
        info.message_count += 1

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS (a SIGKILL keeps it).

        StorageError if the file system refuses it (module docstring)."""
        if self.failed is not None:
            raise self.failed
        with self._storage_guard():
            self._mcap.flush()
        self._good_pos = self._stream.pos
        n = sum(c.info.message_count for c in self._channels)
        if n != self.durable.messages:
            last = max((c.last_ns for c in self._channels if c.info.message_count), default=0)
            self.durable = Durable(n, self.counts(), last)

    # --- a refused write -----------------------------------------------------------------
    @contextlib.contextmanager
    def _storage_guard(self) -> Iterator[None]:
        """Turn a write the file system refuses (STORAGE_ERRNOS) into StorageError, after cutting the
        file back to the last complete flush; any other OSError passes unchanged."""
        try:
            yield
        except OSError as e:
            if e.errno not in STORAGE_ERRNOS or isinstance(e, StorageError):
                raise
            self._abandon(e)
            assert self.failed is not None
            raise self.failed from e

    def _abandon(self, e: OSError) -> None:
        assert e.errno is not None
        self.failed = StorageError(e.errno, self.dir, self.durable, str(e))
        self.closed = True
        # Cutting a file shorter needs no new blocks: it works on a full disk and gives back the
        # space of the half-written chunk. If even that fails (EIO), the reader stops at the cut-off
        # record anyway; recover does the same.
        with contextlib.suppress(OSError):
            os.ftruncate(self._stream.fd, self._good_pos)
        with contextlib.suppress(OSError):
            self._stream.close()
        self.reserve.unlink(missing_ok=True)  # the room recover needs for the summary

    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        out: dict[str, int] = {}
        for ch in self._channels:
            out[ch.info.name] = out.get(ch.info.name, 0) + ch.info.message_count
        return out

    # --- metadata ----------------------------------------------------------------------
    def metadata(self) -> BagMetadata:
        """The bag's rosbag2 metadata as of now."""
        with_msgs = [c for c in self._channels if c.info.message_count]
        first = min((c.first_ns for c in with_msgs), default=0)
        last = max((c.last_ns for c in with_msgs), default=0)
        n = sum(c.info.message_count for c in self._channels)
        return BagMetadata(topics=[c.info for c in self._channels],
                           files=[FileInfo(self.file_name, first, last - first, n)],
                           custom_data={f"qmlp.{k}": v for k, v in self.run_metadata.items()})

    def update_run_metadata(self, values: dict[str, Any]) -> None:
        """Add or replace run metadata keys (written at close; values become strings, JSON if nested)."""
        self.run_metadata.update({k: _as_str(v) for k, v in values.items()})

    def close(self) -> BagMetadata:
        """Finish the file (final metadata records, summary) and write metadata.yaml.

        StorageError if the file system refuses it: the file then ends at the last complete
        flush (all messages, if the refusal came after the final flush), to be recovered."""
        if self.failed is not None:
            raise self.failed
        if self.closed:
            return self.metadata()
        self.flush()  # every message whole on disk first: a refusal below then loses none
        meta = self.metadata()
        with self._storage_guard():
            self._mcap.add_metadata(RUN_METADATA, dict(self.run_metadata))
            self._mcap.add_metadata(ROSBAG2_METADATA, {"serialized_metadata": meta.serialized()})
            self._mcap.finish()
            self.closed = True
            self._stream.close()
            self.reserve.unlink(missing_ok=True)
            meta.write(self.dir)
        return meta

    def discard(self) -> None:
        """Close the file as it is, without a summary (an error path: what was flushed stays readable)."""
        if not self.closed:
            self.closed = True
            with contextlib.suppress(OSError):
                self._stream.close()


def make_reserve(path: Path, size: int = RESERVE_BYTES) -> int:
    """Write the space reserve (module docstring): `size` bytes, at most 1/16 of the file system,
    as much as fits; returns the bytes reserved."""
    st = os.statvfs(path.parent)
    size = min(size, st.f_blocks * st.f_frsize // 16)
    done = 0
    try:
        with open(path, "wb", buffering=0) as f:
            block = bytes(min(size, 64 << 10))
            while done < size:
                done += f.write(block[:size - done])
    except OSError as e:
        if e.errno not in STORAGE_ERRNOS:
            raise
    return done


def _as_str(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v, sort_keys=True)


def _library() -> str:
    from importlib import metadata

    try:
        ours = metadata.version("qmlp-ros")
    except metadata.PackageNotFoundError:
        ours = "unknown"
    return f"qmlp-ros {ours}; mcap-python {metadata.version('mcap')}"


def now_ns() -> int:
    return time.time_ns()
