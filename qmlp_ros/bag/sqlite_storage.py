"""rosbag2's sqlite3 storage, read with Python's own sqlite3: the `.db3` files of `ros2 bag record` on Humble.

A sqlite3 bag is a directory with `metadata.yaml` (`storage_identifier: sqlite3`) and one or more
`.db3` files, or a single `.db3` file. What is read from each file (rosbag2_storage_default_plugins,
sqlite_storage; schema versions 1 to 4; older files lack the later columns and tables):

| table                 | columns read                                                        | since |
|-----------------------|---------------------------------------------------------------------|-------|
| `topics`              | id, name, type, serialization_format                                | 1     |
|                       | offered_qos_profiles (a YAML string, as in metadata.yaml v4-8)       | 2     |
|                       | type_description_hash (RIHS01_...)                                   | 4     |
| `messages`            | topic_id, timestamp (reception, ns since the epoch), data (CDR)     | 1     |
| `schema`              | schema_version, ros_distro                                          | 3     |
| `metadata`            | metadata (the bag's serialized metadata, YAML)                      | 3     |
| `message_definitions` | topic_type, encoding (`ros2msg`/`ros2idl`), encoded_message_definition | 4  |

Messages are decoded with mcap_ros2's CDR decoder from the file's own `ros2msg` definition, or,
where the file has none (schema < 4, or an IDL definition), from the .msg files installed here
(qmlp_ros.bag.schema). sqlite3 storage keeps no publish time or sequence number: `publish_time`
is the reception time and `sequence` 0. Run metadata comes from metadata.yaml's `custom_data`
(`qmlp.<key>`, as our recorder writes it), when the bag kept it.

Files are opened read-only (`mode=ro`); nothing here writes to a bag.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from . import metadata as md
from . import qos_yaml, schema

MAGIC = b"SQLite format 3\x00"
SUFFIX = ".db3"
RUN_PREFIX = "qmlp."
"""custom_data keys of our run metadata in metadata.yaml (writer.BagWriter.metadata)"""


def is_sqlite_file(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


def _connect(path: Path):
    from .reader import BagError

    try:
        con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    except sqlite3.DatabaseError as e:
        raise BagError(f"{path}: not a readable sqlite3 database ({e})") from None
    if not {"topics", "messages"} <= tables:
        con.close()
        raise BagError(f"{path}: a sqlite3 database without rosbag2's `topics` and `messages` tables; "
                       "not a rosbag2 bag")
    return con, tables


def _columns(con, table: str) -> set[str]:
    return {r[1] for r in con.execute(f"PRAGMA table_info({table})")}


def _topics(con) -> dict[int, dict[str, Any]]:
    """Topic rows by id: name, type, serialization_format, offered_qos_profiles, type_description_hash."""
    have = _columns(con, "topics")
    cols = ["id", "name", "type", "serialization_format"] + [
        c for c in ("offered_qos_profiles", "type_description_hash") if c in have]
    rows = con.execute(f"SELECT {', '.join(cols)} FROM topics ORDER BY id").fetchall()
    return {r[0]: dict(zip(cols, r, strict=True)) for r in rows}


def _definitions(con, tables: set[str]) -> dict[str, str]:
    """ros2msg definitions by type name (schema version 4); {} where the file has none."""
    if "message_definitions" not in tables:
        return {}
    rows = con.execute("SELECT topic_type, encoding, encoded_message_definition FROM message_definitions")
    return {t: text for t, enc, text in rows if enc == "ros2msg" and text}


def _schema_row(con, tables: set[str]) -> tuple[int | None, str]:
    if "schema" not in tables:
        return None, ""
    row = con.execute("SELECT schema_version, ros_distro FROM schema").fetchone()
    return (int(row[0]), str(row[1] or "")) if row else (None, "")


def read_summary(bag: Path, files: list[Path], meta: md.BagMetadata | None):
    """A BagSummary of a sqlite3 bag: counts and times from the `messages` table, not metadata.yaml."""
    from .reader import BagSummary, TopicSummary

    topics: dict[tuple[str, str], TopicSummary] = {}
    records: dict[str, list[dict[str, str]]] = {}
    total, start, end, versions = 0, None, None, set()
    for f in files:
        con, tables = _connect(f)
        try:
            version, distro = _schema_row(con, tables)
            versions.add(f"schema {version if version is not None else '1-2'}"
                         + (f", ros_distro {distro}" if distro else ""))
            counts = {tid: (n, lo, hi) for tid, n, lo, hi in con.execute(
                "SELECT topic_id, COUNT(*), MIN(timestamp), MAX(timestamp) FROM messages GROUP BY topic_id")}
            for tid, row in _topics(con).items():
                key = (row["name"], row["type"])
                ts = topics.get(key)
                if ts is None:
                    ts = topics[key] = TopicSummary(
                        row["name"], row["type"], 0, row["serialization_format"],
                        qos_yaml.parse(row.get("offered_qos_profiles")), row.get("type_description_hash", "") or "",
                        "ros2msg")
                n, lo, hi = counts.get(tid, (0, None, None))
                ts.message_count += n
                total += n
                if n:
                    start = lo if start is None else min(start, lo)
                    end = hi if end is None else max(end, hi)
            if "metadata" in tables:
                for (text,) in con.execute("SELECT metadata FROM metadata ORDER BY id"):
                    records.setdefault("rosbag2", []).append({"serialized_metadata": text})
        except sqlite3.DatabaseError as e:
            from .reader import BagError

            raise BagError(f"{f}: the sqlite3 bag cannot be read ({e})") from None
        finally:
            con.close()
    run = {k[len(RUN_PREFIX):]: v for k, v in (meta.custom_data if meta else {}).items() if k.startswith(RUN_PREFIX)}
    if run:
        from .writer import RUN_METADATA

        records[RUN_METADATA] = [run]
    return BagSummary(Path(bag), files, "", "; ".join(sorted(versions)), total, start or 0, end or 0,
                      sorted(topics.values(), key=lambda t: t.name), 0, records, set(), storage="sqlite3")


def iter_messages(files: list[Path], topics: list[str] | None = None, decode: bool = True) -> Iterator:
    """Messages of a sqlite3 bag in reception-time order per file (ties in insertion order)."""
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory

    from .reader import BagError, BagMessage

    factory = DecoderFactory()
    decoders: dict[str, Any] = {}
    for f in files:
        con, tables = _connect(f)
        try:
            rows = _topics(con)
            defs = _definitions(con, tables) if decode else {}
            wanted = [tid for tid, r in rows.items() if topics is None or r["name"] in topics]
            if not wanted:
                continue
            marks = ",".join("?" * len(wanted))
            cur = con.execute(f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({marks}) "
                              "ORDER BY timestamp, id", wanted)
            for tid, stamp, data in cur:
                row = rows[tid]
                payload: Any = bytes(data)
                if decode:
                    fn = decoders.get(row["type"])
                    if fn is None:
                        text = defs.get(row["type"])
                        if text is None:
                            try:
                                text = schema.ros2msg_schema(row["type"])
                            except schema.SchemaError as e:
                                raise BagError(f"{f}: topic {row['name']}: the bag holds no definition of "
                                               f"{row['type']} and none is installed ({e})") from None
                        if row["serialization_format"] != "cdr":
                            raise BagError(f"{f}: topic {row['name']} is serialized as "
                                           f"{row['serialization_format']!r}; only cdr is read")
                        sch = Schema(id=len(decoders) + 1, name=row["type"], encoding="ros2msg", data=text.encode())
                        fn = factory.decoder_for("cdr", sch)
                        if fn is None:
                            raise BagError(f"{f}: topic {row['name']}: no CDR decoder for {row['type']}")
                        decoders[row["type"]] = fn
                    payload = fn(payload)
                yield BagMessage(row["name"], row["type"], int(stamp), int(stamp), 0, payload)
        except sqlite3.DatabaseError as e:
            raise BagError(f"{f}: the sqlite3 bag cannot be read ({e})") from None
        finally:
            con.close()
