"""Bags: rosbag2-compatible MCAP recordings of the loop, written, read back and repaired here.

A bag is a directory, as rosbag2 makes it (compared record by record with the bag rosbag2
itself wrote, `shared/reference/rosbag2-sample/`):

| file                 | what                                                                 |
|----------------------|----------------------------------------------------------------------|
| `metadata.yaml`      | `rosbag2_bagfile_information`, version 8 (see metadata.py)           |
| `<dir name>_0.mcap`  | one MCAP file, profile `ros2`                                        |

Records of the MCAP file, in file order:

| record                  | content                                                               |
|-------------------------|-----------------------------------------------------------------------|
| Header                  | profile `ros2`, library `qmlp-ros <version>`                          |
| Metadata `rosbag2`      | `serialized_metadata`: the bag's metadata at open (empty topic list)  |
| Metadata `qmlp_run`     | run metadata known at start (`--meta`, version, git revision)         |
| Chunks (uncompressed)   | Schema (`pkg/msg/Type`, `ros2msg`, full text with dependencies),      |
|                         | Channel (`cdr`, metadata `offered_qos_profiles`, `topic_type_hash`),  |
|                         | Message (log_time = reception, publish_time = source stamp,           |
|                         | sequence = publisher's sequence number); each followed by MessageIndex |
| Metadata `qmlp_run`     | at close: the same plus what the latched topics said, and counts      |
| Metadata `rosbag2`      | at close: the final serialized metadata (what rosbag2 reads)          |
| Summary                 | schemas, channels, Statistics, ChunkIndex, MetadataIndex, offsets     |

A chunk is closed at least every `flush_period` (0.5 s by default), so a recorder killed
with SIGKILL leaves every message older than that readable: `qmlp bag recover` rewrites
such a file with its summary and metadata.yaml.

Reading (reader.py) also takes rosbag2's other storage, sqlite3 (`.db3` files, Humble's
default; sqlite_storage.py), by metadata.yaml's `storage_identifier`.
"""
