"""reach.files: atomic writes keep the permissions a plain write would give, and `.gz` inputs
are read through gzip."""
import gzip
import os

import pytest

from reach.files import atomic_write_text, read_maybe_gzipped, read_user_text


def test_an_atomic_write_has_the_permissions_of_a_plain_write_and_keeps_a_replaced_files(tmp_path):
    umask = os.umask(0o022)
    try:
        new = tmp_path / "new.txt"
        atomic_write_text(new, "a")
        assert new.stat().st_mode & 0o777 == 0o644  # not mkstemp's 0o600
        kept = tmp_path / "kept.txt"
        kept.write_text("old")
        kept.chmod(0o640)
        atomic_write_text(kept, "new")
        assert kept.read_text() == "new" and kept.stat().st_mode & 0o777 == 0o640
        assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.txt", "new.txt"]  # no temporary left
    finally:
        os.umask(umask)


def test_gz_is_read_through_gzip_and_a_damaged_one_is_an_oserror(tmp_path):
    (tmp_path / "a.txt.gz").write_bytes(gzip.compress(b"hello"))
    (tmp_path / "a.txt").write_bytes(b"plain")
    assert read_maybe_gzipped(tmp_path / "a.txt.gz") == b"hello" and read_maybe_gzipped(tmp_path / "a.txt") == b"plain"
    (tmp_path / "b.gz").write_bytes(gzip.compress(b"hello")[:-6])
    with pytest.raises(gzip.BadGzipFile, match="not a readable gzip file"):
        read_maybe_gzipped(tmp_path / "b.gz")


def test_a_failed_write_leaves_the_old_file_and_no_temporary_file(tmp_path):
    from reach.files import atomic_write_bytes
    p = tmp_path / "a.txt"
    p.write_text("old")
    with pytest.raises(TypeError):
        atomic_write_bytes(p, "not bytes")  # type: ignore[arg-type]
    assert p.read_text() == "old" and [q.name for q in tmp_path.iterdir()] == ["a.txt"]


def test_read_user_text_names_the_file_and_the_problem(tmp_path):
    class Bad(Exception):
        pass

    with pytest.raises(Bad, match=r"none.csv: no such instances file \(give one\)$"):
        read_user_text(tmp_path / "none.csv", "instances file", Bad, hint=" (give one)")
    with pytest.raises(Bad, match="is a directory, not a box file"):
        read_user_text(tmp_path, "box file", Bad)
    (tmp_path / "bin.txt").write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(ValueError, match=r"bin.txt: not a text file \(not UTF-8\)"):
        read_user_text(tmp_path / "bin.txt")
    (tmp_path / "a.txt.gz").write_bytes(gzip.compress(b"one\r\ntwo\n"))
    assert read_user_text(tmp_path / "a.txt.gz", gzipped=True) == "one\ntwo\n"  # universal newlines
    with pytest.raises(ValueError, match="not a text file"):  # without gzipped=True the bytes are read as they are
        read_user_text(tmp_path / "a.txt.gz")
    (tmp_path / "b.gz").write_bytes(b"not gzip")
    with pytest.raises(ValueError, match=r"b.gz: cannot read \(not a readable gzip file"):
        read_user_text(tmp_path / "b.gz", gzipped=True)
