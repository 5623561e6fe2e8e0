"""Building and loading the C99 runtime (``momobs_jax/export/c/momobs_observer.h``) for Python.

The shared library is compiled once per (sources, compiler, flags) and cached in the user's
cache folder (``$MOMOBS_CACHE_DIR``, else ``$XDG_CACHE_HOME/momobs-jax/c``, else
``~/.cache/momobs-jax/c``), under a name keyed by the SHA-256 of the header, the library
source, the compiler's ``--version`` and the flags. The cache is never trusted blindly: a
sidecar JSON records that key and the SHA-256 of the built file; a library whose key or hash
does not match (edited sources, another compiler, a corrupted or replaced file) is rebuilt.
Builds go to a temporary file renamed into place, so concurrent processes never load half
a library (:mod:`momobs_jax._cbuild`, shared with the MuJoCo C simulator).
"""

from __future__ import annotations

import ctypes
from functools import cache
from pathlib import Path
from typing import NamedTuple

from momobs_jax import _cbuild
from momobs_jax._cbuild import CompilerError, cache_dir, find_compiler  # noqa: F401  (API)

#: The folder holding ``momobs_observer.h`` and its drivers (shipped in the wheel).
C_DIR = Path(__file__).with_name("c")
HEADER = C_DIR / "momobs_observer.h"
LIBRARY_SOURCE = C_DIR / "momobs_observer_lib.c"
DRIVER_SOURCE = C_DIR / "momobs_driver.c"

#: What the runtime is compiled with: strict C99, warnings as errors, and no fused
#: multiply-add contraction (``-ffp-contract=off``), so that the C arithmetic rounds as the
#: library's float64 arithmetic does.
CFLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-ffp-contract=off")

ABI_VERSION = 1
KINDS = {"FO": 0, "SOSM": 1, "SOSML": 2}
#: ``MOMOBS_ERR_INPUT``: the checked step refused a sample with a NaN or infinite input.
STATUS_INPUT = -9
#: ``MOMOBS_ERR_DT``: a dt that is not finite and > 0.
STATUS_DT = -4


def compile_c(cc: str, sources, out: Path, *, shared: bool, extra=()) -> None:
    """Compile ``sources`` with :data:`CFLAGS` (and ``-I`` the runtime's folder) into
    ``out`` (a shared library or a program); :class:`CompilerError` with the compiler's
    message on failure."""
    _cbuild.compile_c(cc, sources, out, [*CFLAGS, "-I", str(C_DIR), *map(str, extra)],
                      shared=shared)  # fmt: skip


def build_library(cc: str | None = None, directory: Path | None = None) -> Path:
    """The path of the compiled runtime, building it if the cache holds no valid one
    (:func:`momobs_jax._cbuild.build_cached`: keyed on the header, the library source, the
    compiler and the flags; checked by its SHA-256 before use).

    Args:
      cc: the compiler (default :func:`find_compiler`).
      directory: the cache folder (default :func:`cache_dir`).

    Raises:
      CompilerError: no compiler, or the build failed.
    """
    return _cbuild.build_cached(
        "momobs_observer", [LIBRARY_SOURCE], [*CFLAGS, "-I", str(C_DIR)], depends=[HEADER],
        cc=cc, directory=directory, missing="install one or use backend='numpy'",
    )  # fmt: skip


def _config_type(real, joints: int):
    arr = real * joints
    fields = [("kind", ctypes.c_int), ("n", ctypes.c_int), ("dt", real)]
    fields += [(name, arr) for name in ("K", "S1", "T1", "S2", "T2")]
    fields += [("use_thresholds", ctypes.c_int), ("threshold", arr), ("use_friction", ctypes.c_int)]
    fields += [(name, arr) for name in ("viscous", "coulomb", "v_c", "offset")]
    return type(f"momobs_config_{real.__name__}", (ctypes.Structure,), {"_fields_": fields})


