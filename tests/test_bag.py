"""Bag writing, reading, metadata and recovery, without ROS processes (BagWriter fed directly).

Also: `qmlp bag info` reads the bag rosbag2 itself wrote, and our files carry the same kinds
of records, metadata records and channel metadata as that bag.
"""

from __future__ import annotations

import subprocess
from collections import Counter
from pathlib import Path

import pytest
import yaml
from mcap.records import Channel, Metadata, Schema
from mcap.stream_reader import StreamReader

from qmlp_ros.bag import metadata as md
from qmlp_ros.bag import qos_yaml
from qmlp_ros.bag.reader import BagError, iter_messages, read_run_metadata, read_summary, scan_records
from qmlp_ros.bag.recover import recover
from qmlp_ros.bag.schema import SEPARATOR, msg_dependencies, ros2msg_schema, type_hash
from qmlp_ros.bag.writer import BagWriter
from tests.ros_helpers import qmlp_cmd

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "reference" / "rosbag2-sample"
if not SAMPLE.is_dir():
    SAMPLE = Path("/work/shared/reference/rosbag2-sample")


def record_kinds(mcap_path: Path) -> dict:
    """What a file holds, by kind: record types, metadata record names/keys, channel metadata keys."""
    kinds, meta_keys, chan_keys, schema_enc, msg_enc = Counter(), {}, set(), set(), set()
    with open(mcap_path, "rb") as f:
        for r in StreamReader(f, skip_magic=False, emit_chunks=True).records:
            kinds[type(r).__name__] += 1
        f.seek(0)
        for r in StreamReader(f, skip_magic=False).records:  # chunks expanded
            if isinstance(r, Metadata):
                meta_keys.setdefault(r.name, set()).update(r.metadata)
            elif isinstance(r, Channel):
                chan_keys.update(r.metadata)
                msg_enc.add(r.message_encoding)
            elif isinstance(r, Schema):
                schema_enc.add(r.encoding)
    return {"records": set(kinds), "metadata": meta_keys, "channel_keys": chan_keys,
            "schema_encodings": schema_enc, "message_encodings": msg_enc}


def joint_state(k: int):
    from sensor_msgs.msg import JointState

    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = k, 1000 * k
    m.name = ["a", "b"]
    m.position = [float(k), k + 0.5]
    m.effort = [-float(k)]
    return m


def write_small_bag(bag_dir: Path, n: int = 200, close: bool = True, flush_every: int = 0) -> BagWriter:
    from rclpy.serialization import serialize_message

    from sim_bridge.topics import qos

    w = BagWriter(bag_dir, run_metadata={"env": "HalfCheetah-v5", "seed": 3})
    offers = [qos_yaml.profile_dict(qos("loop"))]
    obs = w.add_topic("/qmlp/observation", "sensor_msgs/msg/JointState", offers)
    step = w.add_topic("/qmlp/step", "sensor_msgs/msg/JointState", offers)
    t0 = 1_700_000_000_000_000_000
    for k in range(n):
        data = serialize_message(joint_state(k))
        w.write(obs, data, t0 + k * 1_000_000, sequence=k + 1)
        w.write(step, data, t0 + k * 1_000_000 + 500, sequence=k + 1)
        if flush_every and (k + 1) % flush_every == 0:
            w.flush()
    if close:
        w.close()
    return w


def test_schema_has_full_definitions_with_dependencies():
    text = ros2msg_schema("sensor_msgs/msg/JointState")
    assert text.startswith(Path(__import__("sys").prefix, "share/sensor_msgs/msg/JointState.msg").read_text())
    assert f"{SEPARATOR}\nMSG: std_msgs/Header\n" in text
    assert f"{SEPARATOR}\nMSG: builtin_interfaces/Time\n" in text
    assert text.count("MSG: builtin_interfaces/Time") == 1
    assert msg_dependencies("float64[3] a\nstring<=5 b\nFoo[<=2] c\n# x/y z\nint32 K=1\n", "pkg") == ["pkg/Foo"]
    assert type_hash("std_msgs/msg/String").startswith("RIHS01_")


