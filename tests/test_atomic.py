import pytest

from msgbench.atomic import atomic_file, atomic_folder, write_file


def test_atomic_folder_replaces_on_success_and_keeps_the_old_on_error(tmp_path):
    dest = tmp_path / "artefact"
    with atomic_folder(dest) as tmp:
        (tmp / "a.txt").write_text("one")
        assert not dest.exists()  # nothing visible until the block succeeds
    assert (dest / "a.txt").read_text() == "one"
    with pytest.raises(RuntimeError):
        with atomic_folder(dest) as tmp:
            (tmp / "a.txt").write_text("two")
            raise RuntimeError("crash mid-write")
    assert (dest / "a.txt").read_text() == "one"
    assert [p.name for p in tmp_path.iterdir()] == ["artefact"]  # no temporary left behind


def test_atomic_file_replaces_on_success_and_keeps_the_old_on_error(tmp_path):
    dest = tmp_path / "sub" / "stream.safetensors"
    write_file(b"one", dest)
    with pytest.raises(RuntimeError):
        with atomic_file(dest) as tmp:
            assert tmp.parent == dest.parent and tmp.suffix == dest.suffix and not tmp.exists()
            tmp.write_bytes(b"two")
            raise RuntimeError("crash mid-write")
    assert dest.read_bytes() == b"one"
    with atomic_file(dest) as tmp:
        tmp.write_bytes(b"three")
        assert dest.read_bytes() == b"one"  # nothing visible until the block succeeds
    assert dest.read_bytes() == b"three"
    assert [p.name for p in dest.parent.iterdir()] == ["stream.safetensors"]  # no temporary left behind