class Runtime(NamedTuple):
    """The loaded library and its struct mirrors, for one precision each."""

    lib: ctypes.CDLL
    path: Path
    max_joints: int
    config: dict  # "float64"/"float32" -> ctypes.Structure subclass
    observer_size: dict  # bytes of momobs_d / momobs_f


@cache
def _load(path: str) -> Runtime:
    lib = ctypes.CDLL(path)
    if lib.momobs_abi_version() != ABI_VERSION:
        raise CompilerError(f"{path}: ABI {lib.momobs_abi_version()}, expected {ABI_VERSION}")
    joints = lib.momobs_max_joints()
    for fn in ("config_d", "observer_d", "config_f", "observer_f"):
        getattr(lib, f"momobs_sizeof_{fn}").restype = ctypes.c_size_t
    config, size = {}, {}
    for dtype, real, sfx in (("float64", ctypes.c_double, "d"), ("float32", ctypes.c_float, "f")):
        cfg = _config_type(real, joints)
        if ctypes.sizeof(cfg) != getattr(lib, f"momobs_sizeof_config_{sfx}")():
            raise CompilerError(f"{path}: momobs_config_{sfx} layout differs from Python's mirror")
        config[dtype] = cfg
        size[dtype] = getattr(lib, f"momobs_sizeof_observer_{sfx}")()
        ptr = ctypes.c_void_p
        init = getattr(lib, f"momobs_init_{sfx}")
        init.argtypes, init.restype = [ptr, ptr], ctypes.c_int
        step = getattr(lib, f"momobs_step_dt_{sfx}")
        step.argtypes, step.restype = [ptr, real, ptr, ptr, ptr, ptr, ptr, ptr], ctypes.c_int
        reset = getattr(lib, f"momobs_reset_{sfx}")
        reset.argtypes, reset.restype = [ptr], None
        bind = getattr(lib, f"momobs_bind_{sfx}")
        bind.argtypes, bind.restype = [ptr] * 8, None
        bound = getattr(lib, f"momobs_step_bound_{sfx}")
        bound.argtypes, bound.restype = [ptr, real], ctypes.c_int
        # argtypes left unset on purpose: OnlineObserver passes a ready c_void_p, and ctypes'
        # per-call argument conversion would cost more than the whole C step
        getattr(lib, f"momobs_step_bound_cfg_{sfx}").restype = ctypes.c_int
        getattr(lib, f"momobs_step_bound_at_{sfx}").restype = ctypes.c_int
        bind_dt = getattr(lib, f"momobs_bind_dt_{sfx}")
        bind_dt.argtypes, bind_dt.restype = [ptr, ptr], None
        checked = getattr(lib, f"momobs_step_checked_{sfx}")
        checked.argtypes, checked.restype = [ptr, real, ptr, ptr, ptr, ptr, ptr, ptr], ctypes.c_int
        finite = getattr(lib, f"momobs_inputs_finite_{sfx}")
        finite.argtypes, finite.restype = [ptr, ptr, ptr, ptr, ptr], ctypes.c_int
        getattr(lib, f"momobs_sizeof_bound_{sfx}").restype = ctypes.c_size_t
        roll = getattr(lib, f"momobs_rollout_{sfx}")
        roll.argtypes = [ptr, ctypes.c_long, ptr, ptr, ptr, ptr, ptr, ptr]
        roll.restype = ctypes.c_int
    lib.momobs_status_string.argtypes, lib.momobs_status_string.restype = (
        [ctypes.c_int],
        ctypes.c_char_p,
    )
    return Runtime(lib, Path(path), joints, config, size)


def load_runtime(cc: str | None = None, directory: Path | None = None) -> Runtime:
    """Build (or reuse from the cache) and load the runtime; :class:`CompilerError` if that
    is impossible."""
    return _load(str(build_library(cc, directory)))


def status_string(runtime: Runtime, status: int) -> str:
    return runtime.lib.momobs_status_string(status).decode()
