"""Compiling C sources into a shared library once, cached, and loading only what is trusted
(private).

Used by the C runtime of the exporters (``export/runtime.py``) and the MuJoCo C simulator
(``sim/native.py``); :func:`load_cached` is the one place the package ``dlopen``-s a library.

A library is cached in the user's cache folder (``$MOMOBS_CACHE_DIR``, else
``$XDG_CACHE_HOME/momobs-jax/c``, else ``~/.cache/momobs-jax/c``) under a name keyed by the
SHA-256 of its sources, the compiler's ``--version`` and the flags, so anyone can compute the
name: the name and a hash beside the file prove nothing about who wrote it. Loading runs the
library's constructors, so the cache is trusted only as far as nobody but the user (and root)
can write to it:

- the folder (:func:`private_dir`) is created mode 0700; an existing one must be a real
  folder (not a symbolic link), owned by the user and not writable by group or others, else
  :class:`CacheError` (one line: the folder and the fix) and nothing in it is read; one owned
  by the user with read bits for others only is tightened to 0700 (nobody else could have
  written to it). Every folder above it must be owned by the user or root and not writable by
  others unless sticky (``/tmp``), so nobody can swap the folder for another; the path is
  resolved once, and everything after the check goes through the resolved path;
- a cached library is loaded only if its sidecar record (``<name>.json``: the build key and
  the library's SHA-256) and the library itself are regular files, not links, owned by the
  user and not writable by others, and the library's SHA-256 is the recorded one; anything
  else is rebuilt, never loaded;
- a build compiles into a fresh private temporary folder, and its bytes are written into
  the cache with :mod:`momobs_jax._atomic` (a random ``O_EXCL|O_NOFOLLOW`` temporary, fsync,
  rename), the record after the library.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import shutil
import stat
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

from momobs_jax import _atomic

#: how cached files are read: never through a link
_READ = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)


class CompilerError(RuntimeError):
    """No C compiler, or a library failed to compile."""


class CacheError(PermissionError):
    """A library cache folder that someone other than the user could write to: refused, and
    nothing in it is loaded. Not a :class:`CompilerError`, so that no ``backend="auto"``
    quietly falls back on it."""


def find_compiler() -> str | None:
    """The C compiler to use: ``$CC`` if set, else the first of ``cc``, ``gcc``, ``clang``
    on the PATH; ``None`` if there is none."""
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc) or None
    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return found
    return None


def cache_dir() -> Path:
    """The folder compiled libraries are cached in (not yet checked: :func:`private_dir`)."""
    if os.environ.get("MOMOBS_CACHE_DIR"):
        return Path(os.environ["MOMOBS_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")
    return Path(base) / "momobs-jax" / "c"


def _others_can_write(mode: int) -> bool:
    return bool(mode & (stat.S_IWGRP | stat.S_IWOTH))


def private_dir(folder: str | Path) -> Path:
    """``folder``, created mode 0700 if missing, checked private (module docstring); its
    resolved path, which is what every later access must use.

    Raises:
      CacheError: a symbolic link, not a folder, owned by another user, writable by group or
        others, or below a folder others can change; the message names the folder and the
        fix.
    """
    folder = Path(os.path.abspath(folder))
    fix = "or set MOMOBS_CACHE_DIR to a folder of your own"
    missing = []
    for d in (folder, *folder.parents):
        if os.path.lexists(d):
            break
        missing.append(d)
    for d in reversed(missing):
        try:
            os.mkdir(d, 0o700)
        except FileExistsError:
            pass
        except OSError as err:
            raise CacheError(
                f"cannot create C library cache {folder} ({err.strerror or err}); {fix}"
            ) from None
    resolved = Path(os.path.realpath(folder.parent)) / folder.name
    uid = os.geteuid()
    for parent in resolved.parents:
        p = os.lstat(parent)
        if p.st_uid not in (0, uid) or (
            _others_can_write(p.st_mode) and not p.st_mode & stat.S_ISVTX
        ):
            raise CacheError(
                f"C library cache {folder} lies in {parent} (uid {p.st_uid}, mode "
                f"{stat.S_IMODE(p.st_mode):04o}), which others can change, so they could swap "
                f"the cache; set MOMOBS_CACHE_DIR to a folder only you can write"
            )
    st = os.lstat(resolved)
    if stat.S_ISLNK(st.st_mode):
        raise CacheError(
            f"C library cache {folder} is a symbolic link (whoever owns it can re-point it); "
            "set MOMOBS_CACHE_DIR to the real folder"
        )
    if not stat.S_ISDIR(st.st_mode):
        raise CacheError(f"C library cache {folder} is not a folder; remove it, {fix}")
    if st.st_uid != uid:
        raise CacheError(
            f"C library cache {folder} is owned by uid {st.st_uid}, not by you (uid {uid}): "
            f"a library planted there would run; remove it, {fix}"
        )
    if _others_can_write(st.st_mode):
        raise CacheError(
            f"C library cache {folder} has mode {stat.S_IMODE(st.st_mode):04o}, writable by "
            f"others: a library planted there would run; remove it (a chmod 700 keeps what "
            f"was planted), {fix}"
        )
    if stat.S_IMODE(st.st_mode) & 0o077:
        os.chmod(resolved, 0o700)  # read bits only: nobody else could have written to it
    return resolved


def _read_private(path: Path) -> bytes | None:
    """The bytes of ``path`` if it is a regular file (not a link) owned by the user and not
    writable by others, else None."""
    try:
        fd = os.open(path, _READ)
    except OSError:  # missing, or a link (ELOOP)
        return None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if (
            not stat.S_ISREG(st.st_mode)
            or st.st_uid != os.geteuid()
            or _others_can_write(st.st_mode)
        ):
            return None
        return f.read()


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def compiler_id(cc: str) -> str:
    try:
        out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as err:
        raise CompilerError(
            f"C compiler {cc} does not run ({err}); set CC to one that does"
        ) from None
    return f"{cc}\n{out.stdout.strip()}"


def compile_c(cc: str, sources, out: Path, flags: Sequence[str], *, shared: bool,
              libs: Sequence[str] = ("-lm",)) -> None:  # fmt: skip
    """Compile ``sources`` with ``flags`` into ``out`` (a shared library or a program);
    :class:`CompilerError` with the compiler's message on failure."""
    cmd = [cc, *map(str, flags)]
    if shared:
        cmd += ["-fPIC", "-shared"]
    cmd += [*map(str, sources), "-o", str(out), *map(str, libs)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if res.returncode != 0:
        raise CompilerError(
            f"compiling {', '.join(Path(s).name for s in sources)} failed ({' '.join(cmd)}):\n"
            f"{res.stderr.strip()}"
        )


def build_key(cc: str, inputs: Sequence[Path], flags: Sequence[str], libs: Sequence[str]) -> str:
    """SHA-256 over the files the library is built from, the compiler and the flags."""
    parts = [Path(p).read_bytes() for p in inputs] + [compiler_id(cc).encode()]
    parts += [" ".join(map(str, flags)).encode(), " ".join(map(str, libs)).encode()]
    return sha256(b"\0".join(parts))


def _recorded(lib: Path, key: str) -> bool:
    """Whether ``lib`` is the library its private record says was built for ``key``."""
    meta, data = _read_private(lib.with_suffix(".json")), _read_private(lib)
    if meta is None or data is None:
        return False
    try:
        record = json.loads(meta)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return False
    return (
        isinstance(record, dict)
        and record.get("key") == key
        and record.get("library_sha256") == sha256(data)
    )


def build_cached(stem: str, sources: Sequence[Path], flags: Sequence[str], *,
                 depends: Sequence[Path] = (), libs: Sequence[str] = ("-lm",),
                 cc: str | None = None, directory: Path | None = None,
                 missing: str = "") -> Path:  # fmt: skip
    """The path of ``stem_<key>.so`` built from ``sources`` (and keyed on ``depends``, e.g.
    headers) in the private cache folder, building it unless the cache holds one its record
    vouches for (module docstring).

    Raises:
      CompilerError: no compiler (the message ends with ``missing``, what to do instead),
        or the build failed.
      CacheError: a cache folder others could write to (:func:`private_dir`).
    """
    cc = cc or find_compiler()
    if cc is None:
        raise CompilerError(f"no C compiler found (tried $CC, cc, gcc, clang); {missing}".rstrip())
    directory = private_dir(directory if directory is not None else cache_dir())
    key = build_key(cc, [*depends, *sources], flags, libs)
    lib = directory / f"{stem}_{key[:16]}.so"
    if _recorded(lib, key):
        return lib
    with tempfile.TemporaryDirectory(prefix=".build-", dir=directory) as tmp:  # mode 0700
        built = Path(tmp) / lib.name
        compile_c(cc, sources, built, flags, shared=True, libs=libs)
        data = built.read_bytes()
    record = {
        "key": key,
        "library_sha256": sha256(data),
        "compiler": compiler_id(cc),
        "flags": list(map(str, flags)),
        "libs": list(map(str, libs)),
    }
    _atomic.write(lib, data, mode=0o700)
    _atomic.write_json(lib.with_suffix(".json"), record)
    return lib


#: the libraries this process has loaded, by path (a path is dlopen-ed once)
_loaded: dict[str, ctypes.CDLL] = {}


def load_cached(stem: str, sources: Sequence[Path], flags: Sequence[str],
                **kwargs) -> tuple[ctypes.CDLL, Path]:  # fmt: skip
    """:func:`build_cached`, then the library loaded (``ctypes.CDLL``) and its path: a
    library this process built, or one its private record vouches for, nothing else."""
    path = build_cached(stem, sources, flags, **kwargs)
    lib = _loaded.get(str(path))
    if lib is None:
        lib = _loaded[str(path)] = ctypes.CDLL(str(path))
    return lib, path
