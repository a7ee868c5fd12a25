"""sim_bridge.cdr reads what rclpy reads: the same content from the bytes rclpy serializes, for messages of
every shape, and None (so that the caller falls back to rclpy) for bytes it does not read."""

from __future__ import annotations

import array

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from sim_bridge import cdr


def joint_state(rng, n_names: int, frame: str = "", lengths=None) -> JointState:
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = int(rng.integers(0, 2**31)), int(rng.integers(0, 10**9))
    m.header.frame_id = frame
    m.name = [f"{'j' * int(rng.integers(1, 9))}{i}" for i in range(n_names)]
    for field, n in zip(("position", "velocity", "effort"), lengths or (n_names,) * 3, strict=True):
        setattr(m, field, array.array("d", rng.normal(size=n).tobytes()))
    return m


def test_joint_states_of_every_shape_read_as_rclpy_writes_them():
    rng = np.random.default_rng(0)
    reader = cdr.JointStateReader()
    for trial in range(400):
        k = int(rng.integers(0, 12))
        lengths = None if rng.random() < 0.7 else tuple(int(x) for x in rng.integers(0, 4, size=3))
        m = joint_state(rng, k, "x" * int(rng.integers(0, 7)), lengths)
        got = reader.read(serialize_message(m))
        assert got is not None, trial
        assert got.stamp_ns == m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        assert got.name == list(m.name), trial
        assert got.frame_id == m.header.frame_id.encode(), trial
        assert got.position.tolist() == m.position.tolist() and got.velocity.tolist() == m.velocity.tolist(), trial


def test_joint_state_names_are_decoded_again_only_when_their_bytes_change():
    rng = np.random.default_rng(1)
    reader = cdr.JointStateReader()
    a, b = joint_state(rng, 5), joint_state(rng, 5)
    b.name = list(a.name)
    first, second = reader.read(serialize_message(a)), reader.read(serialize_message(b))
    assert first is not None and second is not None and second.name is first.name  # the cached list
    b.name = list(reversed(a.name))  # the same joints in another order: decoded afresh
    third = reader.read(serialize_message(b))
    assert third is not None and third.name == list(reversed(a.name)) and third.name is not first.name
    assert third.position.tolist() == b.position.tolist()


def test_commands_read_as_rclpy_writes_them():
    rng = np.random.default_rng(2)
    for trial in range(300):
        m = Float64MultiArray(data=array.array("d", rng.normal(size=int(rng.integers(0, 9))).tobytes()))
        n_dim = int(rng.integers(0, 3))
        m.layout.dim = [MultiArrayDimension(label="l" * int(rng.integers(0, 25)), size=i, stride=2 * i)
                        for i in range(n_dim)]
        m.layout.data_offset = int(rng.integers(0, 9))
        got = cdr.command(serialize_message(m))
        assert got is not None, trial
        label, data = got
        assert label == (m.layout.dim[0].label if n_dim else "") and data.tolist() == m.data.tolist(), trial
        data[:] = 0.0  # an array of its own, writable


def test_clock_and_bytes_not_read_here():
    m = Clock()
    m.clock.sec, m.clock.nanosec = 12, 500
    raw = serialize_message(m)
    assert cdr.clock_ns(raw) == 12_000_000_500
    big_endian = b"\x00\x00" + raw[2:]
    assert cdr.clock_ns(big_endian) is None and cdr.clock_ns(raw[:8]) is None
    js = serialize_message(joint_state(np.random.default_rng(3), 4))
    reader = cdr.JointStateReader()
    assert reader.read(b"\x00\x00" + js[2:]) is None
    for cut in (6, 20, 40, len(js) - 40):  # ends early: never a partial read
        assert reader.read(js[:cut]) is None, cut
    cmd = Float64MultiArray(data=[1.0, 2.0])
    cmd.layout.dim = [MultiArrayDimension(label="stamp_ns=7", size=2, stride=2)]
    raw = serialize_message(cmd)
    assert cdr.command(raw[:-8]) is None and cdr.command(b"\x00\x00" + raw[2:]) is None
    broken = bytearray(raw)
    broken[8:12] = (10_000).to_bytes(4, "little")  # a label longer than the message
    assert cdr.command(bytes(broken)) is None


@pytest.mark.parametrize("n", [0, 1, 9])
def test_joint_state_arrays_are_read_only_views(n):
    """The views are read-only: the builder gathers from them, nothing writes into a message's bytes."""
    got = cdr.JointStateReader().read(serialize_message(joint_state(np.random.default_rng(n), n)))
    assert got is not None and not got.position.flags.writeable
