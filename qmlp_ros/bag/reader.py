"""Reading bags back: ours and rosbag2's own (a bag directory, a single .mcap or .db3 file).

    summary = read_summary("bags/run1")          # topics, types, counts, times, records
    for m in iter_messages("bags/run1", topics=["/qmlp/step"]):
        m.topic, m.log_time, m.msg               # msg decoded by mcap_ros2 from the bag's schema
    run = read_run_metadata("bags/run1")         # the last `qmlp_run` metadata record

A file without a summary (its recorder was killed) is reported with what to do: run
`qmlp bag recover`; `scan_records()` reads such a file as far as it is intact.

Storage: rosbag2's `mcap` (ours, and Jazzy's default) and `sqlite3` (Humble's default, `.db3`
files; sqlite_storage.py), chosen by metadata.yaml's `storage_identifier` (by the files present
where metadata.yaml does not say; a single file by its first bytes). Any other storage is an
error that names it.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from . import metadata as md
from . import qos_yaml


class BagError(Exception):
    """A bag could not be read: the message says why and what to do."""


STORAGES = {"mcap": ".mcap", "sqlite3": ".db3"}
"""rosbag2 storage identifiers read here, and their files' suffix"""


def bag_files(bag: Path | str) -> tuple[str, list[Path], md.BagMetadata | None]:
    """(storage, files, metadata.yaml or None) of a bag: a file, or a directory's files in metadata.yaml order."""
    from .sqlite_storage import is_sqlite_file

    p = Path(bag)
    if p.is_file():
        return ("sqlite3" if is_sqlite_file(p) else "mcap"), [p], None
    if not p.is_dir():
        raise BagError(f"{p}: no such bag (expected a bag directory, a .mcap or a .db3 file)")
    meta, storage, files = None, "", []
    if (p / md.FILENAME).is_file():
        try:
            meta = md.load(p)
            storage = meta.storage_identifier
            files = [p / f for f in meta.to_dict()["relative_file_paths"]]
        except md.MetadataError:
            meta = None
    if storage and storage not in STORAGES:
        raise BagError(f"{p}: storage {storage!r} (metadata.yaml storage_identifier) is not one qmlp reads; "
                       f"it reads rosbag2's {' and '.join(STORAGES)} storage (convert the bag to one of them)")
    if not storage:  # no (readable) metadata.yaml, or one that does not say: by the files present
        storage = "sqlite3" if not any(p.glob("*.mcap")) and any(p.glob("*.db3")) else "mcap"
    files = [f if f.is_file() else p / f.name for f in files]
    if files and all(f.is_file() for f in files):
        return storage, files, meta
    files = sorted(p.glob(f"*{STORAGES[storage]}"))
    if not files:
        raise BagError(f"{p}: a directory without {STORAGES[storage]} files; expected a bag directory")
    return storage, files, meta


def mcap_files(bag: Path | str) -> list[Path]:
    """The .mcap files of a bag: the file itself, or a directory's files (metadata.yaml order)."""
    storage, files, _ = bag_files(bag)
    if storage != "mcap":
        raise BagError(f"{bag}: a {storage} bag; qmlp bag recover rebuilds MCAP files only (qmlp bag info, "
                       f"analyze and compare read {storage} bags as they are)")
    return files


@dataclass
class TopicSummary:
    name: str
    type: str
    message_count: int
    serialization_format: str
    offered_qos_profiles: list[dict[str, Any]]
    type_hash: str
    schema_encoding: str


@dataclass
class BagSummary:
    path: Path
    files: list[Path]
    profile: str
    library: str
    message_count: int
    start_ns: int
    end_ns: int
    topics: list[TopicSummary]
    chunk_count: int
    metadata: dict[str, list[dict[str, str]]] = field(default_factory=dict)
    """metadata records by name, in file order"""
    channel_metadata_keys: set[str] = field(default_factory=set)
    storage: str = "mcap"
    """rosbag2 storage identifier: mcap or sqlite3"""

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) / 1e9

    def rate_hz(self, topic: TopicSummary) -> float | None:
        """Mean rate of a topic over the bag's duration (None for a bag shorter than a message)."""
        return topic.message_count / self.duration_s if self.duration_s > 0 and topic.message_count else None

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for t in self.topics:
            out[t.name] = out.get(t.name, 0) + t.message_count
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "path": str(self.path), "storage": self.storage, "files": [str(f) for f in self.files],
            "profile": self.profile,
            "library": self.library, "message_count": self.message_count, "start_ns": self.start_ns,
            "end_ns": self.end_ns, "duration_s": self.duration_s, "chunk_count": self.chunk_count,
            "topics": [{"name": t.name, "type": t.type, "count": t.message_count, "rate_hz": self.rate_hz(t),
                        "serialization_format": t.serialization_format, "type_hash": t.type_hash,
                        "qos": [qos_yaml.describe(q) for q in t.offered_qos_profiles]} for t in self.topics],
            "metadata": {k: v for k, v in self.metadata.items() if k != "rosbag2"},
        }


