"""`metadata.yaml`: rosbag2's description of a bag, written and read here.

This project writes **version 8**, the version of the rosbag2 sample bag of the Jazzy branch,
where each topic's `offered_qos_profiles` is one YAML string (see qos_yaml.py). Jazzy's
reader chooses how to parse QoS by the `version` field (rosbag2_storage/yaml.hpp, jazzy),
and its MCAP plugin parses the channels' `offered_qos_profiles` by the version in the
file's `rosbag2` metadata record; both say 8 here, so the three agree.

Fields (all required by Jazzy's reader for version 8):

| key                        | value                                                        |
|----------------------------|--------------------------------------------------------------|
| version                    | 8                                                            |
| storage_identifier         | mcap                                                         |
| duration.nanoseconds       | last minus first message log time                            |
| starting_time.nanoseconds_since_epoch | first log time (int64 max when there is none)     |
| message_count              | messages in the bag                                          |
| topics_with_message_count  | per topic: name, type, serialization_format (cdr), offered_qos_profiles, type_description_hash; message_count |
| compression_format/_mode   | "" (chunks are not compressed)                               |
| relative_file_paths, files | the .mcap file(s), with start, duration and count each       |
| custom_data                | string map: this project's run metadata, or ~                |
| ros_distro                 | jazzy                                                        |

`load()` reads versions 4 to 9 (9 holds QoS as a list; both come back as lists of maps).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from . import qos_yaml

VERSION = 8
FILENAME = "metadata.yaml"
NO_TIME = 9_223_372_036_854_775_807  # rosbag2's starting_time of a bag without messages
ROS_DISTRO = "jazzy"


@dataclass
class TopicInfo:
    name: str
    type: str
    """pkg/msg/Type"""
    offered_qos_profiles: list[dict[str, Any]] = field(default_factory=list)
    type_description_hash: str = ""
    message_count: int = 0
    serialization_format: str = "cdr"


@dataclass
class FileInfo:
    path: str
    """relative to the bag directory"""
    starting_time_ns: int
    duration_ns: int
    message_count: int


@dataclass
class BagMetadata:
    topics: list[TopicInfo]
    files: list[FileInfo]
    custom_data: dict[str, str] = field(default_factory=dict)
    version: int = VERSION
    storage_identifier: str = "mcap"
    ros_distro: str = ROS_DISTRO

    @property
    def message_count(self) -> int:
        return sum(f.message_count for f in self.files)

    @property
    def starting_time_ns(self) -> int:
        return min((f.starting_time_ns for f in self.files if f.message_count), default=NO_TIME)

    @property
    def duration_ns(self) -> int:
        if not any(f.message_count for f in self.files):
            return 0
        end = max(f.starting_time_ns + f.duration_ns for f in self.files if f.message_count)
        return end - self.starting_time_ns

    def counts(self) -> dict[str, int]:
        return {t.name: t.message_count for t in self.topics}

    # --- writing ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The `rosbag2_bagfile_information` map, in rosbag2's key order."""
        return {
            "version": VERSION,
            "storage_identifier": self.storage_identifier,
            "duration": {"nanoseconds": self.duration_ns},
            "starting_time": {"nanoseconds_since_epoch": self.starting_time_ns},
            "message_count": self.message_count,
            "topics_with_message_count": [
                {"topic_metadata": {
                    "name": t.name,
                    "type": t.type,
                    "serialization_format": t.serialization_format,
                    "offered_qos_profiles": qos_yaml.dump(t.offered_qos_profiles),
                    "type_description_hash": t.type_description_hash,
                }, "message_count": t.message_count}
                for t in self.topics
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [f.path for f in self.files],
            "files": [
                {"path": f.path, "starting_time": {"nanoseconds_since_epoch": f.starting_time_ns if f.message_count
                                                   else NO_TIME},
                 "duration": {"nanoseconds": f.duration_ns}, "message_count": f.message_count}
                for f in self.files
            ],
            "custom_data": {k: str(v) for k, v in self.custom_data.items()} or None,
            "ros_distro": self.ros_distro,
        }

    def serialized(self) -> str:
        """The text of the MCAP `rosbag2` metadata record's `serialized_metadata` (no top key)."""
        return _dump(self.to_dict())

    def write(self, bag_dir: Path) -> Path:
        """Write `metadata.yaml` atomically (a reader never sees half a file)."""
        path = Path(bag_dir) / FILENAME
        tmp = path.with_suffix(".yaml.tmp")
        tmp.write_text(_dump({"rosbag2_bagfile_information": self.to_dict()}) + "\n")
        tmp.replace(path)
        return path


def _dump(obj: Any) -> str:
    # width: never fold long strings (the QoS strings); yaml-cpp reads either, people read this better
    return yaml.safe_dump(obj, sort_keys=False, default_flow_style=False, width=1 << 30).rstrip("\n")


# --- reading -----------------------------------------------------------------------------
class MetadataError(ValueError):
    """metadata.yaml is missing, unreadable or not rosbag2's format."""


def parse(info: dict[str, Any], source: str = "metadata") -> BagMetadata:
    """A BagMetadata from a `rosbag2_bagfile_information` map (versions 4-9)."""
    try:
        version = int(info["version"])
        topics = []
        for entry in info.get("topics_with_message_count") or []:
            tm = entry["topic_metadata"]
            topics.append(TopicInfo(
                name=tm["name"], type=tm["type"], serialization_format=tm.get("serialization_format", "cdr"),
                offered_qos_profiles=qos_yaml.parse(tm.get("offered_qos_profiles")) if version >= 4 else [],
                type_description_hash=tm.get("type_description_hash", "") or "",
                message_count=int(entry.get("message_count", 0))))
        files = [FileInfo(path=f["path"], starting_time_ns=int(f["starting_time"]["nanoseconds_since_epoch"]),
                          duration_ns=int(f["duration"]["nanoseconds"]), message_count=int(f["message_count"]))
                 for f in info.get("files") or []]
        if not files:  # versions < 5 list only paths
            files = [FileInfo(path=p, starting_time_ns=int(info["starting_time"]["nanoseconds_since_epoch"]),
                              duration_ns=int(info["duration"]["nanoseconds"]), message_count=0)
                     for p in info.get("relative_file_paths") or []]
        return BagMetadata(topics=topics, files=files, custom_data=dict(info.get("custom_data") or {}),
                           version=version, storage_identifier=info.get("storage_identifier", ""),
                           ros_distro=info.get("ros_distro", "") or "")
    except (KeyError, TypeError, ValueError) as e:
        raise MetadataError(f"{source}: not rosbag2 bag metadata ({type(e).__name__}: {e}); "
                            f"expected the keys of rosbag2_storage/yaml.hpp") from None


def load(bag_dir: Path) -> BagMetadata:
    """Read `<bag_dir>/metadata.yaml`."""
    path = Path(bag_dir) / FILENAME
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise MetadataError(f"cannot read {path}: {e}") from None
    if not isinstance(doc, dict) or "rosbag2_bagfile_information" not in doc:
        raise MetadataError(f"{path}: expected a top-level key rosbag2_bagfile_information")
    return parse(doc["rosbag2_bagfile_information"], str(path))


def loads_serialized(text: str) -> BagMetadata:
    """Parse the `serialized_metadata` of an MCAP `rosbag2` metadata record."""
    return parse(yaml.safe_load(text), "rosbag2 metadata record")
