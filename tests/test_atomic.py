"""velheal.atomic, the product's one way to write files: atomic, the user's permission bits, no temporary
left behind on any failure, one writer per output."""

import os
import stat

import pytest

from velheal import atomic


@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    yield 0o027
    os.umask(old)


def _mode(p):
    return stat.S_IMODE(os.stat(p).st_mode)


def test_umask_is_read_without_changing_it(umask_027):
    assert atomic.umask() == 0o027
    assert atomic.umask() == 0o027
    assert atomic.file_mode() == 0o640


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_files_and_folders_get_the_users_umask_bits(tmp_path, mask):
    old = os.umask(mask)
    try:
        f = atomic.write_text(tmp_path / "a.txt", "x")
        with atomic.new_folder(tmp_path / "store") as tmp:
            (tmp / "part.bin").write_bytes(b"1")
    finally:
        os.umask(old)
    assert _mode(f) == 0o666 & ~mask
    assert _mode(tmp_path / "store") == 0o777 & ~mask
    assert _mode(tmp_path / "store" / "part.bin") == 0o666 & ~mask


def test_a_failed_write_leaves_the_target_and_no_temporary(tmp_path, monkeypatch):
    target = atomic.write_text(tmp_path / "metrics.csv", "old")

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(atomic.os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        atomic.write_text(target, "new")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.csv"]


def test_an_exception_in_the_body_leaves_no_temporary(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with atomic.replacing(tmp_path / "x.parquet") as fh:
            fh.write(b"half")
            raise KeyboardInterrupt
    with pytest.raises(RuntimeError):
        with atomic.new_folder(tmp_path / "store") as tmp:
            (tmp / "part-0.parquet").write_bytes(b"half")
            raise RuntimeError
    assert list(tmp_path.iterdir()) == []


def test_of_two_folder_writers_the_second_is_refused_and_leaves_nothing(tmp_path):
    target = tmp_path / "store"
    with pytest.raises(atomic.OutputConflict, match="another writer finished first"):
        with atomic.new_folder(target) as tmp:
            (tmp / "mine").write_text("loser")
            target.mkdir()  # the other writer's rename lands first (an empty folder: POSIX rename would take it)
    assert [p.name for p in tmp_path.iterdir()] == ["store"] and list(target.iterdir()) == []


def test_an_output_has_one_writer_at_a_time(tmp_path):
    out = tmp_path / "est.parquet"
    with atomic.exclusive(out):
        with pytest.raises(atomic.OutputConflict, match="another velheal command is writing it"):
            with atomic.exclusive(out):
                pass
    with atomic.exclusive(out):  # released: the next command goes ahead
        pass
    assert list(tmp_path.iterdir()) == []  # nothing put beside the output


def test_write_many_replaces_every_file_with_the_users_bits_and_leaves_no_temporary(tmp_path, umask_027):
    (tmp_path / "a.bin").write_bytes(b"old")
    files = [(tmp_path / "a.bin", b"new a"), (tmp_path / "sub" / "b.txt", b"b"), (tmp_path / "c", b"")]
    assert atomic.write_many(files) == [p for p, _ in files]
    assert [p.read_bytes() for p, _ in files] == [b"new a", b"b", b""]
    assert all(_mode(p) == 0o640 for p, _ in files)
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a.bin", "b.txt", "c", "sub"]


def test_write_many_replaces_nothing_when_it_fails_before_the_renames(tmp_path):
    (tmp_path / "a.bin").write_bytes(b"old")


    with pytest.raises(TypeError):
        atomic.write_many([(tmp_path / "a.bin", b"new"), (tmp_path / "b.bin", object())])
    assert (tmp_path / "a.bin").read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin"]
