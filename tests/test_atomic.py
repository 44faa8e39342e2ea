import pytest

from msgbench.atomic import atomic_folder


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