def test_written_bag_reads_back_and_agrees_with_metadata_yaml(tmp_path):
    bag = tmp_path / "b1"
    write_small_bag(bag)
    s = read_summary(bag)
    assert s.profile == "ros2"
    assert s.counts() == {"/qmlp/observation": 200, "/qmlp/step": 200}
    msgs = list(iter_messages(bag, topics=["/qmlp/step"]))
    assert [m.msg.position for m in msgs] == [[float(k), k + 0.5] for k in range(200)]
    assert msgs[7].msg.header.stamp.sec == 7 and msgs[7].sequence == 8
    meta = md.load(bag)
    assert meta.version == 8 and meta.counts() == s.counts() and meta.message_count == 400
    assert meta.starting_time_ns == s.start_ns and meta.duration_ns == s.end_ns - s.start_ns
    assert meta.files[0].path == "b1_0.mcap" and (bag / "b1_0.mcap").is_file()
    raw = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert isinstance(raw["topics_with_message_count"][0]["topic_metadata"]["offered_qos_profiles"], str)
    # the in-file rosbag2 record says the same, with the same version
    final = md.loads_serialized(s.metadata["rosbag2"][-1]["serialized_metadata"])
    assert final.version == 8 and final.counts() == meta.counts()
    assert read_run_metadata(bag) == {"env": "HalfCheetah-v5", "seed": 3}


def test_our_records_match_rosbag2_sample(tmp_path):
    sample = record_kinds(next(SAMPLE.glob("*.mcap")))
    write_small_bag(tmp_path / "b2")
    ours = record_kinds(tmp_path / "b2" / "b2_0.mcap")
    assert sample["records"] <= ours["records"], sample["records"] - ours["records"]
    assert ours["channel_keys"] == sample["channel_keys"] == {"offered_qos_profiles", "topic_type_hash"}
    assert ours["metadata"]["rosbag2"] == sample["metadata"]["rosbag2"] == {"serialized_metadata"}
    assert ours["schema_encodings"] == sample["schema_encodings"] == {"ros2msg"}
    assert ours["message_encodings"] == sample["message_encodings"] == {"cdr"}
    ours_yaml = yaml.safe_load((tmp_path / "b2" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    sample_yaml = yaml.safe_load((SAMPLE / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert set(ours_yaml) == set(sample_yaml) and ours_yaml["version"] == sample_yaml["version"]
    t_ours, t_sample = (y["topics_with_message_count"][0]["topic_metadata"] for y in (ours_yaml, sample_yaml))
    assert set(t_ours) == set(t_sample)
    assert set(qos_yaml.parse(t_ours["offered_qos_profiles"])[0]) == set(
        qos_yaml.parse(t_sample["offered_qos_profiles"])[0])


def test_bag_info_reads_rosbag2_sample():
    out = subprocess.run(qmlp_cmd("bag", "info", str(SAMPLE)), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "messages: 10" in out.stdout
    for topic, typ, n in [("/test_topic1", "test_msgs/msg/Strings", 1),
                          ("/test_service1/_service_event", "test_msgs/srv/BasicTypes_Event", 4),
                          ("/events/write_split", "rosbag2_interfaces/msg/WriteSplitEvent", 0)]:
        line = next(ln for ln in out.stdout.splitlines() if ln.startswith(topic + " "))
        assert typ in line and line.split()[2] == str(n)
    s = read_summary(SAMPLE)
    assert s.counts() == md.load(SAMPLE).counts()


@pytest.mark.parametrize("cut", [0.5, 0.9, 0.999])
def test_recover_truncated_file(tmp_path, cut):
    bag = tmp_path / "killed"
    w = write_small_bag(bag, n=1000, close=False, flush_every=100)  # as if SIGKILLed after the 10th flush
    w.flush()
    path = bag / "killed_0.mcap"
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(int(size * cut))
    assert not (bag / "metadata.yaml").exists()
    with pytest.raises(BagError, match="recover"):
        read_summary(bag)
    scan = scan_records(path)
    res = recover(bag)
    assert res.messages == len(scan.messages) > 0 and not res.complete_before
    s = read_summary(bag)
    assert s.message_count == res.messages == md.load(bag).message_count
    # whole flushed chunks survive: at 50 % of the file at least 40 % of the messages
    assert res.messages >= int(2000 * cut) - 2 * 200 - 1
    steps = [m.msg.position[0] for m in iter_messages(bag, topics=["/qmlp/step"])]
    assert steps == [float(k) for k in range(len(steps))]  # a prefix, nothing invented
    assert read_run_metadata(bag)["env"] == "HalfCheetah-v5"
    assert (bag / "killed_0.mcap.damaged").is_file()
    assert recover(bag).complete_before  # a second run finds nothing to do


def test_recover_cli_reports_count(tmp_path):
    bag = tmp_path / "k2"
    w = write_small_bag(bag, n=300, close=False, flush_every=50)
    w.flush()
    out = subprocess.run(qmlp_cmd("bag", "recover", str(bag)), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "recovered 600 messages" in out.stdout
    info = subprocess.run(qmlp_cmd("bag", "info", str(bag), "--json"), capture_output=True, text=True, timeout=60)
    assert '"message_count": 600' in info.stdout
