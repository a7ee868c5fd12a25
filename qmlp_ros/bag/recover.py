"""`qmlp bag recover`: rebuild a bag whose recorder was killed (no summary, no metadata.yaml).

The damaged file is read front to back as far as it is intact (reader.scan_records): every
chunk the recorder flushed before the kill is whole, so everything older than the flush
period is kept. The readable schemas, channels (with their QoS and type hash metadata),
messages and the last `qmlp_run` record are written to a complete file under the same name;
metadata.yaml is written; the damaged file stays beside it as `<name>.damaged`.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from . import metadata as md
from . import qos_yaml
from .reader import BagError, ScanResult, mcap_files, scan_records
from .writer import ROSBAG2_METADATA, RUN_METADATA, BagWriter


@dataclass
class RecoverResult:
    bag: Path
    files: list[str]
    messages: int
    counts: dict[str, int]
    complete_before: bool
    stopped_because: str
    backup: list[str]

    def to_json(self) -> dict:
        return {"bag": str(self.bag), "files": self.files, "messages": self.messages, "counts": self.counts,
                "complete_before": self.complete_before, "stopped_because": self.stopped_because,
                "backup": self.backup}


def recover(bag: Path | str, out: Path | str | None = None, force: bool = False) -> RecoverResult:
    """Rewrite the readable part of `bag` as a complete bag (in place, or into `out`)."""
    src = Path(bag)
    files = mcap_files(src)
    scans = [(f, scan_records(f)) for f in files]
    complete = all(s.complete for _, s in scans) and (src.is_file() or (src / md.FILENAME).is_file())
    if complete and not force and out is None:
        n = sum(len(s.messages) for _, s in scans)
        return RecoverResult(src, [str(f) for f in files], n, _counts(scans), True, "", [])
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
    writer = BagWriter(build, run_metadata=run_meta, file_name=file_name)
    try:
        for _, s in scans:
            _copy(s, writer)
        meta = writer.close()
    except BaseException:
        if not writer.closed:
            writer.close()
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
