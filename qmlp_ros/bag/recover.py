"""`qmlp bag recover`: rebuild a bag whose recorder was killed (no summary, no metadata.yaml).

The damaged file is read front to back as far as it is intact (reader.scan_records): every
chunk the recorder flushed before the kill is whole, so everything older than the flush
period is kept. The readable schemas, channels (with their QoS and type hash metadata),
messages and the last `qmlp_run` record are written to a complete file under the same name;
metadata.yaml is written; the damaged file stays beside it as `<name>.damaged`.

That copy needs as much free space again as the file. In place, on a file system without that
room (a recorder that filled the disk: free space below the files' size plus 1 MiB), or when
the copy itself runs out of space, the files are finished where they lie instead (finish.py):
each is cut after its last whole record and gets its summary appended, which takes a few
kilobytes; `method` says which was done, and there is no `.damaged` backup then (the cut-off
tail it would hold is unreadable anyway).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from . import finish, qos_yaml
from . import metadata as md
from .reader import BagError, ScanResult, mcap_files, scan_records
from .writer import RESERVE_NAME, ROSBAG2_METADATA, RUN_METADATA, STORAGE_ERRNOS, BagWriter

COPY_MARGIN = 1 << 20
"""bytes of free space beyond the files' size that a recovery by copy wants (summary, metadata.yaml)"""


@dataclass
class RecoverResult:
    bag: Path
    files: list[str]
    messages: int
    counts: dict[str, int]
    complete_before: bool
    stopped_because: str
    backup: list[str]
    method: str = "copy"
    """copy: rewritten into a new file (the original kept as .damaged); in_place: finished where it lies
    (finish.py), for lack of space; none: complete already"""

    def to_json(self) -> dict:
        return {"bag": str(self.bag), "files": self.files, "messages": self.messages, "counts": self.counts,
                "complete_before": self.complete_before, "stopped_because": self.stopped_because,
                "backup": self.backup, "method": self.method}


def recover(bag: Path | str, out: Path | str | None = None, force: bool = False) -> RecoverResult:
    """Rewrite the readable part of `bag` as a complete bag (in place, or into `out`)."""
    src = Path(bag)
    files = mcap_files(src)
    scans = [(f, scan_records(f)) for f in files]
    complete = all(s.complete for _, s in scans) and (src.is_file() or (src / md.FILENAME).is_file())
    if complete and not force and out is None:
        n = sum(len(s.messages) for _, s in scans)
        return RecoverResult(src, [str(f) for f in files], n, _counts(scans), True, "", [], "none")
    if out is None and src.is_dir() and _free_bytes(src) < sum(f.stat().st_size for f in files) + COPY_MARGIN:
        return recover_in_place(src, files)
    if all(s.header is None for _, s in scans):
        raise BagError(f"{src}: no readable MCAP header; this is not an MCAP file or it is empty")
    if out is None and src.is_file():
        out = src.with_name(src.stem + "-recovered")
    in_place = out is None
    dest = src if out is None else Path(out)
    build = dest.parent / f".{dest.name}.recover-tmp"
    if build.exists():
        shutil.rmtree(build)
    run_meta = {}
    for _, s in scans:
        for m in s.metadata:
            if m.name == RUN_METADATA:
                run_meta = dict(m.metadata)
    reasons = "; ".join(f"{f.name}: {s.error or 'ended without a footer'}" for f, s in scans if not s.complete)
    run_meta["recovered"] = reasons or "complete"
    file_name = files[0].name if in_place else None
    try:
        writer = BagWriter(build, run_metadata=run_meta, file_name=file_name)
        try:
            for _, s in scans:
                _copy(s, writer)
            meta = writer.close()
        except BaseException:
            if not writer.closed:
                writer.close()
            raise
    except OSError as e:
        shutil.rmtree(build, ignore_errors=True)
        if e.errno in STORAGE_ERRNOS and in_place and src.is_dir():
            return recover_in_place(src, files)  # the copy did not fit after all
        raise
    except BaseException:
        shutil.rmtree(build, ignore_errors=True)
        raise
    backup = []
    if in_place:
        for f in files:
            b = f.with_name(f.name + ".damaged")
            f.replace(b)
            backup.append(str(b))
        (build / writer.file_name).replace(dest / writer.file_name)
        meta.write(dest)
        shutil.rmtree(build)
    else:
        if dest.exists() and any(dest.iterdir()):
            shutil.rmtree(build)
            raise BagError(f"{dest} exists and is not empty; choose another --out")
        if dest.exists():
            dest.rmdir()
        file_path = build / writer.file_name
        target_name = f"{dest.name}_0.mcap"
        file_path.replace(build / target_name)
        meta.files[0].path = target_name
        meta.write(build)
        build.replace(dest)
    return RecoverResult(dest, [writer.file_name if in_place else f"{dest.name}_0.mcap"], meta.message_count,
                         meta.counts(), False, reasons, backup)


