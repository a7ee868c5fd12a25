"""The bag writer on a full disk, and finishing a cut-off file in place (no ROS).

- The writer on a small tmpfs (ENOSPC) and under RLIMIT_FSIZE (EFBIG): StorageError names the
  bag, the file is cut back to the last whole flush, the space reserve is freed, and `qmlp bag
  recover` gives back exactly the messages the error said were whole, decoded by mcap's own
  reader and counted by rosbags; on the full tmpfs it finishes the file in place.
- finish.py against every kind of cut: a file cut at any offset (inside a chunk, inside its
  message indexes, between records) is finished with exactly the whole chunks before the cut.
"""

from __future__ import annotations

import errno
import json
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from qmlp_ros.bag import finish
from qmlp_ros.bag.reader import BagError, read_summary
from qmlp_ros.bag.recover import recover
from qmlp_ros.bag.writer import RESERVE_NAME, BagWriter
from tests.disk_helpers import fsize_limit, small_fs
from tests.ros_helpers import qmlp_cmd

# Writes JointState messages (position[0] = sequence number) until the file system refuses,
# flushing every 40, and prints what StorageError said: the writer as the recorder uses it.
FILL = r"""
import json, sys
from pathlib import Path
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from qmlp_ros.bag.writer import BagWriter, StorageError
w = BagWriter(Path(sys.argv[1]))
ch = w.add_topic("/qmlp/step", "sensor_msgs/msg/JointState")
n = 0
try:
    while n < 10**6:
        w.write(ch, serialize_message(JointState(position=[float(n)] * 12)), 10**9 + n, 0, n)
        n += 1
        if n % 40 == 0:
            w.flush()
    print(json.dumps({"error": None}))
except StorageError as e:
    print(json.dumps({"error": str(e), "errno": e.errno, "durable": e.durable.messages, "written": n,
                      "size": (Path(sys.argv[1]) / w.file_name).stat().st_size}))
"""


def decoded_sequence(bag: Path, topic: str = "/qmlp/step") -> list[int]:
    """position[0] of every message of `topic`, read with mcap's reader and mcap_ros2's decoder (not ours)."""
    out = []
    for f in sorted(bag.glob("*.mcap")):
        with open(f, "rb") as s:
            reader = make_reader(s, decoder_factories=[DecoderFactory()])
            assert reader.get_summary() is not None, f"{f} has no summary"
            out += [int(m.position[0]) for _, _, _, m in
                    reader.iter_decoded_messages(topics=[topic], log_time_order=True)]
    return out


def rosbags_count(bag: Path) -> int:
    """Messages as rosbags (an independent reader of metadata.yaml and MCAP) counts them."""
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as r:
        return sum(1 for _ in r.messages())


@pytest.mark.timeout(120)
@pytest.mark.parametrize("how", ["tmpfs", "fsize"])
def test_a_full_disk_stops_the_writer_with_its_reason_and_recover_gives_back_every_whole_message(how, tmp_path):
    with small_fs(tmp_path, 384 << 10) as mnt:
        if how == "tmpfs":
            if mnt is None:
                pytest.skip("mounting a tmpfs is not allowed here (the fsize case covers the writer)")
            bag, limit = mnt / "bag", None
        else:
            bag, limit = tmp_path / "bag", fsize_limit(300 << 10)
        r = subprocess.run([sys.executable, "-c", FILL, str(bag)], capture_output=True, text=True, timeout=90,
                           preexec_fn=limit)
        assert r.returncode == 0, r.stdout + r.stderr  # an expected error, not a crash
        res = json.loads(r.stdout)
        want = {"tmpfs": (errno.ENOSPC, "no space left on device"), "fsize": (errno.EFBIG, "file size limit")}[how]
        assert res["errno"] == want[0] and res["error"].startswith(want[1]) and str(bag) in res["error"], res
        assert 0 < res["durable"] <= res["written"] and res["durable"] % 40 == 0, "whole flushes only"
        assert not (bag / RESERVE_NAME).exists(), "the reserve is given back for the summary"
        with pytest.raises(BagError, match="recover"):
            read_summary(bag)

        rec = subprocess.run(qmlp_cmd("bag", "recover", str(bag), "--json"), capture_output=True, text=True,
                             timeout=60)
        assert rec.returncode == 0, rec.stdout + rec.stderr
        out = json.loads(rec.stdout)
        # on the full tmpfs there is no room for a copy: finished in place
        assert out["method"] == ("in_place" if how == "tmpfs" else "copy"), out
        assert out["messages"] == res["durable"]
        assert decoded_sequence(bag) == list(range(res["durable"])), "every whole message, in order, no hole"
        assert rosbags_count(bag) == res["durable"]
        assert read_summary(bag).counts() == {"/qmlp/step": res["durable"]}


