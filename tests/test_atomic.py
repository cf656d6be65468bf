import pytest

from gtcapture import atomic


def test_replacing_renames_on_success_only(tmp_path):
    target = tmp_path / "out" / "file.bin"
    with atomic.replacing(target) as tmp:
        assert tmp.parent == target.parent and tmp != target
        tmp.write_bytes(b"new")
        assert not target.exists()  # nothing under the final name until the block ends
    assert target.read_bytes() == b"new"
    with pytest.raises(RuntimeError), atomic.replacing(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("writer crashed")
    assert target.read_bytes() == b"new"
    assert sorted(p.name for p in target.parent.iterdir()) == ["file.bin"]  # no temporary left


def test_replacing_refuses_to_overwrite(tmp_path):
    target = atomic.write_text(tmp_path / "a.txt", "kept")
    with pytest.raises(FileExistsError), atomic.replacing(target, overwrite=False):
        pass
    with pytest.raises(FileExistsError):
        atomic.write_text(target, "lost", overwrite=False)
    assert target.read_text() == "kept"