def recover_in_place(bag: Path, files: list[Path] | None = None) -> RecoverResult:
    """Finish each cut-off file of a bag directory where it lies (finish.py) and write metadata.yaml.

    For a disk without room for a copy. BagError if a file has no readable header or the
    summary does not fit either (free a few megabytes, or recover with --out onto another disk).
    """
    files = files if files is not None else mcap_files(bag)
    (bag / RESERVE_NAME).unlink(missing_ok=True)  # a dead recorder's space reserve: the room for the summary
    walks = [(f, finish.walk(f)) for f in files]
    for f, w in walks:
        if w.header is None:
            raise BagError(f"{f}: no readable MCAP header ({w.stopped_because or 'empty'}); "
                           f"this is not an MCAP file or it is empty")
    run_meta: dict[str, str] = {}
    for _, w in walks:
        for m in w.metadata:
            if m.name == RUN_METADATA:
                run_meta = dict(m.metadata)
    reasons = "; ".join(f"{f.name}: {w.stopped_because or 'ended without a footer'}" for f, w in walks
                        if not _has_footer(f))
    run_meta["recovered"] = (reasons or "complete") + " (finished in place: no room for a copy)"
    metas = [finish.bag_metadata(w, f.name, {f"qmlp.{k}": v for k, v in run_meta.items()}) for f, w in walks]
    whole = md.BagMetadata(topics=_merged_topics(metas), files=[m.files[0] for m in metas],
                           custom_data=metas[0].custom_data)
    final = [(RUN_METADATA, run_meta), (ROSBAG2_METADATA, {"serialized_metadata": whole.serialized()})]
    try:
        for f, w in walks:
            if not _has_footer(f):
                finish.finish_in_place(f, final, prefix=w)
        whole.write(bag)
    except OSError as e:
        if e.errno not in STORAGE_ERRNOS:
            raise
        raise BagError(f"{bag}: cannot finish the bag in place either ({e.strerror}): free a few megabytes on its "
                       f"disk, or recover it onto another disk with --out") from None
    return RecoverResult(bag, [f.name for f in files], whole.message_count, whole.counts(), False, reasons, [],
                         "in_place")


def _has_footer(path: Path) -> bool:
    with open(path, "rb") as s:
        if path.stat().st_size < 8:
            return False
        s.seek(-8, 2)
        return s.read(8) == finish.MAGIC


def _merged_topics(metas: list[md.BagMetadata]) -> list[md.TopicInfo]:
    out: dict[tuple[str, str], md.TopicInfo] = {}
    for m in metas:
        for t in m.topics:
            have = out.get((t.name, t.type))
            if have is None:
                out[(t.name, t.type)] = md.TopicInfo(t.name, t.type, t.offered_qos_profiles, t.type_description_hash,
                                                     t.message_count)
            else:
                have.message_count += t.message_count
    return list(out.values())


def _free_bytes(path: Path) -> int:
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def _copy(scan: ScanResult, writer: BagWriter) -> None:
    handles: dict[int, int] = {}
    for m in scan.messages:
        h = handles.get(m.channel_id)
        if h is None:
            ch = scan.channels.get(m.channel_id)
            if ch is None:
                continue  # a message whose channel record was lost cannot be decoded: skip it
            sch = scan.schemas.get(ch.schema_id)
            h = handles[m.channel_id] = writer.add_topic(
                ch.topic, sch.name if sch else "", qos_yaml.parse(ch.metadata.get("offered_qos_profiles")),
                type_hash=ch.metadata.get("topic_type_hash", ""), schema_text=sch.data.decode() if sch else "")
        writer.write(h, m.data, m.log_time, m.publish_time, m.sequence)
    for cid, ch in scan.channels.items():  # channels without messages still belong in the bag
        if cid not in handles:
            sch = scan.schemas.get(ch.schema_id)
            handles[cid] = writer.add_topic(ch.topic, sch.name if sch else "",
                                            qos_yaml.parse(ch.metadata.get("offered_qos_profiles")),
                                            type_hash=ch.metadata.get("topic_type_hash", ""),
                                            schema_text=sch.data.decode() if sch else "")


def _counts(scans: list[tuple[Path, ScanResult]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for _, s in scans:
        for m in s.messages:
            ch = s.channels.get(m.channel_id)
            if ch:
                out[ch.topic] = out.get(ch.topic, 0) + 1
    return out


__all__ = ["recover", "RecoverResult", "ROSBAG2_METADATA"]
