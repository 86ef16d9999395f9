"""Atomic outputs: a writer that fails half-way leaves the previous file intact and no temporary."""

import pytest

from nis_slam_core.fileio import atomic_path, atomic_write_text


def test_a_failed_write_leaves_the_previous_file_and_no_partial(tmp_path):
    path = tmp_path / "map.npz"
    atomic_write_text(path, "complete old map")
    with pytest.raises(OSError, match="No space left"):
        with atomic_path(path) as tmp:
            assert tmp.parent == path.parent and tmp.suffix == ".npz"  # writers choosing by suffix still do
            tmp.write_text("half a new ma")
            raise OSError(28, "No space left on device")
    assert path.read_text() == "complete old map"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.npz"]
    atomic_write_text(path, "complete new map")
    assert path.read_text() == "complete new map" and len(list(tmp_path.iterdir())) == 1
