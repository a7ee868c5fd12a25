"""BagWriter: one rosbag2-compatible bag directory (metadata.yaml + one .mcap), written live.

Used by the recorder (messages arrive as CDR bytes from raw subscriptions) and by
`qmlp bag recover` (messages copied from a damaged file). The record layout is in
qmlp_ros/bag/__init__.py.

    writer = BagWriter(bag_dir, run_metadata={"env": "HalfCheetah-v5"})
    ch = writer.add_topic("/qmlp/step", "sensor_msgs/msg/JointState", offered_qos)
    writer.write(ch, data, log_time_ns, publish_time_ns, sequence)
    writer.flush()      # at least every flush period: bounds what a SIGKILL loses
    writer.close()      # summary, final metadata records, metadata.yaml
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from . import qos_yaml, schema
from .metadata import BagMetadata, FileInfo, TopicInfo

PROFILE = "ros2"
RUN_METADATA = "qmlp_run"
"""Name of the MCAP metadata record with the run's description (string values, JSON where nested)."""
ROSBAG2_METADATA = "rosbag2"
CHUNK_SIZE = 1 << 20


class BagExistsError(FileExistsError):
    """The output bag directory exists and is not empty."""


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
        self._stream = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._mcap = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.NONE)
        self._mcap.start(profile=PROFILE, library=library or _library())
        self._schemas: dict[str, int] = {}
        self._channels: list[_Channel] = []
        self.run_metadata: dict[str, str] = {k: _as_str(v) for k, v in (run_metadata or {}).items()}
        self.closed = False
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
        """Append one serialized (CDR) message; times in ns since the epoch."""
        ch = self._channels[channel]
        self._mcap.add_message(ch.id, log_time, data, publish_time or log_time, sequence & 0xFFFFFFFF)
        info = ch.info
        if info.message_count == 0:
            ch.first_ns = log_time
        else:
            ch.first_ns = min(ch.first_ns, log_time)
        ch.last_ns = max(ch.last_ns, log_time)
        info.message_count += 1

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS (a SIGKILL keeps it)."""
        self._mcap.flush()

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
        """Finish the file (final metadata records, summary) and write metadata.yaml."""
        if self.closed:
            return self.metadata()
        self.closed = True
        meta = self.metadata()
        self._mcap.add_metadata(RUN_METADATA, dict(self.run_metadata))
        self._mcap.add_metadata(ROSBAG2_METADATA, {"serialized_metadata": meta.serialized()})
        self._mcap.finish()
        self._stream.close()
        meta.write(self.dir)
        return meta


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