def read_summary(bag: Path | str) -> BagSummary:
    """Topics, types, counts and times of a bag, from the MCAP summary sections (sqlite3: its tables)."""
    storage, files, meta = bag_files(bag)
    if storage == "sqlite3":
        from . import sqlite_storage

        return sqlite_storage.read_summary(Path(bag), files, meta)
    topics: dict[tuple[str, str], TopicSummary] = {}
    records: dict[str, list[dict[str, str]]] = {}
    keys: set[str] = set()
    total, chunks, start, end = 0, 0, None, None
    profile = library = ""
    for f in files:
        with open(f, "rb") as s:
            s.seek(-8, 2) if f.stat().st_size >= 8 else None
            if s.read(8) != b"\x89MCAP0\r\n":
                raise BagError(f"{f}: the file has no summary and no footer (was its recorder killed?); "
                               f"run `qmlp bag recover {bag}` to rebuild it from what is readable")
            s.seek(0)
            try:
                reader = make_reader(s)
                header = reader.get_header()
                summary = reader.get_summary()
            except (McapError, struct.error, ValueError) as e:
                raise BagError(f"{f}: not a readable MCAP file ({e})") from None
            if summary is None or summary.statistics is None:
                raise BagError(f"{f}: the file has no summary (was its recorder killed?); "
                               f"run `qmlp bag recover {bag}` to rebuild it from what is readable")
            profile, library = header.profile, header.library
            stats = summary.statistics
            total += stats.message_count
            chunks += stats.chunk_count
            if stats.message_count:
                start = stats.message_start_time if start is None else min(start, stats.message_start_time)
                end = stats.message_end_time if end is None else max(end, stats.message_end_time)
            for cid, ch in summary.channels.items():
                sch = summary.schemas.get(ch.schema_id)
                keys.update(ch.metadata)
                key = (ch.topic, sch.name if sch else "")
                ts = topics.get(key)
                if ts is None:
                    ts = topics[key] = TopicSummary(
                        ch.topic, sch.name if sch else "", 0, ch.message_encoding,
                        qos_yaml.parse(ch.metadata.get("offered_qos_profiles")),
                        ch.metadata.get("topic_type_hash", ""), sch.encoding if sch else "")
                ts.message_count += stats.channel_message_counts.get(cid, 0)
            for m in reader.iter_metadata():
                records.setdefault(m.name, []).append(dict(m.metadata))
    return BagSummary(Path(bag), files, profile, library, total, start or 0, end or 0,
                      sorted(topics.values(), key=lambda t: t.name), chunks, records, keys)


def read_run_metadata(bag: Path | str) -> dict[str, Any]:
    """The last `qmlp_run` metadata record, JSON values decoded ({} if there is none)."""
    from .writer import RUN_METADATA

    runs = read_summary(bag).metadata.get(RUN_METADATA) or [{}]
    return {k: _maybe_json(v) for k, v in runs[-1].items()}


def _maybe_json(v: str) -> Any:
    try:
        return json.loads(v)
    except (ValueError, TypeError):
        return v


@dataclass(frozen=True)
class BagMessage:
    topic: str
    type: str
    log_time: int
    publish_time: int
    sequence: int
    msg: Any
    """decoded message (attribute access, as mcap_ros2 builds it), or the CDR bytes if decode=False"""


def iter_messages(bag: Path | str, topics: list[str] | None = None, decode: bool = True) -> Iterator[BagMessage]:
    """Messages of a bag in log-time order per file, decoded with mcap_ros2 from the bag's own schemas."""
    from mcap_ros2.decoder import DecoderFactory

    storage, files, _ = bag_files(bag)
    if storage == "sqlite3":
        from . import sqlite_storage

        yield from sqlite_storage.iter_messages(files, topics, decode)
        return
    for f in files:
        with open(f, "rb") as s:
            reader = make_reader(s, decoder_factories=[DecoderFactory()] if decode else [])
            if decode:
                it = ((sch, ch, m, d) for sch, ch, m, d in reader.iter_decoded_messages(topics=topics,
                                                                                         log_time_order=True))
            else:
                it = ((sch, ch, m, m.data) for sch, ch, m in reader.iter_messages(topics=topics, log_time_order=True))
            for sch, ch, m, payload in it:
                yield BagMessage(ch.topic, sch.name if sch else "", m.log_time, m.publish_time, m.sequence, payload)


def message_counts(bag: Path | str) -> dict[str, int]:
    """Per-topic counts, by reading every message (not trusting the summary)."""
    out: dict[str, int] = {}
    for m in iter_messages(bag, decode=False):
        out[m.topic] = out.get(m.topic, 0) + 1
    return out


# --- damaged files -------------------------------------------------------------------------
@dataclass
class ScanResult:
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    complete: bool = False
    """the file ended with its footer and magic"""
    error: str = ""
    """why reading stopped early, if it did"""


def scan_records(path: Path | str) -> ScanResult:
    """Read an MCAP file front to back as far as it is intact (streaming, no summary needed).

    Stops at the first record that is cut off or fails its CRC; everything before it is kept.
    """
    from mcap.records import Footer

    out = ScanResult()
    with open(path, "rb") as s:
        try:
            for r in StreamReader(s, skip_magic=False, validate_crcs=True).records:
                if isinstance(r, Header):
                    out.header = r
                elif isinstance(r, Schema):
                    out.schemas[r.id] = r
                elif isinstance(r, Channel):
                    out.channels[r.id] = r
                elif isinstance(r, Message):
                    out.messages.append(r)
                elif isinstance(r, Metadata):
                    out.metadata.append(r)
                elif isinstance(r, Footer):
                    out.complete = True
        except (McapError, struct.error, ValueError, EOFError, OSError) as e:
            out.error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
            out.complete = False
    return out
