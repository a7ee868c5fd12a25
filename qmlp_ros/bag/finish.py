"""Finishing a cut-off MCAP file in place: what `qmlp bag recover` does where there is no room for a copy.

A recorder that ran out of disk (or was killed) leaves a file with a header, whole chunks and
metadata records, then perhaps one record cut off, and no summary. The ordinary recovery
(recover.py) rewrites the readable part into a new file beside it, which needs as much free
space again as the file holds: on the disk that just filled up there is none. This module
needs a few kilobytes instead:

1. walk the file's top-level records from the start, checking each chunk's CRC, and stop at
   the first one that is cut off or damaged (`Prefix`);
2. cut the file there (a shorter file needs no new blocks);
3. append what a finished file has after its data: the final `qmlp_run` and `rosbag2`
   metadata records, DataEnd, the summary (schemas, channels, statistics, chunk, attachment
   and metadata indexes, summary offsets), the footer and the closing magic; then
   metadata.yaml.

Every record before the cut is left where it is, byte for byte: the chunks' own CRCs still
hold, and a reader finds them through the new chunk indexes. Nothing is copied, so nothing
that was readable is lost even if this step itself is interrupted (the file is then cut-off
again, and can be finished again). A chunk whose message indexes are cut off is kept, without
message index offsets (readers then read the chunk itself).
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import breakup_chunk

from . import metadata as md
from . import qos_yaml

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")


@dataclass
class Prefix:
    """What a walk over a file's records found whole, and where the whole part ends."""

    end: int = len(MAGIC)
    """offset just past the last whole record: the file is cut here"""
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)
    """messages per channel id"""
    start_ns: int | None = None
    end_ns: int | None = None
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    metadata_indexes: list[MetadataIndex] = field(default_factory=list)
    attachment_indexes: list[AttachmentIndex] = field(default_factory=list)
    stopped_because: str = ""
    """'' if the walk reached the end of the file (or the start of a summary) cleanly"""

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    def _message(self, m: Message) -> None:
        self.counts[m.channel_id] = self.counts.get(m.channel_id, 0) + 1
        self.start_ns = m.log_time if self.start_ns is None else min(self.start_ns, m.log_time)
        self.end_ns = m.log_time if self.end_ns is None else max(self.end_ns, m.log_time)


def walk(path: Path | str) -> Prefix:
    """The whole records of an MCAP file, front to back, up to the first cut-off or damaged one.

    A chunk counts as whole when its CRC holds; its message indexes when all of them are
    there (otherwise the cut goes right after the chunk). The walk ends at DataEnd: what
    follows is a summary, rebuilt anyway.
    """
    out = Prefix()
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            out.end = 0
            out.stopped_because = "no MCAP magic at the start"
            return out
        size = os.fstat(f.fileno()).st_size
        pos = len(MAGIC)
        pending: tuple[ChunkIndex, set[int], int] | None = None
        """a chunk whose message indexes follow: (its index, channels still without one, chunk end)"""
        while True:
            head = f.read(_RECORD_HEAD.size)
            if not head:
                break
            if len(head) < _RECORD_HEAD.size:
                out.stopped_because = f"a record header cut off at offset {pos}"
                break
            opcode, length = _RECORD_HEAD.unpack(head)
            end = pos + _RECORD_HEAD.size + length
            if end > size:
                out.stopped_because = f"a record (opcode 0x{opcode:02x}) cut off at offset {pos}"
                break
            body = f.read(length)
            if opcode == Opcode.MESSAGE_INDEX and pending is not None:
                index, missing, _ = pending
                mi = MessageIndex.read(ReadDataStream(io.BytesIO(body)))
                index.message_index_offsets[mi.channel_id] = pos
                index.message_index_length += end - pos
                missing.discard(mi.channel_id)
                if not missing:
                    pending = None
                pos = out.end = end
                continue
            if pending is not None:  # a chunk without all its message indexes: keep the chunk, cut after it
                pending[0].message_index_offsets.clear()
                pending[0].message_index_length = 0
                out.end = pending[2]
                out.stopped_because = f"the message indexes of the chunk at {pending[0].chunk_start_offset} are incomplete"
                break
            if opcode == Opcode.DATA_END:
                break
            try:
                pending = _record(out, opcode, body, pos, end)
            except Exception as e:  # noqa: BLE001 - any parse or CRC failure: the record is not whole
                out.stopped_because = f"record (opcode 0x{opcode:02x}) at offset {pos}: {type(e).__name__}: {e}"
                break
            pos = out.end = end
        if pending is not None:  # the file ends inside a chunk's message indexes
            pending[0].message_index_offsets.clear()
            pending[0].message_index_length = 0
            out.end = pending[2]
            out.stopped_because = out.stopped_because or "the file ends inside a chunk's message indexes"
    return out


