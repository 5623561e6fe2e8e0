"""Compiling C sources into a shared library once, cached and checked (private).

Used by the C runtime of the exporters (``export/runtime.py``) and the MuJoCo C simulator
(``sim/native.py``). A library is cached in the user's cache folder (``$MOMOBS_CACHE_DIR``,
else ``$XDG_CACHE_HOME/momobs-jax/c``, else ``~/.cache/momobs-jax/c``) under a name keyed
by the SHA-256 of its sources, the compiler's ``--version`` and the flags. The cache is never
trusted blindly: a sidecar JSON records that key and the SHA-256 of the built file; a
library whose key or hash does not match (edited sources, another compiler, a corrupted or
replaced file) is rebuilt. Builds go to a temporary file renamed into place, so concurrent
processes never load half a library.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path


class CompilerError(RuntimeError):
    """No C compiler, or a library failed to compile."""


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
    """The folder compiled libraries are cached in."""
    if os.environ.get("MOMOBS_CACHE_DIR"):
        return Path(os.environ["MOMOBS_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")
    return Path(base) / "momobs-jax" / "c"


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


def build_cached(stem: str, sources: Sequence[Path], flags: Sequence[str], *,
                 depends: Sequence[Path] = (), libs: Sequence[str] = ("-lm",),
                 cc: str | None = None, directory: Path | None = None,
                 missing: str = "") -> Path:  # fmt: skip
    """The path of ``stem_<key>.so`` built from ``sources`` (and keyed on ``depends``, e.g.
    headers), building it if the cache holds no valid one.

    Raises:
      CompilerError: no compiler (the message ends with ``missing``, what to do instead),
        or the build failed.
    """
    cc = cc or find_compiler()
    if cc is None:
        raise CompilerError(f"no C compiler found (tried $CC, cc, gcc, clang); {missing}".rstrip())
    directory = Path(directory) if directory is not None else cache_dir()
    key = build_key(cc, [*depends, *sources], flags, libs)
    lib = directory / f"{stem}_{key[:16]}.so"
    meta = lib.with_suffix(".json")
    if lib.is_file() and meta.is_file():
        try:
            recorded = json.loads(meta.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError, OSError):
            recorded = {}
        if (
            isinstance(recorded, dict)
            and recorded.get("key") == key
            and recorded.get("library_sha256") == sha256(lib.read_bytes())
        ):
            return lib
    directory.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=".build-", suffix=".so", dir=directory)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        compile_c(cc, sources, tmp, flags, shared=True, libs=libs)
        record = {
            "key": key,
            "library_sha256": sha256(tmp.read_bytes()),
            "compiler": compiler_id(cc),
            "flags": list(map(str, flags)),
            "libs": list(map(str, libs)),
        }
        tmp.replace(lib)
        meta_tmp = meta.with_name(f".{meta.name}.{os.getpid()}.tmp")
        meta_tmp.write_text(json.dumps(record, indent=2) + "\n")
        meta_tmp.replace(meta)
    finally:
        tmp.unlink(missing_ok=True)
    return lib
