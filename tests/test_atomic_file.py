"""The one atomic file writer (``atomic_file``): the old file or the new, never half of one, and nothing left
behind when a write fails; text and bytes readable by everyone, a callback's file private unless asked."""

from __future__ import annotations

import stat

import pytest

from atomic_file import READABLE, write_bytes_atomic, write_file_atomic, write_text_atomic


def _mode(path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_text_and_bytes_replace_the_old_file_readable_by_everyone(tmp_path):
    path = tmp_path / "sub" / "summary.json"  # the folder is made
    assert write_text_atomic(path, "old") == path
    write_text_atomic(path, "new")
    assert path.read_text() == "new" and _mode(path) == READABLE
    write_bytes_atomic(path, b"\x00\x01")
    assert path.read_bytes() == b"\x00\x01" and _mode(path) == READABLE
    assert sorted(p.name for p in path.parent.iterdir()) == ["summary.json"]


def test_a_callback_writes_the_file_fsynced_and_private_unless_a_mode_is_given(tmp_path):
    path = tmp_path / "state.pt"
    write_file_atomic(path, lambda f: f.write(b"weights"), binary=True)
    assert path.read_bytes() == b"weights" and _mode(path) == 0o600
    write_file_atomic(path, lambda f: f.write("verdict"), mode=0o640)
    assert path.read_text() == "verdict" and _mode(path) == 0o640


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary_one(tmp_path):
    path = tmp_path / "checkpoint.pt"
    write_text_atomic(path, "good")

    def fails(f):
        f.write("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        write_file_atomic(path, fails)
    assert path.read_text() == "good"
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]