def _record(out: Prefix, opcode: int, body: bytes, pos: int, end: int) -> tuple[ChunkIndex, set[int], int] | None:
    """Take in one whole top-level record; for a chunk, its index and the channels whose message index must follow."""
    s = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.HEADER:
        out.header = Header.read(s)
    elif opcode == Opcode.CHUNK:
        chunk = Chunk.read(s)
        records = breakup_chunk(chunk, validate_crc=True)
        in_chunk: set[int] = set()
        for r in records:
            if isinstance(r, Schema):
                out.schemas[r.id] = r
            elif isinstance(r, Channel):
                out.channels[r.id] = r
            elif isinstance(r, Message):
                out._message(r)
                in_chunk.add(r.channel_id)
        index = ChunkIndex(message_start_time=chunk.message_start_time, message_end_time=chunk.message_end_time,
                           chunk_start_offset=pos, chunk_length=end - pos, message_index_offsets={},
                           message_index_length=0, compression=chunk.compression, compressed_size=len(chunk.data),
                           uncompressed_size=chunk.uncompressed_size)
        out.chunk_indexes.append(index)
        return (index, in_chunk, end) if in_chunk else None
    elif opcode == Opcode.SCHEMA:
        r = Schema.read(s)
        out.schemas[r.id] = r
    elif opcode == Opcode.CHANNEL:
        c = Channel.read(s)
        out.channels[c.id] = c
    elif opcode == Opcode.MESSAGE:
        out._message(Message.read(s, len(body)))
    elif opcode == Opcode.METADATA:
        m = Metadata.read(s)
        out.metadata.append(m)
        out.metadata_indexes.append(MetadataIndex(offset=pos, length=end - pos, name=m.name))
    elif opcode == Opcode.ATTACHMENT:
        a = Attachment.read(s)
        out.attachment_indexes.append(AttachmentIndex(offset=pos, length=end - pos, log_time=a.log_time,
                                                      create_time=a.create_time, data_size=len(a.data),
                                                      name=a.name, media_type=a.media_type))
    # message indexes of no chunk, and records this reader does not know, are skipped (as readers do)
    return None


def bag_metadata(prefix: Prefix, file_name: str, custom_data: dict[str, str]) -> md.BagMetadata:
    """metadata.yaml's content for a file holding `prefix`."""
    topics = []
    for cid, ch in sorted(prefix.channels.items()):
        sch = prefix.schemas.get(ch.schema_id)
        topics.append(md.TopicInfo(ch.topic, sch.name if sch else "",
                                   qos_yaml.parse(ch.metadata.get("offered_qos_profiles")),
                                   ch.metadata.get("topic_type_hash", ""), prefix.counts.get(cid, 0)))
    n = prefix.message_count
    start = prefix.start_ns or 0
    return md.BagMetadata(topics=topics, files=[md.FileInfo(file_name, start, (prefix.end_ns or 0) - start, n)],
                          custom_data=custom_data)


def finish_in_place(path: Path | str, final_metadata: list[tuple[str, dict[str, str]]] | None = None,
                    prefix: Prefix | None = None) -> Prefix:
    """Cut `path` after its last whole record and append metadata records, summary and footer.

    `final_metadata`: (name, map) metadata records to add at the end of the data section, in
    order (recover passes the final `qmlp_run` and `rosbag2` records). Returns the walk's result.
    OSError (ENOSPC, ...) if even the summary does not fit: the file is then still cut-off, and
    a later call, with some space freed, finishes it.
    """
    p = walk(path) if prefix is None else prefix
    if p.header is None:
        from .reader import BagError

        raise BagError(f"{path}: no readable MCAP header ({p.stopped_because or 'empty'}); nothing to finish")
    with open(path, "r+b") as f:
        f.truncate(p.end)
        f.seek(p.end)
        data = RecordBuilder()
        pos = p.end
        metadata_indexes = list(p.metadata_indexes)
        for name, values in final_metadata or []:
            Metadata(name=name, metadata=values).write(data)
            metadata_indexes.append(MetadataIndex(offset=pos, length=data.count - (pos - p.end), name=name))
            pos = p.end + data.count
        DataEnd(data_section_crc=0).write(data)  # 0: not computed (the chunks carry their own CRCs)
        summary_start = p.end + data.count
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: int, records) -> None:
            start = summary.count
            for r in records:
                r.write(summary)
            if summary.count > start:
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                             group_length=summary.count - start))

        group(Opcode.SCHEMA, p.schemas.values())
        group(Opcode.CHANNEL, p.channels.values())
        group(Opcode.STATISTICS, [Statistics(
            message_count=p.message_count, schema_count=len(p.schemas), channel_count=len(p.channels),
            attachment_count=len(p.attachment_indexes), metadata_count=len(metadata_indexes),
            chunk_count=len(p.chunk_indexes), message_start_time=p.start_ns or 0, message_end_time=p.end_ns or 0,
            channel_message_counts=dict(p.counts))])
        group(Opcode.CHUNK_INDEX, p.chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, p.attachment_indexes)
        group(Opcode.METADATA_INDEX, metadata_indexes)
        summary_offset_start = summary_start + summary.count
        for o in offsets:
            o.write(summary)
        body = summary.end()
        # the footer's CRC covers the summary and the footer's fields before it (MCAP spec; as mcap's Writer)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start),
                         zlib.crc32(body))
        tail = RecordBuilder()
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc).write(tail)
        f.write(data.end() + body + tail.end() + MAGIC)
        f.flush()
        os.fsync(f.fileno())
    return p
