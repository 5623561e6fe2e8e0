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
#: the observer's inputs from (q, qd, tau) with MuJoCo's C library (momobs_mujoco.h; its
#: terms in the simulator's momobs_terms.h) and the library OnlineObserver.step loads
MUJOCO_HEADER = C_DIR / "momobs_mujoco.h"
MUJOCO_SOURCE = C_DIR / "momobs_mujoco_lib.c"
TERMS_DIR = C_DIR.parents[1] / "sim" / "c"
#: ``MOMOBS_MUJOCO_ABI_VERSION``
MUJOCO_ABI_VERSION = 1
#: momobs_mujoco.h's codes beside momobs_observer.h's
MUJOCO_STATUS = {-20: "the model: NULL, nq != nv (free or ball joints) or more joints than "
                      "the runtime holds", -21: "out of memory",
                 -22: "the observer's joint count is not the model's"}  # fmt: skip

#: What the runtime is compiled with: strict C99, warnings as errors, and no fused
#: multiply-add contraction (``-ffp-contract=off``), so that the C arithmetic rounds as the
#: library's float64 arithmetic does.
CFLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-ffp-contract=off")

#: ``MOMOBS_ABI_VERSION``: 5 since state-dependent thresholds (``use_state_thresholds``,
#: ``threshold_qd``/``_qdd``/``_tau``, ``qdd_cutoff``; the observer's ``qd_prev``, ``qdd``);
#: 4 since the time-varying Kalman filter (the observer's covariance
#: ``P11``, ``P12``, ``P22``); 3 since the filtered first-order, second-order, extended-state
#: and disturbance observers and the steady-state Kalman filter (the config's ``K2``, a third
#: state); 2 checked every step
ABI_VERSION = 5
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
    fields += [("use_state_thresholds", ctypes.c_int)]
    fields += [(name, arr) for name in ("threshold_qd", "threshold_qdd", "threshold_tau")]
    fields += [("qdd_cutoff", real)]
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
    if status in MUJOCO_STATUS:
        return MUJOCO_STATUS[status]
    return runtime.lib.momobs_status_string(status).decode()


def _mujoco_build_args(cc: str | None, directory: Path | None) -> dict:
    import mujoco

    root = Path(mujoco.__file__).parent
    libs = sorted(root.glob("libmujoco.so*")) + sorted(root.glob("libmujoco*.dylib"))
    if not libs or not (root / "include" / "mujoco" / "mujoco.h").is_file():
        raise CompilerError(f"the mujoco package at {root} ships no libmujoco or headers")
    # MuJoCo's headers are C11 and not -pedantic clean: the runtime's warnings, minus those
    flags = ["-std=c11", "-O2", "-Wall", "-Wextra", "-Werror", "-ffp-contract=off", "-I",
             str(C_DIR), "-I", str(TERMS_DIR), "-I", str(root / "include")]  # fmt: skip
    return dict(
        stem="momobs_mujoco", sources=[MUJOCO_SOURCE], flags=flags,
        depends=[HEADER, LIBRARY_SOURCE, MUJOCO_HEADER, TERMS_DIR / "momobs_terms.h",
                 root / "include" / "mujoco" / "mujoco.h"],
        libs=[str(libs[0]), f"-Wl,-rpath,{root}", "-lm"], cc=cc, directory=directory,
        missing="install one or use backend='numpy'",
    )  # fmt: skip


@cache
def load_mujoco_runtime(cc: str | None = None, directory: Path | None = None) -> Runtime:
    """The runtime built with ``momobs_mujoco.h`` (the terms from ``(q, qd, tau)`` in C,
    linked against the mujoco wheel's library): the same :class:`Runtime` (every runtime
    function) plus ``momobs_dynamics_*`` and the bound ``(q, qd, tau)`` step."""
    lib, path = _cbuild.load_cached(**_mujoco_build_args(cc, directory))
    if lib.momobs_mujoco_abi_version() != MUJOCO_ABI_VERSION:
        raise CompilerError(
            f"{path}: momobs_mujoco ABI {lib.momobs_mujoco_abi_version()}, expected "
            f"{MUJOCO_ABI_VERSION}"
        )
    ptr = ctypes.c_void_p
    for name in ("dynamics", "bound_mujoco"):
        getattr(lib, f"momobs_sizeof_{name}").restype = ctypes.c_size_t
    lib.momobs_dynamics_init.argtypes, lib.momobs_dynamics_init.restype = [ptr, ptr], ctypes.c_int
    lib.momobs_dynamics_free.argtypes, lib.momobs_dynamics_free.restype = [ptr], None
    lib.momobs_dynamics_last.argtypes, lib.momobs_dynamics_last.restype = [ptr] * 4, None
    lib.momobs_terms.argtypes, lib.momobs_terms.restype = [ptr] * 7, ctypes.c_int
    lib.momobs_step_mujoco_d.argtypes = [ptr] * 7
    lib.momobs_step_mujoco_d.restype = ctypes.c_int
    lib.momobs_bind_mujoco.argtypes, lib.momobs_bind_mujoco.restype = [ptr] * 9, None
    lib.momobs_rollout_mujoco_d.argtypes = [ptr, ptr, ctypes.c_long, ptr, ptr, ptr, ptr]
    lib.momobs_rollout_mujoco_d.restype = ctypes.c_int
    lib.momobs_wrench_d.argtypes = [ptr, ptr, ctypes.c_int, ctypes.c_int, ptr, ctypes.c_double,
                                    ptr]  # fmt: skip
    lib.momobs_wrench_d.restype = ctypes.c_int
    lib.momobs_terms_rollout.argtypes = [ptr, ctypes.c_long, *[ptr] * 6]
    lib.momobs_terms_rollout.restype = ctypes.c_int
    # argtypes left unset: OnlineObserver passes a ready byref (the cheapest argument)
    lib.momobs_step_bound_mujoco.restype = ctypes.c_int
    lib.momobs_step_bound_mujoco_at.restype = ctypes.c_int
    return _wrap(lib, str(path))
