"""Every file the package writes goes through here: atomically, never through a link.

A file is written under a random temporary name in its own folder, created with
``O_CREAT | O_EXCL | O_NOFOLLOW`` (so nothing planted there, a symlink included, is ever
opened), flushed and ``fsync``-ed, then renamed onto its name with ``os.replace`` (which
replaces a symlink standing there instead of writing through it), and the folder is
``fsync``-ed so that the rename itself survives a power loss. Readers therefore see the old
file or the new one, complete, never a truncated one; a failed write (a full disk) removes its
temporary file and raises :class:`WriteError`, one line naming the file.

:class:`FileSet` writes several files as one set: every file is first written under its
temporary name, and only once all of them are written are they renamed, so a run that fails
half-way leaves the previous run's files as they were.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

#: how a file is opened: created, exclusive, never through a symbolic link
_FLAGS = (
    os.O_WRONLY
    | os.O_CREAT
    | os.O_EXCL
    | getattr(os, "O_NOFOLLOW", 0)
    | getattr(os, "O_CLOEXEC", 0)
)


class WriteError(OSError):
    """A file that could not be written; the message names it and the reason."""


def _describe(path: Path, err: OSError) -> str:
    return f"cannot write {path}: {err.strerror or err}"


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system lets a folder be opened
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _write_tmp(path: Path, content: bytes | str | Callable[[IO[bytes]], Any], mode: int) -> Path:
    """``content`` under a new temporary name beside ``path`` (fsynced); the name."""
    tmp = _tmp_name(path)
    try:
        fd = os.open(tmp, _FLAGS, mode)
    except OSError as err:
        raise WriteError(err.errno, _describe(path, err)) from None
    try:
        with os.fdopen(fd, "wb") as f:
            if callable(content):
                content(f)
            else:
                f.write(content.encode() if isinstance(content, str) else content)
            f.flush()
            os.fsync(f.fileno())
    except BaseException as err:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(err, OSError) and not isinstance(err, WriteError):
            raise WriteError(err.errno, _describe(path, err)) from None
        raise
    return tmp


def write(path: str | Path, content: bytes | str | Callable[[IO[bytes]], Any],
          mode: int = 0o644) -> Path:  # fmt: skip
    """Write ``content`` (bytes, text, or a function writing to a binary file object, e.g.
    ``lambda f: np.savez(f, ...)``) to ``path`` atomically (module docstring); returns
    ``path``.

    Raises:
      WriteError: naming ``path`` (the folder missing or read-only, the disk full, ...).
    """
    path = Path(path)
    tmp = _write_tmp(path, content, mode)
    try:
        os.replace(tmp, path)
    except OSError as err:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise WriteError(err.errno, _describe(path, err)) from None
    _fsync_dir(path.parent)
    return path


def with_nulls(x, where: str = "") -> tuple[Any, list[str]]:
    """``x`` (dicts, lists, tuples, numbers) with every non-finite float as None (JSON's
    null: strict JSON has no NaN or inf), and where they were (``"a.b[2]"``)."""
    if isinstance(x, dict):
        pairs = [(k, with_nulls(v, f"{where}.{k}" if where else str(k))) for k, v in x.items()]
        return {k: v for k, (v, _) in pairs}, [p for _, (_, ps) in pairs for p in ps]
    if isinstance(x, (list, tuple)):
        items = [with_nulls(v, f"{where}[{i}]") for i, v in enumerate(x)]
        return [v for v, _ in items], [p for _, ps in items for p in ps]
    if isinstance(x, float) and not math.isfinite(x):
        return None, [where]
    return x, []


def _json_text(data, indent: int) -> str:
    return json.dumps(data, indent=indent, allow_nan=False) + "\n"


def write_json(path: str | Path, data, *, indent: int = 2) -> Path:
    """``data`` as strict JSON (no NaN or inf) to ``path``, atomically."""
    return write(path, _json_text(data, indent))


def exclusive(path: str | Path, content: bytes | str, mode: int = 0o644) -> int | None:
    """Create ``path`` with ``content`` only if nothing is there (a file or a link): its
    open file descriptor, or None where something already stands at ``path``. The file is
    never opened through a link and never truncated (lock files)."""
    try:
        fd = os.open(Path(path), _FLAGS & ~os.O_WRONLY | os.O_RDWR, mode)
    except FileExistsError:
        return None
    except OSError as err:
        raise WriteError(err.errno, _describe(Path(path), err)) from None
    data = content.encode() if isinstance(content, str) else content
    os.write(fd, data)
    return fd


class FileSet:
    """Several files of one folder written as one set (module docstring)::

        with FileSet(out) as files:
            files.write("report.json", text)
            files.write("estimates.png", lambda f: fig.savefig(f, format="png"))

    Nothing is renamed unless the block ends without an error; on an error every temporary
    file is removed and the folder's files are as they were."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self._pending: list[tuple[Path, Path]] = []

    def write(self, name: str, content: bytes | str | Callable[[IO[bytes]], Any]) -> Path:
        path = self.folder / name
        self._pending.append((_write_tmp(path, content, 0o644), path))
        return path

    def write_json(self, name: str, data, *, indent: int = 2) -> Path:
        """``data`` as strict JSON (no NaN or inf), as :func:`write_json` writes it."""
        return self.write(name, _json_text(data, indent))

    def __enter__(self) -> FileSet:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is not None:
            for tmp, _ in self._pending:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
            return
        for tmp, path in self._pending:
            try:
                os.replace(tmp, path)
            except OSError as err:
                raise WriteError(err.errno, _describe(path, err)) from None
        _fsync_dir(self.folder)


def create(path: str | Path, content: bytes | str, mode: int = 0o644) -> bool:
    """Write ``path`` only if nothing is there, completely or not at all (a temporary file,
    fsynced, then hard-linked onto the name, which fails if it exists: several processes may
    race to create one manifest). True if this call created it."""
    path = Path(path)
    tmp = _write_tmp(path, content, mode)
    try:
        os.link(tmp, path)
        created = True
    except FileExistsError:
        created = False
    except OSError as err:
        raise WriteError(err.errno, _describe(path, err)) from None
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    _fsync_dir(path.parent)
    return created
