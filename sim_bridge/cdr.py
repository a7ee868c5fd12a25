"""The robot loop's hot messages read straight from their CDR bytes (no ROS here: plain struct and numpy).

rclpy turns every message it takes into Python objects (each field, each joint name a str), which
costs ~15-45 us per message on the 2-core dev machine; the robot interface's loop takes three per
step on its critical path (/clock and /joint_states in the policy node, the command in the
bridge). Taking them raw (`create_subscription(..., raw=True)`: the serialized bytes) and reading
only the fields used costs a few us, and /joint_states' names are decoded only when their bytes
change (a driver sends the same names every time).

The format is the one every ROS 2 rmw writes: a 4-byte encapsulation header, then plain CDR
(XCDR1), each primitive aligned to its size relative to the byte after the header; a string is a
uint32 length counting its NUL, its bytes and the NUL; a sequence a uint32 count, then its
elements. Only little-endian plain CDR (encapsulation 0x0001, what Fast DDS and Cyclone DDS write
on x86 and ARM) is read here; anything else, or bytes that do not add up, returns None, and the
caller falls back to rclpy's own deserialize_message: the same content either way
(tests/test_cdr.py compares both on the messages rclpy serializes, and on malformed bytes).
"""

from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np

CDR_LE = b"\x00\x01"
"""the encapsulation id (big-endian, as the header writes it) of little-endian plain CDR"""
_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")
_ORIGIN = 4  # alignment counts from the byte after the encapsulation header
_F8 = np.dtype("<f8")  # made once: np.frombuffer parses a dtype string on every call


class _Reader:
    """A cursor over one message's bytes; every read raises _Bad when the bytes end early."""

    __slots__ = ("buf", "at")

    def __init__(self, buf: bytes, at: int) -> None:
        self.buf, self.at = buf, at

    def align(self, n: int) -> None:
        self.at += -(self.at - _ORIGIN) % n

    def u32(self) -> int:
        self.align(4)
        at = self.at
        if at + 4 > len(self.buf):
            raise _Bad
        self.at = at + 4
        return _U32.unpack_from(self.buf, at)[0]

    def string_bytes(self) -> bytes:
        """A string's bytes without its NUL, not decoded."""
        n = self.u32()
        if n == 0 or self.at + n > len(self.buf) or self.buf[self.at + n - 1] != 0:
            raise _Bad
        b = self.buf[self.at: self.at + n - 1]
        self.at += n
        return b

    def string(self) -> str:
        return self.string_bytes().decode("utf-8")

    def doubles(self) -> np.ndarray:
        """A sequence<double> as a read-only view of the bytes."""
        start, n = self.skip_doubles()
        return np.frombuffer(self.buf, dtype=_F8, count=n, offset=start)

    def skip_doubles(self) -> tuple[int, int]:
        """Past a sequence<double>: (where its elements start, how many)."""
        n = self.u32()
        if n:
            self.align(8)
        start, end = self.at, self.at + 8 * n
        if end > len(self.buf):
            raise _Bad
        self.at = end
        return start, n


class _Bad(Exception):
    """The bytes are not the expected message: the caller deserializes them with rclpy instead."""


def _body(buf: bytes) -> _Reader:
    if len(buf) < _ORIGIN + 8 or buf[:2] != CDR_LE:
        raise _Bad
    return _Reader(buf, _ORIGIN)


def clock_ns(buf: bytes) -> int | None:
    """rosgraph_msgs/Clock's time in ns, or None (not little-endian plain CDR)."""
    if len(buf) < _ORIGIN + 8 or buf[:2] != CDR_LE:
        return None
    sec, nanosec = _STAMP.unpack_from(buf, _ORIGIN)
    return sec * 1_000_000_000 + nanosec


class JointStateContent(NamedTuple):
    """What the policy node reads of a sensor_msgs/JointState; position and velocity are read-only
    views of the message's bytes."""

    stamp_ns: int
    name: list[str]
    position: np.ndarray
    velocity: np.ndarray
    frame_id: bytes = b""
    """header.frame_id, undecoded (the bridge marks an episode's first state with topics.EPISODE_START)"""


class JointStateReader:
    """Reads sensor_msgs/JointState bytes; the names are decoded once per distinct name block.

    `read(buf)` returns the content, or None for bytes it does not read (then deserialize them
    with rclpy). The `name` list of two messages with the same names is the same list object:
    treat it as read-only.
    """

    def __init__(self) -> None:
        self._names_bytes = b""
        self._names: list[str] = []

    def read(self, buf: bytes) -> JointStateContent | None:
        try:
            r = _body(buf)
            sec, nanosec = _STAMP.unpack_from(buf, _ORIGIN)
            r.at += 8
            frame_id = r.string_bytes()  # header.frame_id
            r.align(4)
            start, known = r.at, self._names_bytes
            if known and buf[start: start + len(known)] == known:  # the same count and strings: the same names
                r.at = start + len(known)
            else:
                count = r.u32()
                self._names = [r.string() for _ in range(count)]
                self._names_bytes = buf[start: r.at]
            position, velocity = r.doubles(), r.doubles()
            r.skip_doubles()  # effort: not used, but a message too short for it is not read here
        except (_Bad, UnicodeDecodeError):
            self._names_bytes = b""
            return None
        return JointStateContent(sec * 1_000_000_000 + nanosec, self._names, position, velocity, frame_id)


def command(buf: bytes) -> tuple[str, np.ndarray] | None:
    """std_msgs/Float64MultiArray bytes as (layout.dim[0].label or "", data), or None (then deserialize
    them with rclpy). `data` is an array of its own (the bridge may hold and apply it long after)."""
    try:
        r = _body(buf)
        n_dim = r.u32()
        label = ""
        for i in range(n_dim):
            s = r.string()
            if i == 0:
                label = s
            r.u32()  # size
            r.u32()  # stride
        r.u32()  # data_offset
        data = r.doubles().copy()
    except (_Bad, UnicodeDecodeError):
        return None
    return label, data
