"""dbicp_ros/files.py: sha256 of a file, atomic writes, utc_now."""
from __future__ import annotations

import datetime
import hashlib
import stat

import pytest

from dbicp_ros.files import atomic_write, atomic_write_text, file_sha256, temporary_pattern, utc_now


def test_file_sha256_reads_the_whole_file(tmp_path):
    data = bytes(range(256)) * 9000  # more than one read block
    path = tmp_path / "blob.bin"
    path.write_bytes(data)
    assert file_sha256(path) == hashlib.sha256(data).hexdigest()
    (tmp_path / "empty").write_bytes(b"")
    assert file_sha256(tmp_path / "empty") == hashlib.sha256(b"").hexdigest()
    with pytest.raises(FileNotFoundError):
        file_sha256(tmp_path / "absent")


def test_atomic_write_replaces_the_file_and_leaves_nothing_behind(tmp_path):
    path = tmp_path / "record.json"
    atomic_write_text(path, "old\n")
    seen = []

    def write(temporary):
        seen.append(temporary)
        assert temporary.parent == tmp_path and temporary.name.startswith(".record.json.tmp-")
        assert path.read_text() == "old\n"  # the old file stays until the rename
        temporary.write_text("new\n")
        return 42

    assert atomic_write(path, write) == 42
    assert path.read_text() == "new\n"
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    assert sorted(p.name for p in tmp_path.iterdir()) == ["record.json"]
    assert seen[0].match(temporary_pattern("record.json"))


def test_a_failed_write_keeps_the_old_file_and_removes_the_temporary(tmp_path):
    path = tmp_path / "shard.npz"
    path.write_text("complete")

    def fail(temporary):
        temporary.write_text("partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(path, fail)
    assert path.read_text() == "complete"
    assert list(tmp_path.glob(temporary_pattern("shard.npz"))) == []


def test_utc_now_is_iso_8601_utc_with_seconds():
    stamp = utc_now()
    parsed = datetime.datetime.fromisoformat(stamp)
    assert parsed.utcoffset() == datetime.timedelta(0) and parsed.microsecond == 0
    assert stamp.endswith("+00:00") and len(stamp) == len("2026-12-16T22:13:34+00:00")
    assert abs((datetime.datetime.now(datetime.timezone.utc) - parsed).total_seconds()) < 5


def test_atomic_write_json_writes_valid_json_with_numpy_and_non_finite_values(tmp_path):
    import json

    import numpy as np

    from dbicp_ros.files import atomic_write_json

    path = atomic_write_json(tmp_path / "sub" / "doc.json",
                             {"a": np.arange(3), "b": np.float64(0.5), "c": [float("nan"), float("inf")]})
    text = path.read_text()
    assert json.loads(text) == {"a": [0, 1, 2], "b": 0.5, "c": [None, None]}
    assert "NaN" not in text and "Infinity" not in text
