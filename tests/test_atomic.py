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


def test_outputs_get_the_mode_of_an_ordinary_open(tmp_path):
    import os

    plain = tmp_path / "plain.txt"
    plain.write_text("x")  # 0666 less the umask, as every other tool's files
    for out in (atomic.write_text(tmp_path / "a.txt", "x"), atomic.write_npz(tmp_path / "b.npz", v=[1.0])):
        assert os.stat(out).st_mode & 0o777 == os.stat(plain).st_mode & 0o777