def write_bag(path: Path, n: int, flush_every: int) -> list[int]:
    """A finished two-topic bag; returns the file offsets after each flush (chunk and message indexes whole)."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    w = BagWriter(path)
    a = w.add_topic("/a", "sensor_msgs/msg/JointState")
    b = w.add_topic("/b", "std_msgs/msg/String")
    ends = []
    for i in range(n):
        w.write(a, serialize_message(JointState(position=[float(i)])), 10**9 + 2 * i)
        if i % 3 == 0:
            w.write(b, serialize_message(String(data=f"{i}")), 10**9 + 2 * i + 1)
        if (i + 1) % flush_every == 0:
            w.flush()
            ends.append(w._stream.pos)
    w.close()
    return ends


@pytest.mark.timeout(120)
def test_finish_in_place_keeps_exactly_the_whole_chunks_before_any_cut(tmp_path):
    src = tmp_path / "src"
    flush_ends = write_bag(src, 200, 20)  # 10 chunks of 20 /a messages (and 7 of /b) each
    full = src / "src_0.mcap"
    data = full.read_bytes()
    chunk_ends = [c.chunk_start_offset + c.chunk_length for c in finish.walk(full).chunk_indexes]
    assert len(chunk_ends) == 10
    # cuts around every boundary: inside a chunk, right after one, inside its message indexes, between flushes
    cuts = sorted({e + d for e in chunk_ends + flush_ends for d in (-1, 0, 1, 7)} | {100, len(data) - 10})
    for i, cut in enumerate(c for c in cuts if c < len(data)):
        bag = tmp_path / f"cut{cut}"
        bag.mkdir()
        f = bag / "cut_0.mcap"
        f.write_bytes(data[:cut])
        if i % 2:
            assert recover(bag).messages >= 0  # recover's choice (a copy: this disk has room)
        else:
            finish.finish_in_place(f)  # the in-place finish itself
        whole = sum(1 for e in chunk_ends if e <= cut)  # a chunk with its message indexes cut off is still whole
        assert decoded_sequence(bag, "/a") == list(range(20 * whole)), f"cut at {cut}"
        assert read_summary(bag).counts().get("/a", 0) == 20 * whole


def test_recover_in_place_without_room_is_chosen_by_free_space(tmp_path, monkeypatch):
    """With less free space than the file, recover finishes in place; with room, it copies (and keeps .damaged)."""
    import qmlp_ros.bag.recover as rec

    for room, method in ((False, "in_place"), (True, "copy")):
        bag = tmp_path / f"bag-{method}"
        write_bag(bag, 100, 10)
        f = bag / f"{bag.name}_0.mcap"
        f.write_bytes(f.read_bytes()[:-300])  # cut into the summary
        (bag / "metadata.yaml").unlink()
        # the free space the decision reads, and only that: the file system itself is untouched
        monkeypatch.setattr(rec, "_free_bytes", (lambda _p: 1 << 40) if room else (lambda _p: 0))
        out = rec.recover(bag)
        assert out.method == method and out.messages == 100 + 34, out
        assert (f.with_name(f.name + ".damaged").exists()) == room
        assert decoded_sequence(bag, "/a") == list(range(100))
