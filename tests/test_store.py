"""The results store's file primitives."""

import pytest

from cranebench.store import atomic_path, atomic_write_text


def test_an_atomic_write_replaces_the_file_whole_or_not_at_all(tmp_path):
    path = tmp_path / "summary.json"
    atomic_write_text(path, "old\n")
    with pytest.raises(RuntimeError):
        with atomic_path(path) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed mid-write")
    assert path.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]  # no temporary left behind
    with atomic_path(path) as tmp:
        assert tmp.name == "summary.json.tmp" and path.read_text() == "old\n"  # readers see the old file meanwhile
        tmp.write_text("new\n")
    assert path.read_text() == "new\n"
