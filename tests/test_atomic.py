"""``momobs_jax._atomic``: every file the package writes is written atomically, never through a
link, and a failed write leaves nothing behind and names the file."""

import os
import resource
import signal

import pytest

from momobs_jax import _atomic


def test_a_symlink_at_the_target_is_replaced_not_written_through(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    link = tmp_path / "gains.json"
    link.symlink_to(victim)
    _atomic.write_json(link, {"a": 1})
    assert victim.read_text() == "precious"  # untouched
    assert not link.is_symlink() and link.read_text() == '{\n  "a": 1\n}\n'
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


def test_a_failed_write_names_the_file_and_leaves_no_temporary(tmp_path):
    """A write past the file-size limit (what a full disk does to write()): WriteError naming
    the file, the previous content kept, no temporary file left."""
    path = tmp_path / "report.json"
    path.write_text("old")
    old = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (1000, hard))
    try:
        with pytest.raises(_atomic.WriteError, match=rf"cannot write {path}: File too large"):
            _atomic.write(path, b"x" * 100_000)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old)
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]
    with pytest.raises(_atomic.WriteError, match=r"cannot write .*nowhere/x\.json: No such file"):
        _atomic.write_json(tmp_path / "nowhere" / "x.json", {})


def test_a_file_set_is_renamed_only_when_every_file_is_written(tmp_path):
    (tmp_path / "a.txt").write_text("old a")
    (tmp_path / "b.txt").write_text("old b")
    with pytest.raises(RuntimeError, match="boom"), _atomic.FileSet(tmp_path) as files:
        files.write("a.txt", "new a")
        raise RuntimeError("boom")
    assert (tmp_path / "a.txt").read_text() == "old a"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]
    with _atomic.FileSet(tmp_path) as files:
        files.write("a.txt", "new a")
        files.write("b.txt", lambda f: f.write(b"new b"))
    assert (tmp_path / "a.txt").read_text() == "new a"
    assert (tmp_path / "b.txt").read_text() == "new b"


def test_exclusive_never_opens_what_stands_there(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("precious")
    lock = tmp_path / "chunk.lock"
    lock.symlink_to(victim)
    assert _atomic.exclusive(lock, "pid") is None  # a link stands there: not opened
    assert victim.read_text() == "precious"
    fresh = tmp_path / "fresh.lock"
    fd = _atomic.exclusive(fresh, "pid")
    assert fd is not None and fresh.read_text() == "pid"
    os.close(fd)
    assert _atomic.exclusive(fresh, "again") is None and fresh.read_text() == "pid"
