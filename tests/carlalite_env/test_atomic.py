"""carlalite_env/atomic.py: a write lands whole or not at all, and leaves no temporary behind."""
import json

import numpy as np
import pytest

from carlalite_env import atomic


def test_success_replaces_the_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "a.json"
    path.write_text("old")
    assert atomic.write_json(path, {"x": 1}) == path
    assert json.loads(path.read_text()) == {"x": 1} and path.read_text().endswith("\n")
    atomic.write_text(tmp_path / "b.md", "hi")
    atomic.write_bytes(tmp_path / "c.bin", b"\x00\x01", fsync=True)
    assert (tmp_path / "b.md").read_text() == "hi" and (tmp_path / "c.bin").read_bytes() == b"\x00\x01"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.md", "c.bin"]


def test_failure_keeps_the_old_file_and_removes_the_temporary(tmp_path):
    path = tmp_path / "a.txt"
    path.write_text("old")
    with pytest.raises(RuntimeError, match="half"):
        with atomic.atomic_path(path) as tmp:
            tmp.write_text("half of the new")
            assert atomic.is_temporary(tmp) and tmp.parent == tmp_path
            raise RuntimeError("killed at half")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]
    with pytest.raises(KeyboardInterrupt):  # a Ctrl-C too
        with atomic.atomic_path(tmp_path / "new.txt") as tmp:
            tmp.write_text("x")
            raise KeyboardInterrupt
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_nested_folders_are_created_and_a_folder_can_be_written(tmp_path):
    path = tmp_path / "x" / "y" / "z.txt"
    atomic.write_text(path, "deep")
    assert path.read_text() == "deep"
    shard = tmp_path / "round" / "ep_00000"
    with atomic.atomic_path(shard) as tmp:
        tmp.mkdir()
        (tmp / "a.npy").write_bytes(b"1")
    assert (shard / "a.npy").read_bytes() == b"1"
    with pytest.raises(ValueError):
        with atomic.atomic_path(tmp_path / "round" / "ep_00001") as tmp:
            tmp.mkdir()
            (tmp / "a.npy").write_bytes(b"1")
            raise ValueError
    assert [p.name for p in (tmp_path / "round").iterdir()] == ["ep_00000"]


def test_the_temporary_keeps_the_suffix_so_writers_that_read_it_write_the_same_file(tmp_path):
    path = tmp_path / "f.npy"
    with atomic.atomic_path(path) as tmp:
        assert tmp.suffix == ".npy" and tmp.name.startswith(".f.") and atomic.is_temporary(tmp)
        np.save(tmp, np.arange(3))  # np.save appends .npy to any other name
    np.testing.assert_array_equal(np.load(path), np.arange(3))
    assert [p.name for p in tmp_path.iterdir()] == ["f.npy"]
    assert not atomic.is_temporary(path) and atomic.is_temporary("ep_00001.abc.tmp")  # an older writer's name
