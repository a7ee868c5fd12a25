"""qmlp_common.atomic: a failed write leaves the old file and no temp file; a good one replaces it whole."""

import pytest

from qmlp_common.atomic import atomic_open, atomic_write_bytes


def test_write_replaces_whole_file(tmp_path):
    p = tmp_path / "f.bin"
    p.write_bytes(b"old")
    atomic_write_bytes(p, b"new contents")
    assert p.read_bytes() == b"new contents"
    assert [q.name for q in tmp_path.iterdir()] == ["f.bin"]


def test_failed_write_keeps_old_file_and_removes_temp(tmp_path):
    p = tmp_path / "f.bin"
    p.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_open(p) as f:
        f.write(b"half")
        raise RuntimeError("disk on fire")
    assert p.read_bytes() == b"old"
    assert [q.name for q in tmp_path.iterdir()] == ["f.bin"]


def test_named_temp_file_is_used_and_renamed(tmp_path):
    p, tmp = tmp_path / "seg.npz", tmp_path / ".seg.tmp.npz"
    with atomic_open(p, tmp) as f:
        f.write(b"x")
        assert tmp.exists() and not p.exists()
    assert p.read_bytes() == b"x" and not tmp.exists()
