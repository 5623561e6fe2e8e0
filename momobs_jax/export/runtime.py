"""Building and loading the C99 runtime (``momobs_jax/export/c/momobs_observer.h``) for Python.

The shared library is compiled once per (sources, compiler, flags) and cached in the user's
private cache folder (``$MOMOBS_CACHE_DIR``, else ``$XDG_CACHE_HOME/momobs-jax/c``, else
``~/.cache/momobs-jax/c``), under a name keyed by the SHA-256 of the header, the library
source, the compiler's ``--version`` and the flags. :mod:`momobs_jax._cbuild` (shared with
the MuJoCo C simulator) builds and loads it: the folder must be the user's, mode 0700
(:class:`CacheError` otherwise), and a cached library is loaded only where the record beside
it, in that folder, holds its SHA-256; anything else is rebuilt, never loaded.
"""

from __future__ import annotations

import ctypes
from functools import cache
from pathlib import Path
from typing import NamedTuple

from momobs_jax import _cbuild
from momobs_jax._cbuild import (  # noqa: F401  (API)
    CacheError,
    CompilerError,
    cache_dir,
    find_compiler,
)

#: The folder holding ``momobs_observer.h`` and its drivers (shipped in the wheel).
C_DIR = Path(__file__).with_name("c")
HEADER = C_DIR / "momobs_observer.h"
LIBRARY_SOURCE = C_DIR / "momobs_observer_lib.c"
DRIVER_SOURCE = C_DIR / "momobs_driver.c"

#: What the runtime is compiled with: strict C99, warnings as errors, and no fused
#: multiply-add contraction (``-ffp-contract=off``), so that the C arithmetic rounds as the
#: library's float64 arithmetic does.
CFLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-ffp-contract=off")

#: ``MOMOBS_ABI_VERSION``: 4 since the time-varying Kalman filter (the observer's covariance
#: ``P11``, ``P12``, ``P22``); 3 since the filtered first-order, second-order, extended-state
#: and disturbance observers and the steady-state Kalman filter (the config's ``K2``, a third
#: state); 2 checked every step
ABI_VERSION = 4
#: ``enum momobs_kind`` of momobs_observer.h (the observers' registry names each one's kind)
KINDS = {"MOMOBS_FO": 0, "MOMOBS_SOSM": 1, "MOMOBS_SOSML": 2, "MOMOBS_FFO": 3, "MOMOBS_MO2": 4,
         "MOMOBS_ESO": 5, "MOMOBS_DOB": 6, "MOMOBS_KFSS": 7, "MOMOBS_KF": 8}  # fmt: skip
#: ``MOMOBS_ERR_INPUT``: a step refused a sample with a NaN or infinite input.
STATUS_INPUT = -9
#: ``MOMOBS_ERR_OVERFLOW``: a step refused a sample whose update would make the state or the
#: estimate NaN or infinite (a finite but too large input, e.g. p = 1e308).
STATUS_OVERFLOW = -10
#: ``MOMOBS_ERR_DT``: a dt that is not finite and > 0.
STATUS_DT = -4


def compile_c(cc: str, sources, out: Path, *, shared: bool, extra=()) -> None:
    """Compile ``sources`` with :data:`CFLAGS` (and ``-I`` the runtime's folder) into
    ``out`` (a shared library or a program); :class:`CompilerError` with the compiler's
    message on failure."""
    _cbuild.compile_c(cc, sources, out, [*CFLAGS, "-I", str(C_DIR), *map(str, extra)],
                      shared=shared)  # fmt: skip


def _build_args(cc: str | None, directory: Path | None) -> dict:
    return dict(
        stem="momobs_observer", sources=[LIBRARY_SOURCE], flags=[*CFLAGS, "-I", str(C_DIR)],
        depends=[HEADER], cc=cc, directory=directory,
        missing="install one or use backend='numpy'",
    )  # fmt: skip


def build_library(cc: str | None = None, directory: Path | None = None) -> Path:
    """The path of the compiled runtime, building it unless the private cache holds one its
    record vouches for (:func:`momobs_jax._cbuild.build_cached`: keyed on the header, the
    library source, the compiler and the flags; its SHA-256 checked against the record).

    Args:
      cc: the compiler (default :func:`find_compiler`).
      directory: the cache folder (default :func:`cache_dir`); it must be the user's and
        writable by nobody else.

    Raises:
      CompilerError: no compiler, or the build failed.
      CacheError: a cache folder others could write to (the message says what to do).
    """
    return _cbuild.build_cached(**_build_args(cc, directory))


def _config_type(real, joints: int):
    arr = real * joints
    fields = [("kind", ctypes.c_int), ("n", ctypes.c_int), ("dt", real)]
    fields += [(name, arr) for name in ("K", "S1", "T1", "S2", "T2", "K2")]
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
def _wrap(lib: ctypes.CDLL, path: str) -> Runtime:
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
        plain = getattr(lib, f"momobs_step_{sfx}")
        plain.argtypes, plain.restype = [ptr] * 7, ctypes.c_int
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
        raw = getattr(lib, f"momobs_step_unchecked_{sfx}")
        raw.argtypes, raw.restype = [ptr, real, ptr, ptr, ptr, ptr, ptr, ptr], ctypes.c_int
        joint = getattr(lib, f"momobs_error_joint_{sfx}")
        joint.argtypes, joint.restype = [ptr], ctypes.c_int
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
    """Build (or reuse from the private cache) and load the runtime (arguments as
    :func:`build_library`); :class:`CompilerError` if that is impossible, :class:`CacheError`
    if the cache folder is not private."""
    lib, path = _cbuild.load_cached(**_build_args(cc, directory))
    return _wrap(lib, str(path))


def status_string(runtime: Runtime, status: int) -> str:
    return runtime.lib.momobs_status_string(status).decode()
